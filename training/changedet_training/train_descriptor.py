"""Self-supervised training of the patch descriptor from simulator correspondences.

Each step takes a pair of frames (live vs. nearest reference, or two neighbouring reference frames),
describes both, and for every grid cell of one frame with a valid correspondence in the other asks the
descriptor to pick the cell its surface lands in among all cells of the other frame (InfoNCE, both
directions). Cells next to the true one are left out of the negatives: they overlap it, and the attention
stage's RANSAC tolerates a one-cell error.

    python -m changedet_training.train_descriptor --data ../data/training/sim-train \
        --domains flooring,store --run ../data/training/checkpoints/descriptor --steps 900
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch
from torch.nn import functional as F
from tqdm import tqdm

from .data.geometry import grid_centres
from .data.patches import FrameCache, cell_matches, photometric_jitter, to_tensor, training_pairs
from .data.sim import Dataset
from .models.patch_descriptor import PatchDescriptor
from .runs import (
    add_training_arguments,
    optimise,
    past_budget,
    load_checkpoint,
    save_checkpoint,
    seed_everything,
    setup_log,
)

TEMPERATURE = 0.07


def cosine_lr(step: int, steps: int, base: float) -> float:
    """Learning rate at ``step``: a closed form, so a resumed run follows the same schedule (replaying a
    torch scheduler on top of the restored optimiser's learning rate does not)."""
    return base * 0.5 * (1.0 + math.cos(math.pi * step / steps))


def nce_loss(
    desc_a: torch.Tensor,
    desc_b: torch.Tensor,
    uv_b: torch.Tensor,
    valid: torch.Tensor,
    centres: torch.Tensor,
    stride: int,
) -> torch.Tensor:
    """InfoNCE of A's cells against all of B's cells; target = the cell nearest to the correspondence.

    desc_*: [D, h, w]; uv_b: [h*w, 2] landing points in B; valid: [h*w]; centres: [h*w, 2] of B's grid.
    """
    if valid.sum() == 0:
        return desc_a.sum() * 0.0
    qa = desc_a.flatten(1).t()[valid]  # [M, D]
    kb = desc_b.flatten(1).t()  # [h*w, D]
    logits = qa @ kb.t() / TEMPERATURE
    dist = torch.cdist(uv_b[valid], centres)  # [M, h*w]
    target = dist.argmin(dim=1)
    near = (dist < 1.5 * stride) & (torch.arange(len(centres))[None] != target[:, None])
    return F.cross_entropy(logits.masked_fill(near, float("-inf")), target)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--domains", default="flooring,store")
    add_training_arguments(p, steps=900, lr=1e-3, checkpoint_every=100)
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    rng = seed_everything(args.seed)
    log = setup_log(args.run)
    dataset = Dataset.load(args.data)
    domains = args.domains.split(",")
    pairs = training_pairs(dataset, domains)
    k = dataset.camera.intrinsics
    model = PatchDescriptor()
    stride = model.stride
    centres = torch.from_numpy(grid_centres(k.width, k.height, stride)).float()
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    step = 0
    ckpt = args.run / "last.pt"
    if ckpt.exists():
        step, _ = load_checkpoint(ckpt, model, optimiser, rng)
        log.info("resumed at step %d", step)
    else:
        log.info(
            "start: data=%s seed=%d domains=%s pairs=%d args=%s",
            args.data,
            dataset.seed,
            domains,
            len(pairs),
            vars(args),
        )
    cache = FrameCache()
    model.train()
    started = time.monotonic()
    bar = tqdm(total=args.steps, initial=step, desc="descriptor", dynamic_ncols=True)
    while step < args.steps:
        images, matches = [], []
        for _ in range(args.batch):
            a, b = pairs[rng.randrange(len(pairs))]
            if rng.random() < 0.5:
                a, b = b, a
            images += [photometric_jitter(to_tensor(cache.rgb(f)), rng) for f in (a, b)]
            ab = cell_matches(a, b, dataset, stride, cache)
            ba = cell_matches(b, a, dataset, stride, cache)
            matches.append((ab, ba))
        for group in optimiser.param_groups:
            group["lr"] = cosine_lr(step, args.steps, args.lr)
        desc = model(torch.stack(images))
        losses = []
        for i, (ab, ba) in enumerate(matches):
            da, db = desc[2 * i], desc[2 * i + 1]
            for q, kd, m in ((da, db, ab), (db, da, ba)):
                losses.append(
                    nce_loss(q, kd, torch.from_numpy(m.uv_b).float(), torch.from_numpy(m.valid), centres, stride)
                )
        loss = torch.stack(losses).mean()
        optimise(optimiser, loss)
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.3f}")
        if step % 20 == 0:
            log.info("step %d loss %.4f lr %.2e", step, loss.item(), optimiser.param_groups[0]["lr"])
        out_of_time = past_budget(started, args.max_minutes)
        if step % args.checkpoint_every == 0 or step == args.steps or out_of_time:
            save_checkpoint(
                ckpt,
                model,
                optimiser,
                step,
                rng,
                {"data": str(args.data), "data_seed": dataset.seed, "domains": domains, "seed": args.seed},
            )
        if out_of_time:
            log.info("stopping at step %d (max-minutes); run again to resume", step)
            break
    bar.close()
    log.info("done at step %d", step)


if __name__ == "__main__":
    main()
