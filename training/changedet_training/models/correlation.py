"""FlowNet2-style correlation built from standard tensor ops, so that it exports to plain ONNX.

``corr[n, k, y, x] = mean_c f1[n, c, y, x] · f2[n, c, y + dy_k, x + dx_k]`` for displacements
``dy, dx ∈ {−D, −D+s, …, D}`` (kernel size 1, max displacement D, stride s), zero outside f2, followed by
LeakyReLU(0.1) as in CSCDNet. Channel k runs over dy (outer) then dx (inner). With D = 20 and s = 2 that
is 21 × 21 = 441 channels.

The custom CUDA kernel of the original cannot be exported; shifted slices of a zero-padded f2 can: one
Slice, Mul and ReduceMean per displacement.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def displacements(max_displacement: int, stride: int) -> list[tuple[int, int]]:
    """(dy, dx) in channel order."""
    steps = range(-max_displacement, max_displacement + 1, stride)
    return [(dy, dx) for dy in steps for dx in steps]


def correlate(f1: torch.Tensor, f2: torch.Tensor, max_displacement: int, stride: int) -> torch.Tensor:
    """Raw correlation (no activation): [N, C, H, W] × 2 → [N, K, H, W]."""
    d = max_displacement
    _, _, h, w = f1.shape
    padded = F.pad(f2, (d, d, d, d))
    out = [
        (f1 * padded[:, :, d + dy : d + dy + h, d + dx : d + dx + w]).mean(dim=1, keepdim=True)
        for dy, dx in displacements(d, stride)
    ]
    return torch.cat(out, dim=1)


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
