import pytest
import torch
from torch import nn
from torch.nn import functional as F

from changedet_training.macs import count_macs
from changedet_training.models.cscdnet import cscdnet
from changedet_training.models.cscdnet_lite import cscdnet_lite, cscdnet_lite_dilated, cscdnet_lite_gated
from changedet_training.models.patch_descriptor import PatchDescriptor
from changedet_training.models.siamese import MaskGate, resize_nearest


def params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def test_mac_counter_on_a_known_network():
    net = nn.Sequential(
        nn.Conv2d(3, 8, 3, padding=1), nn.Conv2d(8, 4, 1, stride=2), nn.Flatten(), nn.Linear(4 * 4 * 4, 10)
    )
    expected = 8 * 8 * 8 * (3 * 9) + 4 * 4 * 4 * 8 + 10 * 64
    assert count_macs(net, torch.zeros(1, 3, 8, 8)) == expected


def test_faithful_cscdnet_has_about_94m_parameters():
    model = cscdnet()
    assert 90e6 < params(model) < 98e6
    assert model.corr_eighth.channels == model.corr_half.channels == 441
    assert model.encoder_live is not model.encoder_ref  # separate weights


def test_faithful_cscdnet_forward_shape():
    model = cscdnet().eval()
    x = torch.rand(1, 3, 128, 192)
    with torch.no_grad():
        out = model(x, x, torch.ones(1, 1, 30, 40))
    assert out.shape == (1, 1, 128, 192)


@pytest.mark.parametrize("make", [cscdnet_lite, cscdnet_lite_gated, cscdnet_lite_dilated])
def test_lite_fits_its_budget(make):
    model = make().eval()
    h, w = model.config.input_size
    assert h % 64 == 0 and w % 64 == 0
    x = torch.rand(1, 3, h, w)
    macs = count_macs(model, x, x, torch.ones(1, 1, *model.config.attention_grid))
    assert macs <= 6e9
    assert params(model) * 4 <= 25e6  # float32 weights dominate the ONNX file


def test_detector_output_is_a_probability_and_attention_matters():
    torch.manual_seed(0)
    model = cscdnet_lite().eval()
    live, ref = torch.rand(1, 3, 128, 192), torch.rand(1, 3, 128, 192)
    with torch.no_grad():
        full = model(live, ref, torch.ones(1, 1, 30, 40))
        masked = model(live, ref, torch.zeros(1, 1, 30, 40))
    assert full.shape == (1, 1, 128, 192)
    assert full.min() >= 0 and full.max() <= 1
    assert not torch.allclose(full, masked)


def test_the_dilated_arch_grows_the_mask_by_one_cell_before_it_is_used():
    """The same weights see one attended cell as the plain arch sees the 3×3 block around it, clipped at
    the grid's border; an all-ones or all-zeros mask is left as it is."""
    torch.manual_seed(0)
    plain = cscdnet_lite().eval()
    dilated = cscdnet_lite_dilated().eval()
    dilated.load_state_dict(plain.state_dict())
    live, ref = torch.rand(1, 3, 128, 192), torch.rand(1, 3, 128, 192)
    cells, blocks = torch.zeros(1, 1, 30, 40), torch.zeros(1, 1, 30, 40)
    cells[0, 0, 10, 10] = cells[0, 0, 0, 39] = 1
    blocks[0, 0, 9:12, 9:12] = blocks[0, 0, 0:2, 38:40] = 1
    with torch.no_grad():
        assert torch.equal(dilated(live, ref, cells), plain(live, ref, blocks))
        assert not torch.allclose(dilated(live, ref, cells), plain(live, ref, cells))
        for uniform in (torch.zeros(1, 1, 30, 40), torch.ones(1, 1, 30, 40)):
            assert torch.equal(dilated(live, ref, uniform), plain(live, ref, uniform))


def _gated_copy(strength_logit: float) -> tuple[torch.nn.Module, torch.nn.Module]:
    """A plain lite model and the gated one with the same weights, every gate's θ set to ``strength_logit``."""
    torch.manual_seed(0)
    plain = cscdnet_lite().eval()
    gated = cscdnet_lite_gated().eval()
    missing, unexpected = gated.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("gates.") for k in missing)
    with torch.no_grad():
        for gate in gated.gates.values():
            gate.theta.fill_(strength_logit)
    return plain, gated


def test_mask_gate_at_full_strength_is_the_papers_product():
    plain, gated = _gated_copy(20.0)  # a = sigmoid(100) = 1 in float32
    live, ref = torch.rand(1, 3, 128, 192), torch.rand(1, 3, 128, 192)
    mask = (torch.rand(1, 1, 30, 40) > 0.5).float()
    with torch.no_grad():
        assert torch.allclose(plain(live, ref, mask), gated(live, ref, mask), atol=1e-6)


def test_mask_gate_at_zero_strength_ignores_the_mask():
    plain, gated = _gated_copy(-20.0)  # a = 0: every feature passes
    live, ref = torch.rand(1, 3, 128, 192), torch.rand(1, 3, 128, 192)
    with torch.no_grad():
        off = gated(live, ref, torch.zeros(1, 1, 30, 40))
        assert torch.allclose(off, gated(live, ref, torch.ones(1, 1, 30, 40)), atol=1e-6)
        assert torch.allclose(off, plain(live, ref, torch.ones(1, 1, 30, 40)), atol=1e-6)
        assert not torch.allclose(off, plain(live, ref, torch.zeros(1, 1, 30, 40)))


def test_mask_gate_starts_near_the_product_and_is_trained():
    gated = cscdnet_lite_gated()
    strengths = [torch.sigmoid(g.GAIN * g.theta) for g in gated.gates.values()]
    assert all(torch.allclose(a, torch.tensor(0.8808), atol=1e-3) for a in strengths)
    assert {n for n, p in gated.named_parameters() if p.requires_grad} >= {"gates.0.theta", "gates.2.theta"}


def test_mask_gate_starts_at_a_chosen_strength_strictly_inside_0_1():
    gate = MaskGate(4)
    gate.start_at(0.5)
    assert torch.allclose(torch.sigmoid(gate.GAIN * gate.theta), torch.full((1, 4, 1, 1), 0.5))
    gate.start_at(0.1)
    assert torch.allclose(torch.sigmoid(gate.GAIN * gate.theta), torch.full((1, 4, 1, 1), 0.1))
    for outside in (0.0, 1.0, -0.2, 1.5):
        with pytest.raises(ValueError, match="strictly between 0 and 1"):
            gate.start_at(outside)


@pytest.mark.parametrize("size", [(480, 640), (64, 96)])
def test_descriptor_grid_and_norm(size):
    model = PatchDescriptor().eval()
    with torch.no_grad():
        d = model(torch.rand(2, 3, *size))
    assert d.shape == (2, 128, size[0] // 16, size[1] // 16)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(2, size[0] // 16, size[1] // 16))


def test_nearest_resize_uses_floor_of_integer_ratio():
    grid = torch.arange(30 * 40, dtype=torch.float32).view(1, 1, 30, 40)
    out = resize_nearest(grid, (64, 80))
    rows = [r * 30 // 64 for r in range(64)]
    assert out.shape == (1, 1, 64, 80)
    assert out[0, 0, :, 0].tolist() == [grid[0, 0, r, 0].item() for r in rows]
    torch.testing.assert_close(resize_nearest(grid, (60, 80)), F.interpolate(grid, size=(60, 80)))
