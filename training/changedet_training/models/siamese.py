"""The CSCDNet shape, shared by the faithful model and its light variant.

Two encoders (separate or shared weights) see the live and the warped reference image. The attention
mask (the patch grid of DESIGN §2 step 2, binary; with ``attention_dilation`` d, first grown by d cells,
a maximum over (2d+1)² cells) is resized by nearest neighbour to the 1/8 and 1/2 feature maps and
multiplied into both branches there (``MaskProduct``; or, with ``mask_gate``, blended in per channel by
``MaskGate``); the masked features feed the correlation layers (1/8 and 1/2, as in CSCDNet) and the
decoder's skip connections at those levels. A U-Net decoder concatenates both branches at every level
(plus the correlation at 1/8 and 1/2), upsampling by 2 with bilinear interpolation, and a 1×1 head gives
2 classes; the output is the softmax of class 1 (change).

Input: RGB in [0,1]; CSCDNet's own scaling (x·255/128 − 1) happens inside. Sides must be multiples of 64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

from .correlation import Correlation
from .encoder import Encoder


@dataclass(frozen=True)
class SiameseConfig:
    arch: str
    widths: tuple[int, int, int, int, int]  # encoder widths at 1/4 (and stem), 1/8, 1/16, 1/32, 1/64
    blocks: tuple[int, int, int, int, int]
    shared_encoder: bool
    corr_eighth: tuple[int, int]  # (max displacement, stride) at 1/8
    corr_half: tuple[int, int]  # (max displacement, stride) at 1/2
    decoder: tuple[int, int, int, int, int, int, int]  # widths at 1/64, 1/32, 1/16, 1/8, 1/4, 1/2, 1/1
    input_size: tuple[int, int]  # (height, width) the model is exported at
    attention_grid: tuple[int, int] = (30, 40)  # (h, w)
    mask_gate: bool = False  # learn, per channel, how much of the mask each masked feature takes
    attention_dilation: int = 0  # cells by which the mask grows (a max over (2d+1)² cells) before it is used


def resize_nearest(x: torch.Tensor, size: torch.Size | tuple[int, int]) -> torch.Tensor:
    """Nearest-neighbour resize with integer indices: output row r takes input row ⌊r·h/H⌋.

    ``F.interpolate(mode="nearest")`` exports to an ONNX Resize that onnxruntime evaluates as
    ⌊r / (H/h)⌋ in floating point, which picks the neighbouring cell wherever r·h/H is an integer that
    rounding puts just below (30 → 64 rows does); with a binary attention grid that is a wrong cell,
    not a small error. Integer gathers mean the same in every runtime, and the Rust side can match it.
    """
    h, w = x.shape[-2:]
    rows = torch.arange(size[0]) * h // size[0]
    cols = torch.arange(size[1]) * w // size[1]
    return x.index_select(2, rows).index_select(3, cols)


def conv_bn_relu(cin: int, cout: int, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, 1, kernel // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class MaskProduct(nn.Module):
    """The paper's attention layer: features multiplied by the mask, every channel alike."""

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return features * mask


class MaskGate(nn.Module):
    """Per-channel strength ``a`` of the attention mask: features are multiplied by 1 − a + a·mask.

    With a = 1 this is the paper's product; a channel whose a falls keeps its features where the mask is
    off, so the network can choose which channels the mask silences. ``a = sigmoid(GAIN·θ)`` starts at
    sigmoid(2) ≈ 0.88 (near the paper's product), or where ``start_at`` puts it (training's
    ``--gate-start``); the gain lets Adam's bounded step move ``a`` across its range within a training
    budget of a few thousand steps.
    """

    GAIN = 5.0
    START = 1.0 / (1.0 + math.exp(-2.0))

    def __init__(self, channels: int):
        super().__init__()
        self.theta = nn.Parameter(torch.empty(1, channels, 1, 1))
        self.start_at(self.START)

    def start_at(self, strength: float) -> None:
        """Set every channel's strength to ``strength`` in (0, 1): where training starts the gate from."""
        if not 0.0 < strength < 1.0:
            raise ValueError(f"a gate's strength lies strictly between 0 and 1, not {strength}")
        with torch.no_grad():
            self.theta.fill_(math.log(strength / (1.0 - strength)) / self.GAIN)

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        a = torch.sigmoid(self.GAIN * self.theta)
        return features * (1.0 - a + a * mask)


class SiameseChangeNet(nn.Module):
    """``live``, ``reference`` [N,3,H,W] in [0,1], ``attention`` [N,1,h,w] → ``change_prob`` [N,1,H,W]."""

    def __init__(self, config: SiameseConfig):
        super().__init__()
        self.config = config
        c = config
        self.encoder_live = Encoder(c.widths, c.blocks)
        self.encoder_ref = self.encoder_live if c.shared_encoder else Encoder(c.widths, c.blocks)
        self.corr_eighth = Correlation(*c.corr_eighth)
        self.corr_half = Correlation(*c.corr_half)
        w0, w1, w2, w3, w4 = c.widths
        d = c.decoder
        # (input channels, kernel) per level, deepest first; skips are both branches' features.
        ins = [
            (2 * w4, 1),  # 1/64: both branches' deepest features
            (d[0] + 2 * w3, 3),  # 1/32
            (d[1] + 2 * w2, 3),  # 1/16
            (d[2] + 2 * w1 + self.corr_eighth.channels, 3),  # 1/8 (+ correlation)
            (d[3] + 2 * w0, 3),  # 1/4
            (d[4] + 2 * w0 + self.corr_half.channels, 3),  # 1/2 (+ correlation)
            (d[5], 3),  # 1/1
        ]
        self.decoder = nn.ModuleList(conv_bn_relu(cin, cout, k) for (cin, k), cout in zip(ins, d))
        self.head = nn.Conv2d(d[6], 2, 1)
        # How the mask enters each masked level, 1/2 and 1/8 (encoder outputs 0 and 2), in both branches.
        gates = {"0": MaskGate(w0), "2": MaskGate(w1)} if c.mask_gate else {"0": MaskProduct(), "2": MaskProduct()}
        self.gates = nn.ModuleDict(gates)

    def logits(self, live: torch.Tensor, reference: torch.Tensor, attention: torch.Tensor) -> torch.Tensor:
        """2-class logits [N,2,H,W]; training uses these with cross-entropy."""
        fa = self.encoder_live(live * (255.0 / 128.0) - 1.0)
        fb = self.encoder_ref(reference * (255.0 / 128.0) - 1.0)
        d = self.config.attention_dilation
        if d:
            attention = F.max_pool2d(attention, 2 * d + 1, stride=1, padding=d)
        # fa/fb: 1/2, 1/4, 1/8, 1/16, 1/32, 1/64
        for i in (0, 2):
            m = resize_nearest(attention, fa[i].shape[-2:])
            gate = self.gates[str(i)]
            fa[i], fb[i] = gate(fa[i], m), gate(fb[i], m)
        corr = {0: self.corr_half(fa[0], fb[0]), 2: self.corr_eighth(fa[2], fb[2])}
        x = self.decoder[0](torch.cat([fa[5], fb[5]], dim=1))
        for level, scale in enumerate((4, 3, 2, 1, 0), start=1):  # 1/32 … 1/2
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            parts = [x, fa[scale], fb[scale]] + ([corr[scale]] if scale in corr else [])
            x = self.decoder[level](torch.cat(parts, dim=1))
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.head(self.decoder[6](x))

    def forward(self, live: torch.Tensor, reference: torch.Tensor, attention: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.logits(live, reference, attention), dim=1)[:, 1:2]
