"""FlowNet2-style correlation built from standard tensor ops, so that it exports to plain ONNX.

``corr[n, k, y, x] = mean_c f1[n, c, y, x] · f2[n, c, y + dy_k, x + dx_k]`` for displacements
``dy, dx ∈ {−D, −D+s, …, D}`` (kernel size 1, max displacement D, stride s), zero outside f2, followed by
LeakyReLU(0.1) as in CSCDNet. Channel k runs over dy (outer) then dx (inner). With D = 20 and s = 2 that
is 21 × 21 = 441 channels.

The custom CUDA kernel of the original cannot be exported. The first export used one Slice, Mul and
ReduceMean per displacement (130 of each in ``cscdnet-lite``): plain ONNX, but ONNX Runtime spent about
half of the int8 detector's time in those ≈ 600 small memory-bound nodes. ``correlate`` now computes the
same products as batched matrix products: each image row is cut into tiles of ``TILE`` pixels, a tile's
f1 vectors are multiplied by the f2 vectors of every cell its displacements can reach (one Gather, the
candidates as rows so that only f1 and the output are transposed), and the wanted band is picked out of
the product (one GatherElements). That computes a few times more products than needed, but as one MatMul:
5–13× faster in ONNX Runtime at the lite model's two levels (docs/results.md, ninth session).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def displacements(max_displacement: int, stride: int) -> list[tuple[int, int]]:
    """(dy, dx) in channel order."""
    steps = range(-max_displacement, max_displacement + 1, stride)
    return [(dy, dx) for dy in steps for dx in steps]


TILE = 16
"""Pixels of an image row per matrix product in ``correlate``."""


def correlate(f1: torch.Tensor, f2: torch.Tensor, max_displacement: int, stride: int) -> torch.Tensor:
    """Raw correlation (no activation): [N, C, H, W] × 2 → [N, K, H, W]."""
    d = max_displacement
    n, c, h, w = f1.shape
    steps = torch.arange(-d, d + 1, stride)
    k = len(steps)
    tiles = -(-w // TILE)
    width = tiles * TILE  # the row padded to whole tiles
    span = TILE + 2 * d  # f2 columns a tile's displacements reach
    # f2 zero-padded by d (and to whole tiles), channels last, cells flattened: [N, (H+2d)(width+2d), C].
    padded = F.pad(f2, (d, d + width - w, d, d)).permute(0, 2, 3, 1).reshape(n, -1, c)
    # Per row y and tile t, the cells rows y+d+dy (each dy) × columns t·TILE + [0, span): [H, tiles, k·span].
    rows = torch.arange(h)[:, None] + d + steps[None, :]
    cols = torch.arange(tiles)[:, None] * TILE + torch.arange(span)[None, :]
    reach = (rows[:, None, :, None] * (width + 2 * d) + cols[None, :, None, :]).reshape(h, tiles, k * span)
    candidates = padded[:, reach]  # [N, H, tiles, k·span, C]
    tiled = F.pad(f1, (0, width - w)).reshape(n, c, h, tiles, TILE).permute(0, 2, 3, 1, 4)  # [N, H, tiles, C, TILE]
    products = candidates @ tiled  # [N, H, tiles, k·span, TILE]
    # Pixel i of a tile, displacement (dy, dx): row (dy's index)·span + i + d + dx of its product column.
    band = torch.arange(TILE)[None, :] + d + steps[:, None]  # [k over dx, TILE]
    pick = (torch.arange(k)[:, None, None] * span + band[None, :, :]).reshape(k * k, TILE)
    picked = torch.gather(products, 3, pick.expand(n, h, tiles, k * k, TILE))  # [N, H, tiles, K, TILE]
    return picked.permute(0, 3, 1, 2, 4).reshape(n, k * k, h, width)[:, :, :, :w] / c


def correlate_reference(f1: torch.Tensor, f2: torch.Tensor, max_displacement: int, stride: int) -> torch.Tensor:
    """Direct loop over pixels and displacements; slow, for tests only."""
    n, c, h, w = f1.shape
    disp = displacements(max_displacement, stride)
    out = torch.zeros(n, len(disp), h, w, dtype=f1.dtype)
    for k, (dy, dx) in enumerate(disp):
        for y in range(h):
            for x in range(w):
                yy, xx = y + dy, x + dx
                if 0 <= yy < h and 0 <= xx < w:
                    out[:, k, y, x] = (f1[:, :, y, x] * f2[:, :, yy, xx]).sum(dim=1) / c
    return out


class Correlation(nn.Module):
    def __init__(self, max_displacement: int = 20, stride: int = 2):
        super().__init__()
        self.max_displacement = max_displacement
        self.stride = stride

    @property
    def channels(self) -> int:
        return len(displacements(self.max_displacement, self.stride))

    def forward(self, f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(correlate(f1, f2, self.max_displacement, self.stride), 0.1)
