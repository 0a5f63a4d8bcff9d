"""Multiply–accumulate counter from forward hooks on the layers that dominate the cost.

Counts Conv2d (k·k·Cin/groups per output element), Linear and, for the correlation layers, one MAC per
channel per displacement per pixel. Element-wise ops, norms and resizes are ignored (they are a few
percent at most in these networks). The correlation layers are found by type, so this stays in step
with ``models.correlation``.
"""

from __future__ import annotations

import torch
from torch import nn

from .models.correlation import Correlation


def count_macs(model: nn.Module, *inputs: torch.Tensor) -> int:
    total = 0

    def conv_hook(m: nn.Conv2d, _inp, out: torch.Tensor) -> None:
        nonlocal total
        kh, kw = m.kernel_size
        total += out.numel() * kh * kw * m.in_channels // m.groups

    def linear_hook(m: nn.Linear, _inp, out: torch.Tensor) -> None:
        nonlocal total
        total += out.numel() * m.in_features

    def corr_hook(m: Correlation, inp, out: torch.Tensor) -> None:
        nonlocal total
        total += out.numel() * inp[0].shape[1]

    handles = []
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            handles.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.Linear):
            handles.append(m.register_forward_hook(linear_hook))
        elif isinstance(m, Correlation):
            handles.append(m.register_forward_hook(corr_hook))
    try:
        with torch.no_grad():
            model(*inputs)
    finally:
        for h in handles:
            h.remove()
    return total
