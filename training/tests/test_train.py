"""End-to-end smoke runs of both training scripts on the tiny data set, including resume."""

import json

import torch

from changedet_training import train_descriptor, train_detector
from changedet_training.data.detector import gt_flow_samples
from changedet_training.data.sim import Dataset


def test_descriptor_training_resumes_where_it_stopped(tiny_dataset, tmp_path):
    def run(name, *extra):
        train_descriptor.main(
            [
                "--data",
                str(tiny_dataset),
                "--domains",
                "flooring",
                "--run",
                str(tmp_path / name),
                "--steps",
                "3",
                "--checkpoint-every",
                "1",
                *extra,
            ]
        )
        return torch.load(tmp_path / name / "last.pt", weights_only=False)

    straight = run("straight")
    interrupted = run("resumed", "--max-minutes", "0")  # stops after its first step
    assert interrupted["step"] == 1
    resumed = run("resumed")
    assert resumed["step"] == 3 and "resumed at step 1" in (tmp_path / "resumed" / "train.log").read_text()
    for key, value in straight["model"].items():
        torch.testing.assert_close(resumed["model"][key], value, msg=key)


def test_gt_flow_warp_reproduces_the_live_view_of_a_floor(tiny_dataset):
    ds = Dataset.load(tiny_dataset)
    (s,) = gt_flow_samples(ds, ["flooring"], {"live01"}, (128, 192), (30, 40))
    covered = s.reference.sum(0) > 0
    assert covered.float().mean() > 0.8
    assert (s.reference - s.live).abs()[:, covered].mean() < 0.05
    assert s.attention.shape == (1, 30, 40) and bool((s.attention == 1).all())


def test_detector_training_runs_resumes_and_reports_metrics(tiny_dataset, tmp_path):
    run = tmp_path / "det"
    common = [
        "--data",
        str(tiny_dataset),
        "--domains",
        "flooring",
        "--warp",
        "gt-flow",
        "--run",
        str(run),
        "--batch",
        "1",
        "--checkpoint-every",
        "1",
    ]
    train_detector.main(common + ["--steps", "1"])
    train_detector.main(common + ["--steps", "2"])
    assert "resumed at step 1" in (run / "train.log").read_text()
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["steps"] == 2 and metrics["val"]["frames"] == 1
