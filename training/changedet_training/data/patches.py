"""Patch correspondences between two frames for descriptor training and evaluation.

For every cell centre of the stride-16 grid of frame A, true poses and rendered depth say where the same
surface lands in frame B (``geometry.correspond``, with the occlusion check). Changed pixels (the live
mask) are dropped: the other frame does not show that surface.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

import numpy as np
import torch

from .geometry import correspond, grid_centres, sample_nearest
from .pairs import live_reference_pairs
from .sim import Dataset, Frame


@dataclass
class CellMatches:
    """Per cell of A's grid (row-major): where it lands in B (pixels) and whether that is valid."""

    uv_b: np.ndarray  # (N, 2) float
    valid: np.ndarray  # (N,) bool


def cell_matches(a: Frame, b: Frame, dataset: Dataset, stride: int, cache: FrameCache) -> CellMatches:
    k = dataset.camera.intrinsics
    uv = grid_centres(k.width, k.height, stride)
    uv_b, valid = correspond(uv, cache.depth(a), a.pose, cache.depth(b), b.pose, dataset.camera)
    valid &= ~sample_nearest(cache.mask(a), uv) & ~sample_nearest(cache.mask(b), np.clip(uv_b, 0, None))
    return CellMatches(uv_b, valid)


class FrameCache:
    """Decoded frames kept in memory: a training epoch revisits each frame many times."""

    def __init__(self) -> None:
        self._rgb: dict[str, np.ndarray] = {}
        self._depth: dict[str, np.ndarray] = {}
        self._mask: dict[str, np.ndarray] = {}

    def rgb(self, f: Frame) -> np.ndarray:
        if f.rgb_path not in self._rgb:
            self._rgb[f.rgb_path] = f.rgb()
        return self._rgb[f.rgb_path]

    def depth(self, f: Frame) -> np.ndarray:
        if f.depth_path not in self._depth:
            self._depth[f.depth_path] = f.depth_m()
        return self._depth[f.depth_path]

    def mask(self, f: Frame) -> np.ndarray:
        key = f.mask_path or f.depth_path
        if key not in self._mask:
            self._mask[key] = f.mask()
        return self._mask[key]


def training_pairs(
    dataset: Dataset, domains: list[str], ref_offsets: tuple[int, ...] = (1, 2)
) -> list[tuple[Frame, Frame]]:
    """Live↔nearest-reference pairs (different lighting and sensor), plus reference frames against their
    neighbours in the same run (larger viewpoint changes, same lighting; photometric augmentation covers
    the rest)."""
    pairs = []
    for name in domains:
        domain = dataset.domains[name]
        pairs += live_reference_pairs(domain)
        for run in domain.runs_of("reference"):
            for i, f in enumerate(run.frames):
                pairs += [(f, run.frames[i + o]) for o in ref_offsets if i + o < len(run.frames)]
    return pairs


def to_tensor(rgb: np.ndarray) -> torch.Tensor:
    """H×W×3 uint8 → 3×H×W float32 in [0,1]."""
    return torch.from_numpy(np.array(rgb, copy=True)).permute(2, 0, 1).float().div(255.0)


def photometric_jitter(image: torch.Tensor, rng: random.Random) -> torch.Tensor:
    """Random per-channel gain, brightness and gamma: the simulator varies lighting and sensor by run,
    and more variation than it renders keeps the descriptor from keying on colour."""
    gain = torch.tensor([rng.uniform(0.8, 1.2) for _ in range(3)]).view(3, 1, 1)
    gamma = rng.uniform(0.7, 1.4)
    out = (image * gain * rng.uniform(0.6, 1.4)).clamp(0, 1).pow(gamma)
    return (out + torch.randn_like(out) * rng.uniform(0.0, 0.02)).clamp(0, 1)
