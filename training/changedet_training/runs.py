"""Seeding, resumable checkpoints and the training log shared by both training scripts.

Training runs for up to 90 minutes on two cores and may be cut off, so a run is a directory: ``last.pt``
(model, optimiser, step, RNG states) rewritten atomically every few hundred steps, and ``train.log``
appended to. Starting the same command again resumes from ``last.pt``.
"""

from __future__ import annotations

import json
import logging
import os
import random
import time
from pathlib import Path

import numpy as np
import torch



def add_training_arguments(parser, *, steps: int, lr: float, checkpoint_every: int) -> None:
    """Adds the arguments every training script shares: run directory, budget, optimiser, seed, threads."""
    parser.add_argument("--run", type=Path, required=True, help="run directory: checkpoints and train.log")
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--batch", type=int, default=2, help="samples (frame pairs) per step")
    parser.add_argument("--lr", type=float, default=lr)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--checkpoint-every", type=int, default=checkpoint_every)
    parser.add_argument("--max-minutes", type=float, default=None, help="stop (resumably) after this long")


def optimise(optimiser: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """One gradient step on `loss`."""
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()


def past_budget(started: float, max_minutes: float | None) -> bool:
    """Whether a run that began at `started` (time.monotonic) has used its `--max-minutes`."""
    return max_minutes is not None and time.monotonic() - started > 60 * max_minutes

def seed_everything(seed: int) -> random.Random:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return random.Random(seed)


def setup_log(run_dir: Path) -> logging.Logger:
    run_dir.mkdir(parents=True, exist_ok=True)
    log = logging.getLogger(f"changedet.{run_dir}")
    if not log.handlers:
        log.setLevel(logging.INFO)
        handler = logging.FileHandler(run_dir / "train.log")
        handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
        log.addHandler(handler)
    return log


def save_checkpoint(
    path: Path, model: torch.nn.Module, optimiser: torch.optim.Optimizer, step: int, rng: random.Random, extra: dict
) -> None:
    """Write to a temporary file and rename, so a kill mid-write never leaves a broken checkpoint."""
    state = {
        "model": model.state_dict(),
        "optimiser": optimiser.state_dict(),
        "step": step,
        "rng": rng.getstate(),
        "torch_rng": torch.get_rng_state(),
        "numpy_rng": np.random.get_state(),
        "extra": extra,
    }
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(
    path: Path, model: torch.nn.Module, optimiser: torch.optim.Optimizer | None, rng: random.Random
) -> tuple[int, dict]:
    """Restore everything ``save_checkpoint`` wrote; returns (step, extra)."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    model.load_state_dict(state["model"])
    if optimiser is not None:
        optimiser.load_state_dict(state["optimiser"])
    rng.setstate(state["rng"])
    torch.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])
    return state["step"], state["extra"]


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
