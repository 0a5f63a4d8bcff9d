"""End-to-end smoke runs of both training scripts on the tiny data set, including resume."""

import json

import torch

from changedet_training import train_descriptor, train_detector
from changedet_training.data.detector import gt_flow_samples
from changedet_training.data.sim import Dataset


def test_descriptor_training_runs_and_resumes(tiny_dataset, tmp_path):
    run = tmp_path / "desc"
    common = ["--data", str(tiny_dataset), "--domains", "flooring", "--run", str(run), "--checkpoint-every", "1"]
    train_descriptor.main(common + ["--steps", "2"])
    assert torch.load(run / "last.pt", weights_only=False)["step"] == 2
    train_descriptor.main(common + ["--steps", "3"])
    log = (run / "train.log").read_text()
    assert "resumed at step 2" in log and "done at step 3" in log


def test_gt_flow_warp_reproduces_the_live_view_of_a_floor(tiny_dataset):
    ds = Dataset.load(tiny_dataset)
    (s,) = gt_flow_samples(ds, ["flooring"], {"live01"}, (128, 192), (30, 40))
    covered = s.reference.sum(0) > 0
    assert covered.float().mean() > 0.8
    assert (s.reference - s.live).abs()[:, covered].mean() < 0.05
    assert s.attention.shape == (1, 30, 40) and bool((s.attention == 1).all())


def test_detector_training_runs_resumes_and_reports_metrics(tiny_dataset, tmp_path):
    run = tmp_path / "det"
    common = ["--data", str(tiny_dataset), "--domains", "flooring", "--warp", "gt-flow", "--run", str(run),
              "--batch", "1", "--checkpoint-every", "1"]
    train_detector.main(common + ["--steps", "1"])
    train_detector.main(common + ["--steps", "2"])
    assert "resumed at step 1" in (run / "train.log").read_text()
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["steps"] == 2 and metrics["val"]["frames"] == 1
