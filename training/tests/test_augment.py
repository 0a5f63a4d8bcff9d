"""Training augmentation: objects pasted into both frames are not changes, pasted into the live one they are."""

import math
import random

import pytest
import torch

from changedet_training.data.augment import Augment, augment, deformed, relit, with_false_alarms


def _batch(n=4, H=64, W=96, grid=(8, 12)):
    """Unchanged frame pairs (reference = live), each with one 8×8 changed "object" of its own colour."""
    torch.manual_seed(0)
    live = torch.rand(n, 3, H, W) * 0.5
    mask = torch.zeros(n, H, W, dtype=torch.long)
    for i in range(n):
        y, x = 8 + 10 * i, 10 + 12 * i
        live[i, :, y : y + 8, x : x + 8] = torch.tensor([0.9, 0.1 + 0.2 * i, 0.6]).view(3, 1, 1)
        mask[i, y : y + 8, x : x + 8] = 1
    return live, live.clone(), torch.zeros(n, 1, *grid), mask


def _cells_under(pixels: torch.Tensor, att: torch.Tensor) -> torch.Tensor:
    """[N,H,W] bool → [N,1,h,w] bool: the attention cells that hold any of ``pixels``."""
    return torch.nn.functional.adaptive_max_pool2d(pixels[:, None].float(), att.shape[-2:]) > 0


def _changed(after: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
    return (after - before).abs().amax(1) > 1e-6


def test_objects_pasted_exactly_into_both_frames_are_no_change():
    live, ref, att, mask = _batch()
    config = Augment(shared=1.0, appear=0.0, max_shift=0, gain=0.0, photometric=False)
    new_live, new_ref, new_att, new_mask = augment((live, ref, att, mask), config, random.Random(3))
    pasted = _changed(new_live, live)
    assert pasted.any()
    assert torch.equal(new_live, new_ref), "the two frames stay identical"
    assert not new_mask.bool()[pasted].any(), "where an object is in both frames nothing changed"
    assert torch.equal(new_mask.bool() | pasted, mask.bool() | pasted), "the labels elsewhere are kept"
    assert torch.equal(new_att, att)


def test_an_attended_shared_paste_is_a_false_alarm_the_frames_must_refute():
    live, ref, att, mask = _batch()
    config = Augment(shared=1.0, appear=0.0, photometric=False, shared_attended=1.0)
    new_live, new_ref, new_att, new_mask = augment((live, ref, att, mask), config, random.Random(5))
    pasted = _changed(new_live, live) | _changed(new_ref, ref)
    assert pasted.any() and not new_mask.bool()[pasted].any(), "the object is in both frames: no change"
    cells = _cells_under(pasted, att)
    assert new_att.bool()[cells].all(), "both copies' cells are attended"
    assert not new_att.bool()[~cells].any(), "and no other cell"
    unattended = augment((live, ref, att, mask), Augment(shared=1.0, appear=0.0, photometric=False), random.Random(5))
    assert torch.equal(unattended[2], att), "off, a shared paste leaves the attention alone"


def test_a_misaligned_shared_paste_still_is_no_change():
    live, ref, att, mask = _batch()
    config = Augment(shared=1.0, appear=0.0, photometric=False)
    new_live, new_ref, _, new_mask = augment((live, ref, att, mask), config, random.Random(5))
    pasted = _changed(new_live, live) | _changed(new_ref, ref)
    assert _changed(new_live, new_ref).any(), "the reference copy is moved or rescaled"
    assert not new_mask.bool()[pasted].any()


def test_objects_pasted_into_the_live_frame_only_are_changes_under_attention():
    live, ref, att, mask = _batch()
    config = Augment(shared=0.0, appear=1.0, photometric=False)
    new_live, new_ref, new_att, new_mask = augment((live, ref, att, mask), config, random.Random(7))
    pasted = _changed(new_live, live)
    assert pasted.any() and torch.equal(new_ref, ref)
    assert new_mask.bool()[pasted].all(), "every pasted pixel is labelled changed"
    assert torch.equal(new_mask.bool() & ~pasted, mask.bool() & ~pasted)
    cells = _cells_under(pasted, att)
    assert new_att.bool()[cells].all() and not new_att.bool()[~cells].any()


def test_objects_pasted_into_the_reference_only_are_removals_under_attention():
    live, ref, att, mask = _batch()
    config = Augment(shared=0.0, appear=0.0, disappear=1.0, photometric=False)
    new_live, new_ref, new_att, new_mask = augment((live, ref, att, mask), config, random.Random(7))
    pasted = _changed(new_ref, ref)
    assert pasted.any() and torch.equal(new_live, live), "the live frame shows what was left behind"
    assert new_mask.bool()[pasted].all(), "where the reference's object is gone, the live frame changed"
    assert torch.equal(new_mask.bool() & ~pasted, mask.bool() & ~pasted)
    cells = _cells_under(pasted, att)
    assert new_att.bool()[cells].all() and not new_att.bool()[~cells].any()


def test_colour_changes_alike_in_both_frames():
    live, ref, att, mask = _batch()
    config = Augment(shared=0.0, appear=0.0)
    new_live, new_ref, new_att, new_mask = augment((live, ref, att, mask), config, random.Random(9))
    assert torch.equal(new_live, new_ref) and not torch.equal(new_live, live)
    assert torch.equal(new_mask, mask) and torch.equal(new_att, att)


def test_a_deformed_reference_moves_by_at_most_max_deform_and_keeps_the_labels():
    live, ref, att, mask = _batch()
    ramp = torch.arange(96, dtype=torch.float32).view(1, 1, 96).expand(4, 3, 64, 96) / 96
    config = Augment(shared=0.0, appear=0.0, photometric=False, deform=1.0, max_deform=3.0)
    new_live, new_ref, new_att, new_mask = augment((live, ramp.clone(), att, mask), config, random.Random(13))
    assert torch.equal(new_live, live) and torch.equal(new_mask, mask) and torch.equal(new_att, att)
    inside = (slice(None), slice(None), slice(4, -4), slice(4, -4))
    moved_px = (new_ref - ramp)[inside].abs() * 96
    assert moved_px.max() <= 3.0 + 1e-3, "a ramp of one grey level per pixel shows the displacement"
    assert moved_px.max() > 0.5, "the reference really moves"


def test_a_zero_deformation_is_the_identity():
    image = torch.rand(3, 16, 20)
    assert torch.allclose(deformed(image, 0.0, random.Random(1)), image, atol=1e-5)


def test_relighting_changes_one_frame_of_each_pair_and_keeps_black_and_labels():
    live, ref, att, mask = _batch()
    live[:, :, :4] = 0
    ref = live.clone()
    config = Augment(shared=0.0, appear=0.0, photometric=False, relight=1.0)
    new_live, new_ref, new_att, new_mask = augment((live, ref, att, mask), config, random.Random(17))
    for i in range(live.shape[0]):
        changed = [not torch.equal(new_live[i], live[i]), not torch.equal(new_ref[i], ref[i])]
        assert sum(changed) == 1, "exactly one frame of the pair is relit"
    assert (new_live[:, :, :4] == 0).all() and (new_ref[:, :, :4] == 0).all(), "no light where nothing is seen"
    assert torch.equal(new_mask, mask) and torch.equal(new_att, att)


def test_relighting_stays_within_its_bounds():
    grey = torch.full((3, 32, 32), 0.5)
    out = relit(grey, 0.15, random.Random(19))
    low, high = 0.5 ** math.exp(0.2) * 0.85 * 0.85, 0.5 ** math.exp(-0.2) * 1.15 * 1.15
    assert low - 1e-6 <= out.min() and out.max() <= high + 1e-6
    assert not torch.allclose(out, grey)


def test_attention_false_alarms_only_add_cells_and_keep_the_frames_and_labels():
    live, ref, att, mask = _batch()
    att[:, 0, 2:4, 3:6] = 1.0
    config = Augment(shared=0.0, appear=0.0, photometric=False, attention=1.0)
    new_live, new_ref, new_att, new_mask = augment((live, ref, att, mask), config, random.Random(13))
    assert torch.equal(new_live, live) and torch.equal(new_ref, ref) and torch.equal(new_mask, mask)
    assert new_att.bool()[att.bool()].all(), "an attended cell stays attended"
    assert (new_att > att).any(), "cells are switched on"
    assert set(new_att.unique().tolist()) <= {0.0, 1.0}


def test_the_share_of_false_alarm_cells_varies_from_sample_to_sample():
    empty = torch.zeros(1, 30, 40)
    shares = [with_false_alarms(empty, random.Random(seed)).mean().item() for seed in range(40)]
    assert min(shares) < 0.2 and max(shares) > 0.8, "from a few cells up to nearly the whole frame"
    assert torch.equal(with_false_alarms(torch.ones(1, 30, 40), random.Random(0)), torch.ones(1, 30, 40))


def test_augmentation_is_repeatable_and_leaves_its_input_alone():
    batch = _batch()
    copies = [t.clone() for t in batch]
    every = Augment(deform=0.5, relight=0.5, attention=0.5, shared_attended=0.5)
    a = augment(batch, every, random.Random(11))
    b = augment(batch, every, random.Random(11))
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert all(torch.equal(x, y) for x, y in zip(batch, copies))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"shared": 0.8, "appear": 0.5},
        {"shared": 0.5, "appear": 0.25, "disappear": 0.5},
        {"disappear": -0.1},
        {"shared": -0.1},
        {"max_shift": -1},
        {"gain": 1.0},
        {"deform": 1.5},
        {"relight": -0.1},
        {"attention": 1.5},
        {"shared_attended": -0.5},
        {"max_deform": -1.0},
        {"relight_gain": 1.0},
    ],
)
def test_impossible_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        Augment(**kwargs)
