"""What a perfect stage 1 could buy an exported detector on a domain: a diagnosis, not part of training.

Scores the detector on a ``changedet preprocess`` output as the service scores it (its input size, its
attention polarity, the probability at its default threshold, pixels pooled over the domain), each live
frame with two references:

- ``service``: the warped reference the service computed (``warped.png``), with the service's zero where
  it has no content (``seen.png``);
- ``true_warp``: the matched reference resampled at the simulator's ground-truth flow (depth and true
  poses, so a perfect alignment), black only where that flow leaves the reference;

and each again with the detections removed on static pixels that the reference cannot see (occluded
there or out of its view), ``+unseen_removed``. That last one is an upper bound, not a method: it takes
the change labels to know which unseen pixels to keep, as an uncertainty that finds every occlusion and
no change would.

If a domain's false changes stay with the true warp, they are the detector's, and no work on alignment
removes them (docs/results.md, thirteenth session: the store).

    python -m changedet_training.alignment_bound --model ../models/change_detector_int8.onnx \\
        --preprocessed ../data/training/pre-store-15 --domains store
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import onnx
import torch
from torch.nn import functional as F

from .data import preprocessed
from .data.detector import resample_by_flow
from .data.geometry import dense_flow
from .data.patches import to_tensor
from .data.sim import Camera, Dataset, Frame
from .rescore import OnnxDetector
from .train_detector import _prf

VARIANTS = ("service", "service+unseen_removed", "true_warp", "true_warp+unseen_removed")


def true_warp(live: Frame, ref: Frame, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """The reference ``ref`` resampled onto the live frame at the ground-truth flow ([3,H,W] in [0,1], black
    where the flow leaves the reference), and the live pixels the reference sees ([H,W] bool)."""
    flow, seen = dense_flow(live.depth_m(), live.pose, ref.depth_m(), ref.pose, camera)
    return resample_by_flow(to_tensor(ref.rgb()), flow), torch.from_numpy(seen)


def bound(
    model: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
    samples: list[preprocessed.StoredSample],
    pairs: list[tuple[Frame, Frame]],
    camera: Camera,
    threshold: float,
) -> dict[str, dict[str, float]]:
    """Pooled precision / recall / F1 of ``model`` per variant (``VARIANTS``); ``pairs`` holds each sample's
    (live, matched reference) frames of the data set."""
    counts = {v: [0, 0, 0] for v in VARIANTS}
    size = tuple(samples[0].mask.shape) if samples else (0, 0)
    with torch.no_grad():
        for sample, (live, ref) in zip(samples, pairs, strict=True):
            warped, seen = true_warp(live, ref, camera)
            warped = F.interpolate(warped[None], size=size, mode="bilinear", align_corners=False)
            seen = F.interpolate(seen[None, None].float(), size=size, mode="nearest")[0, 0].bool()
            truth = sample.mask.bool()
            keep = seen | truth
            live_t = sample.live[None].float() / 255.0
            att = sample.attention[None]
            service = sample.reference[None].float() / 255.0
            for name, reference, valid in (("service", service, sample.seen), ("true_warp", warped, None)):
                pred = model(live_t, reference, att)[0, 0] >= threshold
                if valid is not None:
                    pred = pred & valid
                for variant, p in ((name, pred), (f"{name}+unseen_removed", pred & keep)):
                    c = counts[variant]
                    c[0] += int((p & truth).sum())
                    c[1] += int((p & ~truth).sum())
                    c[2] += int((~p & truth).sum())
    return {v: {**_prf(*c), "tp": c[0], "fp": c[1], "fn": c[2]} for v, c in counts.items()}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, required=True, help="exported change detector (ONNX)")
    p.add_argument("--preprocessed", type=Path, required=True, help="`changedet preprocess` output")
    p.add_argument("--domains", required=True, help="domains of that output to score, pooled together")
    p.add_argument("--threshold", type=float, help="default: the model's threshold on the probability alone")
    p.add_argument("--every", type=int, default=1, help="score every N-th frame only")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, help="also write the figures here (JSON)")
    args = p.parse_args(argv)
    meta = {m.key: m.value for m in onnx.load(str(args.model), load_external_data=False).metadata_props}
    threshold = args.threshold if args.threshold is not None else float(meta["changedet.threshold_without_uncertainty"])
    domains = args.domains.split(",")
    samples, manifest = preprocessed.detector_samples(args.model, meta, args.preprocessed, domains)
    dataset = Dataset.load(manifest["dataset"])
    frames = {(f.domain, f.run, f.index): f for d in dataset.domains.values() for r in d.runs for f in r.frames}
    records = [r for r in manifest["frames"] if r["domain"] in domains]
    pairs = [
        (frames[(r["domain"], r["run"], r["index"])], frames[(r["domain"], r["reference"][0], r["reference"][1])])
        for r in records
    ]
    figures = bound(
        OnnxDetector(args.model, args.threads), samples[:: args.every], pairs[:: args.every], dataset.camera, threshold
    )
    for variant, f in figures.items():
        print(f"{variant:26s} P {f['precision']:.3f}  R {f['recall']:.3f}  F1 {f['f1']:.3f}")
    if args.out:
        args.out.write_text(json.dumps({"threshold": threshold, "frames": len(samples[:: args.every]), **figures}, indent=2))


if __name__ == "__main__":
    main()
