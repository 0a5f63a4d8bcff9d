"""Mutual-nearest-neighbour patch matching quality of a descriptor, live vs. reference, per domain.

For each live frame and its nearest reference (true pose), describe both on the stride-16 grid, take
mutual nearest neighbours in L2 (what the attention stage does), and judge each match of a live cell
that has a ground-truth correspondence (valid depth, in view, not occluded, not changed):
correct when the matched reference cell's centre is within ``--tolerance`` pixels (default 16, one
cell) of where the live cell's surface really lands.

- precision = correct / judged matches
- recall = correct / live cells with a ground-truth correspondence

The baseline describes each 16×16 cell by its raw RGB pixels, minus their mean, L2-normalised.

    python -m changedet_training.eval_descriptor --data ../data/training/sim-small \
        --domains office,hallway --checkpoint ../data/training/checkpoints/descriptor/last.pt
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from .data.geometry import grid_centres
from .data.pairs import live_reference_pairs
from .data.patches import FrameCache, cell_matches, to_tensor
from .data.sim import Dataset
from .models.patch_descriptor import STRIDE, PatchDescriptor

Describer = Callable[[torch.Tensor], torch.Tensor]  # [N,3,H,W] → [N,D,h,w]


def raw_patches(image: torch.Tensor, stride: int = STRIDE) -> torch.Tensor:
    """Baseline: each cell's pixels as a vector, mean removed, unit L2 norm."""
    n, _, h, w = image.shape
    cells = F.unfold(image, stride, stride=stride)  # [N, 3·s·s, cells]
    cells = cells - cells.mean(dim=1, keepdim=True)
    return F.normalize(cells, dim=1).view(n, -1, h // stride, w // stride)


def mutual_nearest(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices (i, j) with b[j] the L2-nearest of a[i] and a[i] the nearest of b[j]; a: [M,D], b: [K,D]."""
    dist = torch.cdist(a, b)
    ab = dist.argmin(dim=1)
    ba = dist.argmin(dim=0)
    i = torch.arange(len(a))
    keep = ba[ab] == i
    return i[keep], ab[keep]


def evaluate(
    describe: Describer, dataset: Dataset, domain: str, tolerance: float, cache: FrameCache
) -> dict[str, float]:
    k = dataset.camera.intrinsics
    centres = grid_centres(k.width, k.height, STRIDE)
    correct = judged = with_truth = matches = 0
    for live, ref in live_reference_pairs(dataset.domains[domain]):
        with torch.no_grad():
            d = describe(torch.stack([to_tensor(cache.rgb(live)), to_tensor(cache.rgb(ref))]))
        da, db = d[0].flatten(1).t(), d[1].flatten(1).t()
        i, j = mutual_nearest(da, db)
        truth = cell_matches(live, ref, dataset, STRIDE, cache)
        i, j = i.numpy(), j.numpy()
        ok = truth.valid[i]
        err = np.linalg.norm(centres[j[ok]] - truth.uv_b[i[ok]], axis=1)
        correct += int((err <= tolerance).sum())
        judged += int(ok.sum())
        matches += len(i)
        with_truth += int(truth.valid.sum())
    return {
        "precision": correct / max(judged, 1),
        "recall": correct / max(with_truth, 1),
        "mnn_matches": matches,
        "judged": judged,
        "cells_with_truth": with_truth,
        "frames": len(live_reference_pairs(dataset.domains[domain])),
    }


def load_descriptor(checkpoint: Path) -> PatchDescriptor:
    model = PatchDescriptor()
    model.load_state_dict(torch.load(checkpoint, map_location="cpu", weights_only=False)["model"])
    return model.eval()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="MNN patch-match precision/recall vs. the raw-pixel baseline")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--domains", default="office,hallway")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--tolerance", type=float, default=16.0, help="pixels")
    p.add_argument("--out", type=Path, help="write the results here as JSON")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    dataset = Dataset.load(args.data)
    model = load_descriptor(args.checkpoint)
    cache = FrameCache()
    results = {}
    for domain in args.domains.split(","):
        results[domain] = {
            "descriptor": evaluate(model, dataset, domain, args.tolerance, cache),
            "raw_pixels": evaluate(raw_patches, dataset, domain, args.tolerance, cache),
        }
        for name, r in results[domain].items():
            print(
                f"{domain:9s} {name:11s} precision {r['precision']:.3f} recall {r['recall']:.3f} "
                f"({r['mnn_matches']} MNN matches, {r['frames']} frames)"
            )
    summary = {"data": str(args.data), "data_seed": dataset.seed, "tolerance_px": args.tolerance, "domains": results}
    if args.out:
        args.out.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
