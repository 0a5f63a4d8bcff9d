import torch

from changedet_training.models.correlation import Correlation, correlate, correlate_reference, displacements


def test_faithful_settings_give_441_channels():
    assert Correlation(20, 2).channels == 441
    assert displacements(20, 2)[0] == (-20, -20) and displacements(20, 2)[-1] == (20, 20)


def test_shifted_products_match_the_direct_loop():
    g = torch.Generator().manual_seed(0)
    f1, f2 = torch.randn(2, 5, 9, 11, generator=g), torch.randn(2, 5, 9, 11, generator=g)
    for d, s in ((4, 2), (3, 1), (20, 2)):  # (20, 2): displacements larger than the map
        torch.testing.assert_close(correlate(f1, f2, d, s), correlate_reference(f1, f2, d, s))


def test_zero_displacement_is_the_channel_mean_of_products():
    f1, f2 = torch.randn(1, 4, 6, 6), torch.randn(1, 4, 6, 6)
    centre = len(displacements(2, 2)) // 2
    torch.testing.assert_close(correlate(f1, f2, 2, 2)[:, centre], (f1 * f2).mean(dim=1))


def test_layer_applies_leaky_relu():
    f = torch.ones(1, 2, 4, 4)
    out = Correlation(2, 2)(-f, f)
    assert torch.allclose(out[out != 0], torch.tensor(-0.1))
