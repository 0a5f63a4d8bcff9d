"""Training of the change detector (CSCDNet or its light variant) with pixel-wise cross-entropy.

As in CSCDNet: 2-class softmax cross-entropy per pixel, Adam at 1e-4. Seeded; the run directory holds a
resumable ``last.pt``, ``train.log`` and, at the end, ``metrics.json`` (pixel precision/recall/F1 at 0.5
on the validation runs).

Only the development data source exists so far (``--warp gt-flow``: ground-truth flow warping,
attention = ones; see ``data/detector.py``). A model trained this way is labelled so in its metadata.

    python -m changedet_training.train_detector --data ../data/training/sim-small --arch cscdnet-lite \
        --warp gt-flow --run ../data/training/checkpoints/detector-lite-dev --steps 120
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torch.nn import functional as F
from tqdm import tqdm

from .data.detector import collate, gt_flow_samples
from .data.sim import Dataset
from .export import DETECTORS
from .runs import (
    add_training_arguments,
    optimise,
    past_budget,
    load_checkpoint,
    save_checkpoint,
    seed_everything,
    setup_log,
    write_json,
)

DEV_LABEL = "development: GT-flow warping, attention=ones"


def pixel_metrics(model: torch.nn.Module, samples: list, batch: int, threshold: float = 0.5) -> dict[str, float]:
    tp = fp = fn = 0
    model.eval()
    with torch.no_grad():
        for i in range(0, len(samples), batch):
            live, ref, att, mask = collate(samples[i : i + batch])
            pred = model(live, ref, att)[:, 0] >= threshold
            truth = mask.bool()
            tp += int((pred & truth).sum())
            fp += int((pred & ~truth).sum())
            fn += int((~pred & truth).sum())
    model.train()
    precision = tp / max(tp + fp, 1)
    recall = tp / max(tp + fn, 1)
    return {
        "precision": precision,
        "recall": recall,
        "f1": 2 * precision * recall / max(precision + recall, 1e-12),
        "frames": len(samples),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--arch", choices=sorted(DETECTORS), default="cscdnet-lite")
    p.add_argument(
        "--warp",
        choices=["gt-flow"],
        required=True,
        help="data source; gt-flow is the development source (no changedet preprocess yet)",
    )
    p.add_argument("--domains", default="flooring,store,office,hallway")
    p.add_argument("--val-run", default="live01", help="live run held out for validation in every domain")
    add_training_arguments(p, steps=120, lr=1e-4, checkpoint_every=50)
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    rng = seed_everything(args.seed)
    log = setup_log(args.run)
    model = DETECTORS[args.arch]()
    cfg = model.config
    dataset = Dataset.load(args.data)
    domains = args.domains.split(",")
    live_runs = {r.id for d in domains for r in dataset.domains[d].runs_of("live")}
    train = gt_flow_samples(dataset, domains, live_runs - {args.val_run}, cfg.input_size, cfg.attention_grid)
    val = gt_flow_samples(dataset, domains, {args.val_run}, cfg.input_size, cfg.attention_grid)
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    info = {
        "arch": cfg.arch,
        "data": str(args.data),
        "data_seed": dataset.seed,
        "domains": domains,
        "val_run": args.val_run,
        "seed": args.seed,
        "warp": args.warp,
        "label": DEV_LABEL,
    }
    step = 0
    ckpt = args.run / "last.pt"
    if ckpt.exists():
        step, _ = load_checkpoint(ckpt, model, optimiser, rng)
        log.info("resumed at step %d", step)
    else:
        log.info("start: %s train=%d val=%d args=%s", info, len(train), len(val), vars(args))
    model.train()
    started = time.monotonic()
    bar = tqdm(total=args.steps, initial=step, desc=cfg.arch, dynamic_ncols=True)
    while step < args.steps:
        live, ref, att, mask = collate([train[rng.randrange(len(train))] for _ in range(args.batch)])
        loss = F.cross_entropy(model.logits(live, ref, att), mask)
        optimise(optimiser, loss)
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.4f}")
        if step % 10 == 0:
            log.info("step %d loss %.5f", step, loss.item())
        out_of_time = past_budget(started, args.max_minutes)
        if step % args.checkpoint_every == 0 or step == args.steps or out_of_time:
            save_checkpoint(ckpt, model, optimiser, step, rng, info)
        if out_of_time:
            log.info("stopping at step %d (max-minutes); run again to resume", step)
            break
    bar.close()
    if step >= args.steps:
        metrics = {"val": pixel_metrics(model, val, args.batch), "steps": step}
        write_json(args.run / "metrics.json", metrics)
        log.info("done at step %d: %s", step, metrics)


if __name__ == "__main__":
    main()
