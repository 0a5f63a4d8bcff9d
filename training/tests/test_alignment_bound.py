import numpy as np
import torch

from changedet_training.alignment_bound import bound, true_warp
from changedet_training.data.preprocessed import StoredSample
from changedet_training.data.sim import Dataset


def frames(tiny_dataset):
    ds = Dataset.load(tiny_dataset)
    runs = {r.id: r for r in ds.domains["flooring"].runs}
    return ds, runs["live00"].frames[0], runs["ref00"].frames[0]


def test_the_true_warp_reproduces_the_live_frame_where_the_reference_sees_it(tiny_dataset):
    ds, live, ref = frames(tiny_dataset)
    warped, seen = true_warp(live, ref, ds.camera)
    live_t = torch.from_numpy(live.rgb()).permute(2, 0, 1).float() / 255.0
    assert seen.float().mean() > 0.5
    err = (warped - live_t).abs().mean(0)[seen]
    unwarped = (torch.from_numpy(ref.rgb()).permute(2, 0, 1).float() / 255.0 - live_t).abs().mean(0)[seen]
    assert err.median() < 0.02, err.median()
    assert unwarped.median() > 5 * err.median()


def differs(live, reference, attention):
    """A detector that marks every pixel where the two frames differ visibly."""
    return ((live - reference).abs().mean(1, keepdim=True) > 0.08).float()


def test_a_detector_that_marks_differences_loses_its_false_changes_with_the_true_warp(tiny_dataset):
    ds, live, ref = frames(tiny_dataset)
    u8 = lambda a: torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)  # noqa: E731
    mask = torch.from_numpy(live.mask()).long()
    # The service's reference as a failed stage 1 would leave it: not warped at all.
    sample = StoredSample(
        live=u8(live.rgb()),
        reference=u8(ref.rgb()),
        attention=torch.ones(1, 4, 6),
        mask=mask,
        run=live.run,
        domain=live.domain,
        certainty=torch.full(mask.shape, 255, dtype=torch.uint8),
        seen=torch.ones(mask.shape, dtype=torch.bool),
    )
    figures = bound(differs, [sample], [(live, ref)], ds.camera, threshold=0.5)
    assert figures["service"]["fp"] > 5 * figures["true_warp"]["fp"]
    # Much of what is left is where the true warp leaves the reference (black), which the last variant drops.
    assert figures["true_warp+unseen_removed"]["fp"] < 0.7 * figures["true_warp"]["fp"]
    # Removing the unseen pixels never removes a true change, and never adds a detection.
    for name in ("service", "true_warp"):
        assert figures[f"{name}+unseen_removed"]["tp"] == figures[name]["tp"]
        assert figures[f"{name}+unseen_removed"]["fp"] <= figures[name]["fp"]
