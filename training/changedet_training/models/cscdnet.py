"""Faithful CSCDNet (Sakurada et al., ICRA 2020) with the paper's attention-mask layer (arch ``cscdnet``).

Facts kept from the original: two ResNet-18 encoders with separate weights plus an extra 1/64 stage of
1024 channels, correlation at 1/8 and 1/2 (kernel 1, max displacement 20, stride 2 → 441 channels,
channel mean of products, LeakyReLU 0.1), a U-Net decoder concatenating both branches at every level, a
1×1 head to 2 classes, input scaled x/128 − 1, sides multiples of 64, about 94M parameters. The decoder
widths are ours (the original's are not reproduced here); they bring the total to ≈ 95M.

Too heavy to train on two CPU cores: it is exported and tested, not shipped.
"""

from __future__ import annotations

from .siamese import SiameseChangeNet, SiameseConfig

CONFIG = SiameseConfig(
    arch="cscdnet",
    widths=(64, 128, 256, 512, 1024),
    blocks=(2, 2, 2, 2, 2),
    shared_encoder=False,
    corr_eighth=(20, 2),
    corr_half=(20, 2),
    decoder=(256, 256, 128, 128, 64, 64, 32),
    input_size=(512, 640),
)


def cscdnet() -> SiameseChangeNet:
    return SiameseChangeNet(CONFIG)
