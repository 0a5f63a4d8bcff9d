"""Training-time augmentation that makes the detector compare the two frames instead of recognising objects.

Why: trained on flooring, where nearly every small vivid object in view *is* a change, the detector learned
"small vivid object ⇒ change". On the convenience store's shelves (hundreds of items from the same object
generator, ``src/sim/domains/mod.rs::small_object``) and in the hallway it then marks changes everywhere,
even when the live frame is the reference itself (docs/results.md, fifth session: 10–19 K changed pixels
per identical store pair, 0 on flooring). Three augmentations, applied per sample after the crop:

- **shared distractors** (``shared``): the changed objects of another sample of the batch (its live pixels
  under its change mask, moved by a random offset) are pasted into *both* frames, the reference copy moved
  again by up to ``max_shift`` px and its brightness scaled by up to ±``gain`` (a warped reference is never
  exact); the label there becomes "no change". The network sees objects that are in both frames.
- **pasted changes** (``appear``): the same kind of pasted objects in the live frame only, labelled
  "changed", with the attention cells under them set to 1 (an object the reference cannot explain is what
  the attention marks). Positives then come from more than the five training sites' own changes.
- **photometric** (``photometric``, on by default): one random per-channel gain (0.8–1.2) and channel order
  for both frames of a sample, so colour alone says nothing about change.

The draws use the training run's seeded ``random.Random``, so a resumed or repeated run sees the same
batches.
"""

from __future__ import annotations

import itertools
import random
from dataclasses import dataclass

import torch
from torch.nn import functional as F

CHANNEL_ORDERS = list(itertools.permutations(range(3)))


@dataclass(frozen=True)
class Augment:
    """Probabilities per sample and the misalignment of a shared paste (see the module doc)."""

    shared: float = 0.5
    appear: float = 0.25
    max_shift: int = 2
    gain: float = 0.1
    photometric: bool = True

    def __post_init__(self) -> None:
        if not (0.0 <= self.shared <= 1.0 and 0.0 <= self.appear <= 1.0 and self.shared + self.appear <= 1.0):
            raise ValueError(f"shared ({self.shared}) and appear ({self.appear}) must be probabilities summing to ≤ 1")
        if self.max_shift < 0 or not 0.0 <= self.gain < 1.0:
            raise ValueError(f"max_shift must be ≥ 0 and gain in [0, 1), got {self.max_shift} and {self.gain}")


def _shifted(t: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    return torch.roll(t, shifts=(dy, dx), dims=(-2, -1))


def _cells(pixels: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """[H,W] bool → [h,w] bool: the attention cells that hold any of ``pixels``."""
    return F.adaptive_max_pool2d(pixels[None, None].float(), grid)[0, 0] > 0


def augment(
    batch: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], config: Augment, rng: random.Random
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Augmented copies of (live [N,3,H,W] in [0,1], reference, attention [N,1,h,w], mask [N,H,W])."""
    live, ref, att, mask = (t.clone() for t in batch)
    n, (H, W) = live.shape[0], live.shape[-2:]
    objects = mask.bool()
    with_objects = [j for j in range(n) if objects[j].any()]
    for i in range(n):
        draw = rng.random()
        donors = [j for j in with_objects if j != i]
        if draw < config.shared + config.appear and donors:
            j = rng.choice(donors)
            dy, dx = rng.randrange(-H // 2, H // 2), rng.randrange(-W // 2, W // 2)
            where, pixels = _shifted(objects[j], dy, dx), _shifted(batch[0][j], dy, dx)
            live[i] = torch.where(where, pixels, live[i])
            if draw < config.shared:
                sy, sx = (rng.randint(-config.max_shift, config.max_shift) for _ in range(2))
                gain = 1.0 + rng.uniform(-config.gain, config.gain)
                ref_where = _shifted(where, sy, sx)
                ref[i] = torch.where(ref_where, (_shifted(pixels, sy, sx) * gain).clamp(0, 1), ref[i])
                mask[i][where | ref_where] = 0
            else:
                mask[i][where] = 1
                att[i, 0][_cells(where, att.shape[-2:])] = 1.0
        if not config.photometric:
            continue
        order = list(rng.choice(CHANNEL_ORDERS))
        gains = torch.tensor([rng.uniform(0.8, 1.2) for _ in range(3)]).view(3, 1, 1)
        live[i] = (live[i][order] * gains).clamp(0, 1)
        ref[i] = (ref[i][order] * gains).clamp(0, 1)
    return live, ref, att, mask
