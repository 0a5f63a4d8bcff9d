"""End-to-end smoke runs of both training scripts on the tiny data set, including resume."""

import json

import pytest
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


def fake_preprocess(dataset_root, out, camera=False):
    """A ``changedet preprocess`` output for the tiny data set: the warped reference is the live frame itself,
    the inlier grid is the top half of the cells (the unexplained grid its complement), and the reference
    has no content in the leftmost 8 pixel columns."""
    import numpy as np
    from PIL import Image

    ds = Dataset.load(dataset_root)
    records = []
    for run in ds.domains["flooring"].runs_of("live"):
        for f in run.frames:
            rel = f"flooring/{run.id}/{f.index:06d}"
            (out / rel).mkdir(parents=True)
            Image.fromarray(f.rgb()).save(out / rel / "warped.png")
            Image.fromarray(np.zeros(f.rgb().shape[:2], np.uint8)).save(out / rel / "uncertainty.png")
            seen = np.full(f.rgb().shape[:2], 255, np.uint8)
            seen[:, :8] = 0
            Image.fromarray(seen).save(out / rel / "seen.png")
            inliers = np.zeros((30, 40), np.uint8)
            inliers[:15] = 255
            Image.fromarray(inliers).save(out / rel / "attention_inliers.png")
            Image.fromarray(255 - inliers).save(out / rel / "attention_unexplained.png")
            Image.fromarray(255 - inliers).save(out / rel / "attention_disagreement.png")
            records.append(
                {
                    "domain": "flooring",
                    "run": run.id,
                    "index": f.index,
                    "reference": ["ref00", 0],
                    "sequence_len": 1,
                    **{k: f"{rel}/{k}.png" for k in ("warped", "uncertainty", "seen")},
                    **{f"attention_{p}": f"{rel}/attention_{p}.png" for p in ("inliers", "unexplained", "disagreement")},
                }
            )
    manifest = {
        "format_version": 3,
        "dataset": str(dataset_root),
        "dataset_seed": 7,
        "working_size": [192, 128],
        "sequence_half_length": 0,
        "camera": camera,
        "descriptor_sha256": "test",
        "frames": records,
        "unpaired": {},
    }
    (out / "preprocess.json").write_text(json.dumps(manifest))


def test_detector_trains_on_preprocess_output_and_picks_its_threshold_on_validation(tiny_dataset, tmp_path):
    from changedet_training.data import preprocessed

    pre = tmp_path / "pre"
    fake_preprocess(tiny_dataset, pre)
    samples, _ = preprocessed.load_samples(pre, ["flooring"], "inliers", (128, 192), (30, 40))
    assert len(samples) == 3 and float(samples[0].attention[0, :15].min()) == 1.0
    assert float(samples[0].attention[0, 15:].max()) == 0.0
    assert not samples[0].seen[:, :8].any() and samples[0].seen[:, 8:].all()
    baseline, _ = preprocessed.load_samples(pre, ["flooring"], "none", (128, 192), (30, 40))
    assert all(bool((s.attention == 1).all()) for s in baseline)
    run = tmp_path / "det"
    args = ["--warp", "pipeline", "--preprocessed", str(pre), "--polarity", "unexplained", "--domains", "flooring"]
    shipped_recipe = ["--change-weight", "auto", "--dice", "1", "--crop", "192x256", "--lr-schedule", "cosine"]
    shipped_recipe += ["--augment-shared", "0.5", "--augment-appear", "0.25"]
    train_detector.main(args + shipped_recipe + ["--run", str(run), "--batch", "1", "--steps", "2", "--val-run", "live01"])
    metrics = json.loads((run / "metrics.json").read_text())
    val = metrics["val"]
    assert val["frames"] == 1 and isinstance(val["uncertainty_product"], bool)
    chosen = val["with_uncertainty" if val["uncertainty_product"] else "without_uncertainty"]
    assert val["threshold"] == chosen["threshold"] and val["threshold"] in train_detector.THRESHOLDS
    assert val["without_uncertainty"]["threshold"] in train_detector.THRESHOLDS
    info = torch.load(run / "last.pt", weights_only=False)["extra"]
    assert info["polarity"] == "unexplained" and info["label"].startswith("pipeline:")
    assert 0 < info["loss"]["change_fraction"] < 1 and info["loss"]["change_weight"] > 1
    assert info["crop"] == [192, 256] and info["lr_schedule"] == "cosine"
    assert info["augment"] == {
        "shared": 0.5,
        "appear": 0.25,
        "disappear": 0.0,
        "max_shift": 2,
        "gain": 0.1,
        "photometric": True,
        "deform": 0.0,
        "max_deform": 4.0,
        "relight": 0.0,
        "relight_gain": 0.15,
        "attention": 0.0,
        "shared_attended": 0.0,
    }

    # Several sites train one model; a held-out site validates it (all of its frames).
    held_out = tmp_path / "pre-held-out"
    fake_preprocess(tiny_dataset, held_out)
    sites = ["--preprocessed", str(pre), str(pre), "--val-preprocessed", str(held_out)]
    multi = tmp_path / "det-multi"
    train_detector.main(args[:2] + sites + args[4:] + ["--run", str(multi), "--batch", "1", "--steps", "1"])
    assert json.loads((multi / "metrics.json").read_text())["val"]["frames"] == 3
    info = torch.load(multi / "last.pt", weights_only=False)["extra"]
    assert info["augment"] is None, "no augmentation unless asked for"
    assert info["val_run"] is None and info["val_data"] == str(tiny_dataset) and len(info["data"]) == 2
    relit_run = tmp_path / "det-relit"
    extra = ["--augment-deform", "0.25", "--augment-relight", "0.5"]
    train_detector.main(args + extra + ["--run", str(relit_run), "--batch", "1", "--steps", "1", "--val-run", "live01"])
    info = torch.load(relit_run / "last.pt", weights_only=False)["extra"]
    assert info["augment"]["deform"] == 0.25 and info["augment"]["relight"] == 0.5, "the tried options reach the run"


def test_a_detector_trains_on_one_stage_1_and_says_which(tiny_dataset, tmp_path, capsys):
    """Outputs preprocessed with the data set's camera (``--camera``) are another input distribution: one
    model's sites all have it or all lack it, and its label names it."""
    with_camera, without = tmp_path / "pre-camera", tmp_path / "pre"
    fake_preprocess(tiny_dataset, with_camera, camera=True)
    fake_preprocess(tiny_dataset, without)
    args = ["--warp", "pipeline", "--polarity", "unexplained", "--domains", "flooring", "--batch", "1", "--steps", "1"]
    mixed = ["--preprocessed", str(with_camera), "--val-preprocessed", str(without), "--run", str(tmp_path / "mix")]
    with pytest.raises(SystemExit):
        train_detector.main(args + mixed)
    assert "some outputs were preprocessed with --camera, some without" in capsys.readouterr().err
    run = tmp_path / "det-camera"
    train_detector.main(args + ["--preprocessed", str(with_camera), "--val-run", "live01", "--run", str(run)])
    info = torch.load(run / "last.pt", weights_only=False)["extra"]
    assert info["label"].startswith("pipeline: changedet preprocess --camera (T=0)"), info["label"]


def test_gate_start_sets_where_the_mask_gates_begin_and_is_refused_without_gates(tiny_dataset, tmp_path, capsys):
    """``--gate-start`` reaches every gate of a gated arch (lr 0 keeps the start through one step), is
    recorded with the run, and is an error for an arch without gates or outside (0, 1)."""
    args = ["--data", str(tiny_dataset), "--domains", "flooring", "--warp", "gt-flow", "--batch", "1", "--steps", "1"]
    with pytest.raises(SystemExit):
        train_detector.main(args + ["--gate-start", "0.5", "--run", str(tmp_path / "plain")])
    assert "--gate-start: arch cscdnet-lite has no mask gates" in capsys.readouterr().err
    gated = args + ["--arch", "cscdnet-lite-gated"]
    with pytest.raises(SystemExit):
        train_detector.main(gated + ["--gate-start", "1", "--run", str(tmp_path / "one")])
    assert "strictly between 0 and 1, not 1.0" in capsys.readouterr().err
    run = tmp_path / "half"
    train_detector.main(gated + ["--gate-start", "0.5", "--lr", "0", "--run", str(run)])
    state = torch.load(run / "last.pt", weights_only=False)
    thetas = [v for k, v in state["model"].items() if k.startswith("gates.")]
    assert len(thetas) == 2 and all(torch.allclose(torch.sigmoid(5.0 * t), torch.tensor(0.5)) for t in thetas)
    assert state["extra"]["gate_start"] == 0.5


def test_validation_chooses_the_scoring_as_well_as_the_threshold():
    """When the alignment certainty is low exactly on the changes, the product hides them: validation
    must then choose the probability alone, with its own threshold."""
    truth = torch.zeros(2, 8, 8)
    truth[:, 2:5, 2:5] = 1

    class Oracle(torch.nn.Module):
        def forward(self, live, ref, att):
            return (0.1 + 0.8 * truth[: live.shape[0]]).unsqueeze(1)

    samples = [0, 1]
    collate = lambda batch: (torch.zeros(len(batch), 3, 8, 8), None, None, truth[: len(batch)])
    blind_on_change = lambda batch: 1 - truth[: len(batch)]
    val = train_detector.pixel_metrics(Oracle(), samples, 2, collate, blind_on_change)
    assert val["uncertainty_product"] is False
    assert val["without_uncertainty"]["at_threshold"]["f1"] == 1.0
    assert val["with_uncertainty"]["at_threshold"]["f1"] == 0.0
    assert val["threshold"] == val["without_uncertainty"]["threshold"] == 0.15
    # Certain everywhere: both scorings agree and the product (the paper's) is kept.
    val = train_detector.pixel_metrics(Oracle(), samples, 2, collate, lambda b: torch.ones(len(b), 8, 8))
    assert val["uncertainty_product"] is True and val["threshold"] == val["with_uncertainty"]["threshold"]
    # Without a certainty (the GT-flow source) there is one scoring.
    val = train_detector.pixel_metrics(Oracle(), samples, 2, collate)
    assert "uncertainty_product" not in val and val["at_threshold"]["f1"] == 1.0


def test_validation_scores_zero_where_the_reference_has_no_content():
    """The service claims no change where the warped reference is empty; validation must score the same,
    or its threshold is chosen on detections the service never makes."""
    truth = torch.zeros(2, 8, 8)
    truth[:, 2:5, 2:5] = 1
    unseen = torch.zeros(2, 8, 8, dtype=torch.bool)
    unseen[:, :, 6:] = True

    class FiresOutOfView(torch.nn.Module):
        def forward(self, live, ref, att):
            return (0.1 + 0.8 * (truth[: live.shape[0]].bool() | unseen[: live.shape[0]]).float()).unsqueeze(1)

    samples = [0, 1]
    collate = lambda batch: (torch.zeros(len(batch), 3, 8, 8), None, None, truth[: len(batch)])
    certain = lambda b: torch.ones(len(b), 8, 8)
    raw = train_detector.pixel_metrics(FiresOutOfView(), samples, 2, collate, certain)
    assert raw["without_uncertainty"]["at_threshold"]["precision"] < 0.5
    ruled = train_detector.pixel_metrics(FiresOutOfView(), samples, 2, collate, certain, lambda b: ~unseen[: len(b)])
    for scoring in ("with_uncertainty", "without_uncertainty"):
        assert ruled[scoring]["at_threshold"]["f1"] == 1.0, scoring


def test_rescore_rewrites_the_scoring_of_an_exported_detector_and_keeps_its_weights(tiny_dataset, tmp_path):
    import numpy as np
    import onnx
    import onnxruntime as ort

    from changedet_training import rescore
    from changedet_training.export import export_detector
    from changedet_training.models.cscdnet_lite import cscdnet_lite

    pre = tmp_path / "pre"
    fake_preprocess(tiny_dataset, pre)
    torch.manual_seed(0)
    model, rescored = tmp_path / "det.onnx", tmp_path / "det-rescored.onnx"
    trained = {"changedet.metrics": json.dumps({"steps": 7, "val": {"threshold": 0.4}}), "changedet.threshold": "0.4"}
    inputs = export_detector(cscdnet_lite(), model, "unexplained", trained)
    metrics = rescore.rescore(model, pre, ["flooring"], rescored, batch=2, threads=1)

    meta = {p.key: p.value for p in onnx.load(str(rescored)).metadata_props}
    assert meta["changedet.uncertainty_product"] == str(metrics["val"]["uncertainty_product"]).lower()
    assert float(meta["changedet.threshold"]) == metrics["val"]["with_uncertainty"]["threshold"]
    assert float(meta["changedet.threshold_without_uncertainty"]) == metrics["val"]["without_uncertainty"]["threshold"]
    stored = json.loads(meta["changedet.metrics"])
    assert stored["steps"] == 7 and stored["val"]["frames"] == 3 and stored["rescored"]["val_data"] == str(tiny_dataset)
    assert meta["changedet.polarity"] == "unexplained" and meta["changedet.kind"] == "change_detector"
    feeds = {k: v.numpy() for k, v in inputs.items()}
    run = lambda path: ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    assert np.array_equal(run(model), run(rescored))


def test_quantize_keeps_the_contract_and_stays_close_to_the_float_model(tiny_dataset, tmp_path):
    import numpy as np
    import onnx
    import onnxruntime as ort

    from changedet_training import quantize
    from changedet_training.export import export_detector
    from changedet_training.models.cscdnet_lite import cscdnet_lite

    pre = tmp_path / "pre"
    fake_preprocess(tiny_dataset, pre)
    torch.manual_seed(0)
    model, int8 = tmp_path / "det.onnx", tmp_path / "det-int8.onnx"
    inputs = export_detector(cscdnet_lite(), model, "unexplained", {"changedet.threshold": "0.4"})
    quantize.quantize(model, pre, ["flooring"], frames=2, out=int8)

    proto = onnx.load(str(int8))
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["changedet.kind"] == "change_detector" and meta["changedet.threshold"] == "0.4"
    assert json.loads(meta["changedet.quantization"])["calibration_frames"] == 2
    assert any(n.op_type == "QuantizeLinear" for n in proto.graph.node)
    session = lambda path: ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session(int8).get_inputs()] == [i.name for i in session(model).get_inputs()]
    feeds = {k: v.numpy() for k, v in inputs.items()}
    (p32,), (p8,) = session(model).run(None, feeds), session(int8).run(None, feeds)
    assert p8.shape == p32.shape and float(np.abs(p8 - p32).mean()) < 0.05, float(np.abs(p8 - p32).mean())
