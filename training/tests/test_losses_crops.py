"""The detector's loss, its class weight and the aligned crops used for training."""

import random

import pytest
import torch
from torch.nn import functional as F

from changedet_training.data.crops import offset_step, random_crop
from changedet_training.losses import balanced_change_weight, change_fraction, change_loss
from changedet_training.models.siamese import resize_nearest
from changedet_training.train_detector import scheduled_lr


def test_unit_weight_without_dice_is_cscdnets_cross_entropy():
    torch.manual_seed(0)
    logits, mask = torch.randn(2, 2, 8, 8), (torch.rand(2, 8, 8) > 0.8).long()
    assert torch.allclose(change_loss(logits, mask, 1.0, 0.0), F.cross_entropy(logits, mask))


def test_the_change_weight_and_dice_punish_missed_changes_more():
    mask = torch.zeros(1, 8, 8, dtype=torch.long)
    mask[0, :2] = 1  # a quarter of the pixels changed
    says_nothing = torch.zeros(1, 2, 8, 8)
    says_nothing[:, 0] = 4.0
    perfect = torch.zeros(1, 2, 8, 8)
    perfect[:, 0] = 4.0 * (1 - mask)
    perfect[:, 1] = 4.0 * mask
    plain = change_loss(says_nothing, mask, 1.0, 0.0)
    weighted = change_loss(says_nothing, mask, 3.0, 0.0)
    with_dice = change_loss(says_nothing, mask, 3.0, 1.0)
    assert plain < weighted < with_dice
    assert change_loss(perfect, mask, 3.0, 1.0) < 0.1 * with_dice


def test_auto_weight_balances_the_classes_up_to_its_cap():
    masks = [torch.zeros(10, 10, dtype=torch.long) for _ in range(2)]
    masks[0][0, :5] = 1  # 5 of 200 pixels
    fraction = change_fraction(masks)
    assert fraction == pytest.approx(0.025)
    assert balanced_change_weight(fraction, 100.0) == pytest.approx(39.0)
    assert balanced_change_weight(fraction, 10.0) == 10.0
    assert balanced_change_weight(0.0, 10.0) == 1.0


def test_cosine_schedule_runs_from_the_base_rate_to_zero():
    assert scheduled_lr(1e-3, "constant", 70, 100) == 1e-3
    assert scheduled_lr(1e-3, "cosine", 0, 100) == pytest.approx(1e-3)
    assert scheduled_lr(1e-3, "cosine", 50, 100) == pytest.approx(5e-4)
    assert scheduled_lr(1e-3, "cosine", 100, 100) == pytest.approx(0.0, abs=1e-12)


def test_a_crop_keeps_exactly_the_attention_cells_under_its_pixels():
    assert offset_step(384, 30) == 64 and offset_step(512, 40) == 64
    torch.manual_seed(1)
    n, (H, W), (h, w) = 6, (384, 512), (30, 40)
    live = torch.rand(n, 3, H, W)
    ref = torch.rand(n, 3, H, W)
    att = (torch.rand(n, 1, h, w) > 0.5).float()
    mask = (torch.rand(n, H, W) > 0.9).long()
    c_live, c_ref, c_att, c_mask = random_crop((live, ref, att, mask), (192, 256), random.Random(3))
    assert c_live.shape == (n, 3, 192, 256) and c_att.shape == (n, 1, 15, 20) and c_mask.shape == (n, 192, 256)
    # The network upsamples the grid by nearest neighbour at 1/8 and 1/2: cropping then upsampling must
    # equal upsampling then cropping, at both scales, wherever the crop fell.
    for scale in (8, 2):
        full = resize_nearest(att, (H // scale, W // scale))
        cropped = resize_nearest(c_att, (192 // scale, 256 // scale))
        for i in range(n):
            hits = [
                (y, x)
                for y in range(0, H - 191, 64)
                for x in range(0, W - 255, 64)
                if torch.equal(c_live[i], live[i, :, y : y + 192, x : x + 256])
            ]
            assert len(hits) == 1
            y, x = hits[0]
            assert torch.equal(c_ref[i], ref[i, :, y : y + 192, x : x + 256])
            assert torch.equal(c_mask[i], mask[i, y : y + 192, x : x + 256])
            window = full[i, :, y // scale : (y + 192) // scale, x // scale : (x + 256) // scale]
            assert torch.equal(cropped[i], window)


def test_a_crop_off_the_cell_grid_is_refused():
    batch = (torch.zeros(1, 3, 384, 512), torch.zeros(1, 3, 384, 512), torch.zeros(1, 1, 30, 40), torch.zeros(1, 384, 512))
    with pytest.raises(ValueError, match="multiple of 64"):
        random_crop(batch, (100, 256), random.Random(0))
