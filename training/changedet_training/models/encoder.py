"""ResNet-18-shaped encoder with CSCDNet's extra 1/64 stage, written here (no torchvision, no weights).

Stages and output scales: stem (7×7/2 conv) → 1/2; max-pool + stage 1 → 1/4; stages 2–5 each halve the
size → 1/8, 1/16, 1/32, 1/64. Widths and blocks per stage are parameters so the faithful model
(64-128-256-512-1024, two blocks each) and the light one share this code.
"""

from __future__ import annotations

import torch
from torch import nn


class BasicBlock(nn.Module):
    """ResNet basic block: two 3×3 convs with a projected shortcut when shape changes."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(y)) + self.shortcut(x))


def stage(cin: int, cout: int, blocks: int, stride: int) -> nn.Sequential:
    return nn.Sequential(BasicBlock(cin, cout, stride), *[BasicBlock(cout, cout, 1) for _ in range(blocks - 1)])


class Encoder(nn.Module):
    """Returns the features at 1/2, 1/4, 1/8, 1/16, 1/32, 1/64."""

    def __init__(self, widths: tuple[int, ...], blocks: tuple[int, ...]):
        super().__init__()
        assert len(widths) == 5 and len(blocks) == 5
        w0 = widths[0]
        self.stem = nn.Sequential(nn.Conv2d(3, w0, 7, 2, 3, bias=False), nn.BatchNorm2d(w0), nn.ReLU(inplace=True))
        self.pool = nn.MaxPool2d(3, 2, 1)
        cins = (w0,) + widths[:-1]
        self.stages = nn.ModuleList(
            stage(cin, cout, n, 1 if i == 0 else 2) for i, (cin, cout, n) in enumerate(zip(cins, widths, blocks))
        )

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = [self.stem(x)]
        y = self.pool(feats[0])
        for s in self.stages:
            y = s(y)
            feats.append(y)
        return feats
