"""Random crops of a training batch that keep the attention grid aligned with the pixels.

A crop costs the detector in proportion to its area, so 192×256 crops of the 384×512 input give four
times the steps per CPU-minute; the network is fully convolutional and is still exported, validated and
served at its full input size. The attention grid must be cropped with the pixels: an offset is only
allowed where it falls on a cell boundary and on a multiple of 64 px (the network's coarsest stride), so
the cropped grid is exactly the cells under the cropped pixels (30 × 40 cells over 384 × 512 px: one
offset step = 64 px = 5 cells).
"""

from __future__ import annotations

import random

import torch

STRIDE = 64


def offset_step(pixels: int, cells: int) -> int:
    """The smallest multiple of ``STRIDE`` pixels that is a whole number of attention cells."""
    for k in range(1, pixels // STRIDE + 1):
        if (k * STRIDE * cells) % pixels == 0:
            return k * STRIDE
    raise ValueError(f"{pixels} px over {cells} cells has no crop offset on a multiple of {STRIDE} px")


def random_crop(
    batch: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], crop: tuple[int, int], rng: random.Random
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Crops (live [N,3,H,W], reference, attention [N,1,h,w], mask [N,H,W]) to ``crop`` (height, width),
    at an aligned offset drawn per sample."""
    live, ref, att, mask = batch
    (H, W), (h, w) = live.shape[-2:], att.shape[-2:]
    ch, cw = crop
    steps = (offset_step(H, h), offset_step(W, w))
    if ch > H or cw > W or ch % steps[0] or cw % steps[1]:
        raise ValueError(f"crop {ch}×{cw} must fit {H}×{W} and be a multiple of {steps[0]}×{steps[1]} px")
    out: list[list[torch.Tensor]] = [[], [], [], []]
    for i in range(live.shape[0]):
        y = steps[0] * rng.randrange((H - ch) // steps[0] + 1)
        x = steps[1] * rng.randrange((W - cw) // steps[1] + 1)
        gy, gx, gh, gw = y * h // H, x * w // W, ch * h // H, cw * w // W
        out[0].append(live[i, :, y : y + ch, x : x + cw])
        out[1].append(ref[i, :, y : y + ch, x : x + cw])
        out[2].append(att[i, :, gy : gy + gh, gx : gx + gw])
        out[3].append(mask[i, y : y + ch, x : x + cw])
    return tuple(torch.stack(parts) for parts in out)  # type: ignore[return-value]
