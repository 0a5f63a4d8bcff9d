"""Patch descriptor: a small CNN standing in for PatchNetVLAD (kind ``patch_descriptor``).

PatchNetVLAD (VGG16 + NetVLAD, PCA to 128 dims) cannot be downloaded here and would be far too slow to
train on two CPU cores. This network keeps what the attention stage relies on: one 128-dim L2-normalised
descriptor per 16×16 cell (a 40×30 grid at 640×480), comparable in L2 for mutual-nearest-neighbour
matching, trained from simulator correspondences (``train_descriptor.py``).

Each image is standardised per channel inside the model: the runs differ in exposure, lamp colour and
per-channel sensor gain, and removing the per-image mean and scale takes most of that out before the
first convolution.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

STRIDE = 16
DIM = 128


def conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class PatchDescriptor(nn.Module):
    """``image`` [N,3,H,W] in [0,1] → ``descriptors`` [N,128,H/16,W/16], unit L2 norm over channels."""

    stride = STRIDE
    dim = DIM

    def __init__(self, width: int = 32, dim: int = DIM):
        super().__init__()
        w = width
        self.body = nn.Sequential(
            conv_bn_relu(3, w // 2, 2),
            conv_bn_relu(w // 2, w, 2),
            conv_bn_relu(w, w),
            conv_bn_relu(w, 2 * w, 2),
            conv_bn_relu(2 * w, 2 * w),
            conv_bn_relu(2 * w, 4 * w, 2),
            conv_bn_relu(4 * w, 4 * w),
            conv_bn_relu(4 * w, 4 * w),
        )
        self.head = nn.Conv2d(4 * w, dim, 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        mean = image.mean(dim=(2, 3), keepdim=True)
        std = (image - mean).pow(2).mean(dim=(2, 3), keepdim=True).add(1e-6).sqrt()
        x = self.head(self.body((image - mean) / std))
        return F.normalize(x, p=2.0, dim=1, eps=1e-6)
