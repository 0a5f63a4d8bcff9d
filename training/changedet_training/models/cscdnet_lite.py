"""Light CSCDNet for CPU serving (arch ``cscdnet-lite``): same shape, smaller everywhere.

Against the faithful model: one encoder shared by both branches (a Siamese network proper) at a quarter
of the width and one block per stage, correlation displacements cut from ±20 to ±8 at 1/8 (81 channels)
and ±6 at 1/2 (49 channels), both with stride 2, and a narrower decoder. Input 384×512 (height×width,
multiples of 64, the 640×480 aspect ratio). Budget: ≤ 6 GMAC per frame pair, ≤ 25 MB on disk
(``tests/test_models.py`` checks both).

``cscdnet-lite-gated`` is the same network with a learned per-channel strength of the attention mask
(``MaskGate``), a departure from the paper's plain product measured in ``docs/results.md``.

``cscdnet-lite-dilated`` grows the mask by one cell in every direction inside the network, before it is
multiplied in. Why: on the validation flooring site the ``disagreement`` mask holds 98 % of the changed
pixels in a quarter of the frame, so on flooring it nearly says "changed", a shortcut that does not
transfer; on the hallway test site it holds 59 % of them. One cell more holds 70–99 % on every site and
flags 39 % of the validation frame (docs/results.md, thirty-seventh session). The dilation is part of the
graph, so the service feeds the mask it computes and needs no setting of its own.
"""

from __future__ import annotations

from dataclasses import replace

from .siamese import SiameseChangeNet, SiameseConfig

CONFIG = SiameseConfig(
    arch="cscdnet-lite",
    widths=(32, 64, 128, 256, 256),
    blocks=(1, 1, 1, 1, 1),
    shared_encoder=True,
    corr_eighth=(8, 2),
    corr_half=(6, 2),
    decoder=(128, 128, 96, 64, 32, 24, 12),
    input_size=(384, 512),
)


def cscdnet_lite() -> SiameseChangeNet:
    return SiameseChangeNet(CONFIG)


GATED = replace(CONFIG, arch="cscdnet-lite-gated", mask_gate=True)


def cscdnet_lite_gated() -> SiameseChangeNet:
    return SiameseChangeNet(GATED)


DILATED = replace(CONFIG, arch="cscdnet-lite-dilated", attention_dilation=1)


def cscdnet_lite_dilated() -> SiameseChangeNet:
    return SiameseChangeNet(DILATED)
