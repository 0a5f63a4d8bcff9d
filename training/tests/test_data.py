import json

import numpy as np
import pytest

from changedet_training.data.geometry import backproject, correspond, grid_centres, project, sample_nearest
from changedet_training.data.pairs import live_reference_pairs
from changedet_training.data.sim import Dataset, Pose


def test_reads_manifest_and_pixels(tiny_dataset):
    ds = Dataset.load(tiny_dataset)
    runs = ds.domains["flooring"].runs
    assert [r.kind for r in runs] == ["reference", "live", "live"]
    live = runs[1].frames[0]
    assert live.rgb().shape == (128, 192, 3)
    assert live.depth_m().dtype == np.float32 and live.depth_m().max() > 1.0
    assert live.mask().sum() == 20 * 30
    assert not runs[0].frames[0].mask().any()


def test_refuses_unknown_format_version(tiny_dataset, tmp_path):
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    manifest["format_version"] = 2
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="format_version 2"):
        Dataset.load(tmp_path)


def test_projection_round_trip(tiny_dataset):
    cam = Dataset.load(tiny_dataset).camera
    pose = Pose(1.0, 2.0, 0.3)
    uv = np.array([[10.5, 20.5], [100.0, 64.0]])
    z = np.array([2.0, 3.5])
    back, depth = project(backproject(uv, z, pose, cam), pose, cam)
    np.testing.assert_allclose(back, uv, atol=1e-9)
    np.testing.assert_allclose(depth, z, atol=1e-9)


def test_correspondences_land_on_the_same_floor_point(tiny_dataset):
    ds = Dataset.load(tiny_dataset)
    live, ref = ds.domains["flooring"].runs[1].frames[0], ds.domains["flooring"].runs[0].frames[0]
    uv = grid_centres(192, 128, 16)
    uv_ref, valid = correspond(uv, live.depth_m(), live.pose, ref.depth_m(), ref.pose, ds.camera)
    assert valid.mean() > 0.5
    p_live = backproject(uv, sample_nearest(live.depth_m(), uv), live.pose, ds.camera)
    p_ref = backproject(uv_ref[valid], sample_nearest(ref.depth_m(), uv_ref[valid]), ref.pose, ds.camera)
    depth = sample_nearest(live.depth_m(), uv)[valid]
    # Grid centres sit on pixel corners and depth is looked up at the nearest pixel: half a pixel's
    # footprint on the floor (≈1.5 % of the distance at these grazing angles).
    assert (np.abs(p_live[valid, 2]) / depth).max() < 0.015  # on the floor
    assert (np.linalg.norm(p_live[valid] - p_ref, axis=1) / depth).max() < 0.03


def test_occluded_points_are_invalid(tiny_dataset):
    ds = Dataset.load(tiny_dataset)
    live, ref = ds.domains["flooring"].runs[1].frames[0], ds.domains["flooring"].runs[0].frames[0]
    uv = grid_centres(192, 128, 16)
    occluder = ref.depth_m() * 0.5  # something in front of the floor everywhere
    _, valid = correspond(uv, live.depth_m(), live.pose, occluder, ref.pose, ds.camera)
    assert not valid.any()


def test_pairs_each_live_frame_with_its_nearest_reference(tiny_dataset):
    ds = Dataset.load(tiny_dataset)
    pairs = live_reference_pairs(ds.domains["flooring"])
    assert [(lv.run, lv.index, rf.index) for lv, rf in pairs] == [("live00", 0, 0), ("live00", 1, 1), ("live01", 0, 0)]
