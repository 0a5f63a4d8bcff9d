"""Training-time augmentation that makes the detector compare the two frames instead of recognising objects.

Why: trained on flooring, where nearly every small vivid object in view *is* a change, the detector learned
"small vivid object ⇒ change". On the convenience store's shelves (hundreds of items from the same object
generator, ``src/sim/domains/mod.rs::small_object``) and in the hallway it then marks changes everywhere,
even when the live frame is the reference itself (docs/results.md, fifth session: 10–19 K changed pixels
per identical store pair, 0 on flooring). Augmentations, applied per sample after the crop:

- **shared distractors** (``shared``): the changed objects of another sample of the batch (its live pixels
  under its change mask, moved by a random offset) are pasted into *both* frames, the reference copy moved
  again by up to ``max_shift`` px and its brightness scaled by up to ±``gain`` (a warped reference is never
  exact); the label there becomes "no change". The network sees objects that are in both frames.
- **pasted changes** (``appear``): the same kind of pasted objects in the live frame only, labelled
  "changed", with the attention cells under them set to 1 (an object the reference cannot explain is what
  the attention marks). Positives then come from more than the five training sites' own changes.
- **removed objects** (``disappear``): the same kind of pasted objects in the *reference* only, labelled
  "changed" in the live frame (which shows what the object hid), with the attention cells under them set
  to 1. The pastes above only ever add an object to the live frame, so the detector saw a reference-only
  object just in the training sites' own removals: small objects far away on the floor. On the store's
  test site, where nearly every changed pixel is a removed box on a shelf, the shipped model gave a
  median change probability of 0.01 under a removed box that the warped reference shows plainly and the
  attention mask covers entirely (docs/results.md, thirty-fourth session).
- **photometric** (``photometric``, on by default): one random per-channel gain (0.8–1.2) and channel order
  for both frames of a sample, so colour alone says nothing about change.
- **deformed reference** (``deform``): the warped reference resampled through a smooth random displacement
  field (a 5×5 grid of offsets of at most ``max_deform`` px, bilinearly interpolated). Stage 1 never aligns
  exactly (median end-point error 2–9 px on the simulator's domains, docs/results.md): on textured scenes
  (the store's shelves) the detector then reports the misaligned copies as changes. The labels stay: a
  change is where the live frame shows what the reference does not, wherever the reference moves.
- **relighting** (``relight``): one frame of the pair (either) gets its own lighting change: per-channel
  gain (±``relight_gain``), a gamma of exp(±0.2) and a linear brightness ramp across the frame of up to
  ±15 %. Runs differ in illumination (``src/sim/runs.rs::sample_lighting``: tint, sun direction, lamps,
  exposure), and five training sites show the detector only some fifteen such pairs; labels stay.

- **attention false alarms** (``attention``): extra attention cells switched on, each unattended cell
  with one probability per sample drawn uniformly in [0, 1] (so from a few cells up to the whole frame);
  labels stay. On the training flooring sites the mask is a clean blob around each change (98 % of the
  changed pixels in a quarter of the frame), so "attended" alone predicts "changed" and the detector
  learns that shortcut instead of comparing the frames. On the store the mask flags a quarter of the
  frame where little changed, and the shortcut fails there (docs/results.md, thirtieth session). With
  the whole mask on, a sample is what the baseline sees. A no-op for the baseline, whose mask is all ones.
- **attended shared pastes** (``shared_attended``): a shared distractor's cells (both copies) switched on
  as well, so the mask flags an object that is in both frames. The false alarms of the unseen domains are
  not scattered cells but clusters on objects whose descriptors disagree between the frames (the store's
  shelves); here such a cluster looks exactly like the attention over a pasted change, and only comparing
  the frames tells the two apart. A no-op for the baseline.

The removed objects and the last four are off by default and not in the Makefile's recipe. With removed
objects in a quarter of the samples (2000 steps), the model with attention and its baseline both gained on
the three unseen domains and lost on flooring, its validation site included; at 1000 steps only the
validation moved, down (thirty-fourth session). Trained with the deformation and the relighting, the
flooring model scored better on the flooring test site and worse on the three unseen domains
(docs/results.md, seventh session). With the false alarms (half the samples), the model with attention
gained a little over two seeds but stayed below the baseline (thirtieth session). With every
shared paste attended, it lost on both seeds (thirty-first session). They stay as options so those
experiments can be repeated.

The draws use the training run's seeded ``random.Random``, so a resumed or repeated run sees the same
batches.
"""

from __future__ import annotations

import itertools
import math
import random
from dataclasses import dataclass

import torch
from torch.nn import functional as F

CHANNEL_ORDERS = list(itertools.permutations(range(3)))
# Control points per axis of a reference deformation, and the largest brightness ramp of a relighting.
DEFORM_GRID = 5
RAMP = 0.15


@dataclass(frozen=True)
class Augment:
    """Probabilities per sample and the misalignment of a shared paste (see the module doc)."""

    shared: float = 0.5
    appear: float = 0.25
    disappear: float = 0.0
    max_shift: int = 2
    gain: float = 0.1
    photometric: bool = True
    deform: float = 0.0
    max_deform: float = 4.0
    relight: float = 0.0
    relight_gain: float = 0.15
    attention: float = 0.0
    shared_attended: float = 0.0

    def __post_init__(self) -> None:
        if not (all(0.0 <= p <= 1.0 for p in self.pastes) and sum(self.pastes) <= 1.0):
            raise ValueError(
                f"shared ({self.shared}), appear ({self.appear}) and disappear ({self.disappear}) must be"
                " probabilities summing to ≤ 1"
            )
        if self.max_shift < 0 or not 0.0 <= self.gain < 1.0:
            raise ValueError(f"max_shift must be ≥ 0 and gain in [0, 1), got {self.max_shift} and {self.gain}")
        if not all(0.0 <= p <= 1.0 for p in self._tried):
            raise ValueError(
                f"deform ({self.deform}), relight ({self.relight}), attention ({self.attention}) and"
                f" shared_attended ({self.shared_attended}) must be probabilities"
            )
        if self.max_deform < 0 or not 0.0 <= self.relight_gain < 1.0:
            raise ValueError(
                f"max_deform must be ≥ 0 and relight_gain in [0, 1), got {self.max_deform} and {self.relight_gain}"
            )

    @property
    def pastes(self) -> tuple[float, ...]:
        """The probabilities of the pastes, one of which a sample may get (so they sum to at most 1)."""
        return (self.shared, self.appear, self.disappear)

    @property
    def _tried(self) -> tuple[float, ...]:
        """The probabilities of the tried augmentations, off by default (see the module doc)."""
        return (self.deform, self.relight, self.attention, self.shared_attended)

    @property
    def active(self) -> bool:
        """Whether anything beyond the shared photometric change happens (what a run records)."""
        return any(p > 0 for p in (*self.pastes, *self._tried))


def _shifted(t: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    return torch.roll(t, shifts=(dy, dx), dims=(-2, -1))


def _attend(attention: torch.Tensor, pixels: torch.Tensor) -> None:
    """Switches on, in place, the cells of ``attention`` [1,h,w] that hold any of ``pixels`` [H,W] bool."""
    cells = F.adaptive_max_pool2d(pixels[None, None].float(), attention.shape[-2:])[0, 0] > 0
    attention[0][cells] = 1.0


def _channel_gains(spread: float, rng: random.Random) -> torch.Tensor:
    """[3,1,1]: one gain per colour channel, uniform in [1 − ``spread``, 1 + ``spread``]."""
    return torch.tensor([rng.uniform(1.0 - spread, 1.0 + spread) for _ in range(3)]).view(3, 1, 1)


def deformed(image: torch.Tensor, max_px: float, rng: random.Random) -> torch.Tensor:
    """[3,H,W] resampled at x + d(x), d a smooth random field with |d| ≤ ``max_px`` per axis (zeros outside)."""
    H, W = image.shape[-2:]
    control = torch.tensor([rng.uniform(-max_px, max_px) for _ in range(2 * DEFORM_GRID * DEFORM_GRID)])
    field = F.interpolate(control.view(1, 2, DEFORM_GRID, DEFORM_GRID), size=(H, W), mode="bilinear", align_corners=True)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    # grid_sample's normalised coordinates (align_corners=False): pixel centre c ↦ (2c + 1) / size − 1.
    gx = (2 * (xs + field[0, 0]) + 1) / W - 1
    gy = (2 * (ys + field[0, 1]) + 1) / H - 1
    grid = torch.stack([gx, gy], -1)[None]
    return F.grid_sample(image[None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]


def relit(image: torch.Tensor, max_gain: float, rng: random.Random) -> torch.Tensor:
    """[3,H,W] in [0,1] under another light: per-channel gain, gamma and a linear ramp (black stays black)."""
    H, W = image.shape[-2:]
    gains = _channel_gains(max_gain, rng)
    gamma = math.exp(rng.uniform(-0.2, 0.2))
    angle, slope = rng.uniform(0.0, 2 * math.pi), rng.uniform(-RAMP, RAMP)
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, H), torch.linspace(-1, 1, W), indexing="ij")
    ramp = 1.0 + slope * (xs * math.cos(angle) + ys * math.sin(angle)).clamp(-1, 1)
    return (image.clamp(0, 1) ** gamma * gains * ramp).clamp(0, 1)


def with_false_alarms(attention: torch.Tensor, rng: random.Random) -> torch.Tensor:
    """[1,h,w] 0/1 → a copy with each unattended cell switched on with one probability drawn in [0, 1]."""
    share = rng.random()
    generator = torch.Generator().manual_seed(rng.getrandbits(63))
    extra = torch.rand(attention.shape, generator=generator) < share
    return attention.masked_fill(extra, 1.0)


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
        if draw < sum(config.pastes) and donors:
            j = rng.choice(donors)
            dy, dx = rng.randrange(-H // 2, H // 2), rng.randrange(-W // 2, W // 2)
            where, pixels = _shifted(objects[j], dy, dx), _shifted(batch[0][j], dy, dx)
            # Shared and appeared objects go into the live frame; a removed one only into the reference.
            into = ref if draw >= config.shared + config.appear else live
            into[i] = torch.where(where, pixels, into[i])
            if draw < config.shared:
                sy, sx = (rng.randint(-config.max_shift, config.max_shift) for _ in range(2))
                gain = 1.0 + rng.uniform(-config.gain, config.gain)
                ref_where = _shifted(where, sy, sx)
                ref[i] = torch.where(ref_where, (_shifted(pixels, sy, sx) * gain).clamp(0, 1), ref[i])
                mask[i][where | ref_where] = 0
                if config.shared_attended > 0 and rng.random() < config.shared_attended:
                    _attend(att[i], where | ref_where)
            else:
                # Appeared or removed: either way the live pixels under it show what the reference does not.
                mask[i][where] = 1
                _attend(att[i], where)
        if config.attention > 0 and rng.random() < config.attention:
            att[i] = with_false_alarms(att[i], rng)
        if config.deform > 0 and rng.random() < config.deform:
            ref[i] = deformed(ref[i], config.max_deform, rng)
        if config.photometric:
            order = list(rng.choice(CHANNEL_ORDERS))
            gains = _channel_gains(0.2, rng)
            live[i] = (live[i][order] * gains).clamp(0, 1)
            ref[i] = (ref[i][order] * gains).clamp(0, 1)
        if config.relight > 0 and rng.random() < config.relight:
            frame = live if rng.random() < 0.5 else ref
            frame[i] = relit(frame[i], config.relight_gain, rng)
    return live, ref, att, mask
