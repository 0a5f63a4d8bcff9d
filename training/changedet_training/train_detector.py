"""Training of the change detector (CSCDNet or its light variant) with pixel-wise cross-entropy.

CSCDNet's recipe is the default: 2-class softmax cross-entropy per pixel, Adam at 1e-4, whole frames.
What the shipped detector uses on top (``losses.py``, ``data/crops.py`` and ``data/augment.py`` say why):
``--change-weight`` (``auto``: the background/change pixel ratio of the training set, at most
``AUTO_WEIGHT_CAP``), ``--dice``, ``--crop`` (aligned random crops, more steps per CPU-minute),
``--lr-schedule cosine`` (decay to 0 by the last step, computed from the step so a resumed run continues
it), ``--augment-shared`` / ``--augment-appear`` (objects pasted into both frames, or into the live
frame only); ``--augment-deform`` / ``--augment-relight`` (the reference slightly misaligned, one frame
relit), ``--augment-attention`` (extra attention cells switched on), ``--augment-shared-attended``
(the cells of objects pasted into both frames attended) and ``--augment-disappear`` (objects pasted into
the reference only, removals) were tried and are not in the Makefile recipe (docs/results.md, seventh,
thirtieth, thirty-first and thirty-fourth sessions). Seeded; the run
directory holds a resumable ``last.pt``, ``train.log`` and, at the end, ``metrics.json``: pixel
precision/recall/F1 on the validation run at 0.5 and at the threshold of 0.01–0.95
that maximises F1 there, scored both ways the service can score (probability × alignment certainty, and
probability alone, for the pipeline source; see ``pixel_metrics``): the export records the better scoring
as ``changedet.uncertainty_product`` and each scoring's threshold; test sites never choose them.

Two data sources:

- ``--warp pipeline --preprocessed DIR [DIR …] --polarity P``: the output of ``changedet preprocess`` (the
  service's own warping and attention, ``data/preprocessed.py``), one directory per site; ``--polarity none``
  trains the baseline without attention (attention = ones). This is what the shipped detector is trained
  on. A model trained on one site learns that room: on the training site (other live runs) the first
  such model reached F1 0.16, on an unseen site of the same domain 0.004. So the shipped detector trains
  on several sites and validates on a site it never saw (``--val-preprocessed DIR``); without it the live
  run ``--val-run`` of every training site is held out.
- ``--warp gt-flow --data DIR``: the development source (ground-truth flow warping, attention = ones;
  ``data/detector.py``), labelled so in the model's metadata.

    python -m changedet_training.train_detector --warp pipeline --preprocessed ../data/training/pre-flooring \
        --polarity inliers --domains flooring --arch cscdnet-lite --run ../data/training/checkpoints/det --steps 1500
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import asdict
from pathlib import Path

import torch
from tqdm import tqdm

from .data import detector as gt_flow
from .data import preprocessed
from .data.augment import Augment, augment
from .data.crops import random_crop
from .data.sim import Dataset
from .export import DETECTORS
from .losses import balanced_change_weight, change_fraction, change_loss
from .models.siamese import MaskGate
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
# Fine steps at the low end: a detector trained with a heavy change weight can peak there.
THRESHOLDS = [0.01, 0.02, 0.03, 0.04] + [round(0.05 * i, 2) for i in range(1, 20)]
AUTO_WEIGHT_CAP = 50.0


def _crop_size(text: str) -> tuple[int, int]:
    """``HxW`` (pixels, height first) → (H, W)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"crop must be HxW in pixels, e.g. 192x256, got {text!r}") from err
    return h, w


def _change_weight(text: str) -> str | float:
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"change weight must be a number or 'auto', got {text!r}") from err
    if value <= 0:
        raise argparse.ArgumentTypeError(f"change weight must be positive, got {value}")
    return value


def scheduled_lr(base: float, schedule: str, step: int, steps: int) -> float:
    """The learning rate for 0-based ``step`` of ``steps``: constant, or cosine from ``base`` to 0."""
    if schedule == "constant":
        return base
    return 0.5 * base * (1.0 + math.cos(math.pi * min(step, steps) / steps))


def _prf(tp: int, fp: int, fn: int) -> dict[str, float]:
    precision = tp / max(tp + fp, 1)
    recall = tp / max(tp + fn, 1)
    return {"precision": precision, "recall": recall, "f1": 2 * precision * recall / max(precision + recall, 1e-12)}


def pixel_metrics(model: torch.nn.Module, samples: list, batch: int, collate, certainty=None, seen=None) -> dict:
    """Pooled pixel precision/recall/F1 at 0.5 and at the F1-maximising threshold of ``THRESHOLDS``.

    With ``seen`` (samples → [N,H,W] bool) every score is 0 where it is false, as the service scores 0 where
    the warped reference has no content (``src/pipeline.rs``), so the thresholds are chosen on what it serves.

    With ``certainty`` (samples → [N,H,W] of 1 − u) both scores the service can threshold are measured: the
    probability times the alignment certainty (``with_uncertainty``, the paper's product) and the
    probability alone (``without_uncertainty``), each at its own best threshold. The one with the higher F1
    there becomes the model's default (``uncertainty_product``), and the top-level ``threshold`` /
    ``at_threshold`` are its figures: validation chooses the scoring as it chooses the threshold."""
    scorings = ["without_uncertainty"] + (["with_uncertainty"] if certainty is not None else [])
    counts = {name: {t: [0, 0, 0] for t in THRESHOLDS} for name in scorings}
    model.eval()
    with torch.no_grad():
        for i in range(0, len(samples), batch):
            chunk = samples[i : i + batch]
            live, ref, att, mask = collate(chunk)
            prob = model(live, ref, att)[:, 0]
            if seen is not None:
                prob = prob * seen(chunk)
            scores = {"without_uncertainty": prob}
            if certainty is not None:
                scores["with_uncertainty"] = prob * certainty(chunk)
            truth = mask.bool()
            for name, by_threshold in counts.items():
                for t, c in by_threshold.items():
                    pred = scores[name] >= t
                    c[0] += int((pred & truth).sum())
                    c[1] += int((pred & ~truth).sum())
                    c[2] += int((~pred & truth).sum())
    model.train()
    measured = {}
    for name, by_threshold in counts.items():
        prf = {t: _prf(*c) for t, c in by_threshold.items()}
        best = max(THRESHOLDS, key=lambda t: prf[t]["f1"])
        measured[name] = {**prf[0.5], "threshold": best, "at_threshold": prf[best]}
    if certainty is None:
        return {**measured["without_uncertainty"], "frames": len(samples)}
    product = measured["with_uncertainty"]["at_threshold"]["f1"] >= measured["without_uncertainty"]["at_threshold"]["f1"]
    chosen = measured["with_uncertainty" if product else "without_uncertainty"]
    return {**chosen, **measured, "uncertainty_product": product, "frames": len(samples)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, help="simulator data set (for --warp gt-flow)")
    p.add_argument("--preprocessed", type=Path, nargs="+", help="changedet preprocess outputs, one per site (--warp pipeline)")
    p.add_argument("--val-preprocessed", type=Path, help="preprocess output of a held-out site to validate on")
    p.add_argument("--polarity", choices=preprocessed.POLARITIES, default="none", help="attention (pipeline only)")
    p.add_argument("--arch", choices=sorted(DETECTORS), default="cscdnet-lite")
    p.add_argument("--warp", choices=["gt-flow", "pipeline"], required=True, help="data source (see above)")
    p.add_argument("--domains", default="flooring,store,office,hallway")
    p.add_argument("--val-run", default="live01", help="live run held out for validation in every domain")
    p.add_argument("--change-weight", type=_change_weight, default=1.0, help="cross-entropy weight of class 'change'")
    p.add_argument("--dice", type=float, default=0.0, help="weight of the soft Dice term (0: none)")
    p.add_argument("--crop", type=_crop_size, default=None, help="train on aligned random HxW crops")
    p.add_argument("--lr-schedule", choices=["constant", "cosine"], default="constant")
    p.add_argument("--augment-shared", type=float, default=0.0, help="chance per sample of a paste into both frames")
    p.add_argument("--augment-appear", type=float, default=0.0, help="chance per sample of a paste into the live frame")
    p.add_argument(
        "--augment-disappear", type=float, default=0.0, help="chance per sample of a paste into the reference only"
    )
    p.add_argument("--augment-deform", type=float, default=0.0, help="chance per sample of a deformed reference")
    p.add_argument("--augment-relight", type=float, default=0.0, help="chance per sample of one frame relit")
    p.add_argument(
        "--augment-attention", type=float, default=0.0, help="chance per sample of extra attention cells switched on"
    )
    p.add_argument(
        "--augment-shared-attended",
        type=float,
        default=0.0,
        help="chance per shared paste that its cells are attended too",
    )
    p.add_argument(
        "--gate-start",
        type=float,
        default=None,
        help="strength in (0,1) every mask gate starts from (gated archs; default: the gate's own, 0.88)",
    )
    add_training_arguments(p, steps=120, lr=1e-4, checkpoint_every=50)
    args = p.parse_args(argv)
    try:
        augmentation = Augment(
            shared=args.augment_shared,
            appear=args.augment_appear,
            disappear=args.augment_disappear,
            deform=args.augment_deform,
            relight=args.augment_relight,
            attention=args.augment_attention,
            shared_attended=args.augment_shared_attended,
        )
    except ValueError as err:
        p.error(str(err))

    torch.set_num_threads(args.threads)
    rng = seed_everything(args.seed)
    model = DETECTORS[args.arch]()
    cfg = model.config
    if args.gate_start is not None:
        gates = [m for m in model.modules() if isinstance(m, MaskGate)]
        if not gates:
            p.error(f"--gate-start: arch {args.arch} has no mask gates")
        try:
            for gate in gates:
                gate.start_at(args.gate_start)
        except ValueError as err:
            p.error(f"--gate-start: {err}")
    log = setup_log(args.run)
    domains = args.domains.split(",")
    if args.warp == "pipeline":
        if args.preprocessed is None:
            p.error("--warp pipeline needs --preprocessed")
        def load(root: Path) -> tuple[list, dict]:
            return preprocessed.load_samples(root, domains, args.polarity, cfg.input_size, cfg.attention_grid)

        sites = [load(root) for root in args.preprocessed]
        if args.val_preprocessed is None:
            train = [s for samples, _ in sites for s in samples if s.run != args.val_run]
            val = [s for samples, _ in sites for s in samples if s.run == args.val_run]
            info_val = {}
        else:
            train = [s for samples, _ in sites for s in samples]
            val, val_manifest = load(args.val_preprocessed)
            info_val = {"val_data": val_manifest["dataset"], "val_data_seed": val_manifest["dataset_seed"]}
        collate, certainty, seen = preprocessed.collate, preprocessed.certainty, preprocessed.seen
        data = [m["dataset"] for _, m in sites]
        data_seed = [m["dataset_seed"] for _, m in sites]
        half_lengths = sorted({m["sequence_half_length"] for _, m in sites})
        # Stage 1 with the data set's camera (`preprocess --camera`) is another input distribution: the
        # sites of one model all have it or all lack it, and its label says which.
        manifests = [m for _, m in sites] + ([val_manifest] if args.val_preprocessed is not None else [])
        cameras = {bool(m.get("camera", False)) for m in manifests}
        if len(cameras) > 1:
            p.error("--preprocessed / --val-preprocessed: some outputs were preprocessed with --camera, some without")
        flag = " --camera" if cameras == {True} else ""
        label = (
            f"pipeline: changedet preprocess{flag} (T={'/'.join(map(str, half_lengths))}), attention {args.polarity}"
        )
        polarity = args.polarity
    else:
        if args.data is None:
            p.error("--warp gt-flow needs --data")
        dataset = Dataset.load(args.data)
        live_runs = {r.id for d in domains for r in dataset.domains[d].runs_of("live")}
        grid = cfg.attention_grid
        train = gt_flow.gt_flow_samples(dataset, domains, live_runs - {args.val_run}, cfg.input_size, grid)
        val = gt_flow.gt_flow_samples(dataset, domains, {args.val_run}, cfg.input_size, grid)
        collate, certainty, seen = gt_flow.collate, None, None
        data, data_seed, label, polarity = str(args.data), dataset.seed, DEV_LABEL, "none"
        info_val = {}
    if not train or not val:
        p.error(f"no training or validation frames (val run {args.val_run!r}): {len(train)} / {len(val)}")
    fraction = change_fraction([s.mask for s in train])
    change_weight = (
        balanced_change_weight(fraction, AUTO_WEIGHT_CAP) if args.change_weight == "auto" else args.change_weight
    )
    optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
    info = {
        "arch": cfg.arch,
        "data": data,
        "data_seed": data_seed,
        "domains": domains,
        "val_run": None if args.val_preprocessed else args.val_run,
        **info_val,
        "seed": args.seed,
        "warp": args.warp,
        "polarity": polarity,
        "label": label,
        "loss": {"change_fraction": fraction, "change_weight": change_weight, "dice": args.dice},
        "crop": list(args.crop) if args.crop else None,
        "lr": args.lr,
        "lr_schedule": args.lr_schedule,
        "augment": asdict(augmentation) if augmentation.active else None,
        "gate_start": args.gate_start,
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
        batch = collate([train[rng.randrange(len(train))] for _ in range(args.batch)])
        batch = random_crop(batch, args.crop, rng) if args.crop else batch
        live, ref, att, mask = augment(batch, augmentation, rng) if augmentation.active else batch
        for group in optimiser.param_groups:
            group["lr"] = scheduled_lr(args.lr, args.lr_schedule, step, args.steps)
        loss = change_loss(model.logits(live, ref, att), mask, change_weight, args.dice)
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
        metrics = {"val": pixel_metrics(model, val, args.batch, collate, certainty, seen), "steps": step}
        write_json(args.run / "metrics.json", metrics)
        log.info("done at step %d: %s", step, metrics)


if __name__ == "__main__":
    main()
