"""Re-validates an exported change detector and rewrites its scoring metadata; the weights stay as they are.

The export records how the service scores a detector by default (``export.detector_scoring``): the
uncertainty product on or off and a threshold for each, all chosen on validation data. When the way
validation chooses changes (a scoring added, say) a shipped model is re-measured with this, on a validation
site's ``changedet preprocess`` output and through ONNX Runtime, instead of being retrained; its
``changedet.metrics`` keeps the training's other figures (``steps``) and gets ``rescored``.

    python -m changedet_training.rescore --model ../models/change_detector.onnx --domains flooring \
        --val-preprocessed ../data/training/pre-flooring-15
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import onnx
import onnxruntime as ort
import torch

from .data import preprocessed
from .export import detector_scoring, save_with_metadata
from .train_detector import pixel_metrics


class OnnxDetector:
    """An exported detector behind the ``model(live, reference, attention)`` call ``pixel_metrics`` makes."""

    def __init__(self, path: Path, threads: int):
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def __call__(self, live: torch.Tensor, reference: torch.Tensor, attention: torch.Tensor) -> torch.Tensor:
        feeds = {"live": live.numpy(), "reference": reference.numpy(), "attention": attention.numpy()}
        (prob,) = self.session.run(None, feeds)
        return torch.from_numpy(prob)

    def eval(self) -> OnnxDetector:
        return self

    def train(self) -> OnnxDetector:
        return self


def rescore(model: Path, val_preprocessed: Path, domains: list[str], out: Path, batch: int, threads: int) -> dict:
    """Writes ``out`` (may be ``model``) with new ``changedet.metrics`` and scoring keys; returns the metrics."""
    proto = onnx.load(str(model))
    meta = {p.key: p.value for p in proto.metadata_props}
    val, manifest = preprocessed.detector_samples(model, meta, val_preprocessed, domains)
    measured = pixel_metrics(
        OnnxDetector(model, threads), val, batch, preprocessed.collate, preprocessed.certainty, preprocessed.seen
    )
    metrics = {
        **json.loads(meta.get("changedet.metrics", "{}")),
        "val": measured,
        "rescored": {"val_data": manifest["dataset"], "val_data_seed": manifest["dataset_seed"]},
    }
    meta.update(detector_scoring(measured))
    meta["changedet.metrics"] = json.dumps(metrics, sort_keys=True)
    save_with_metadata(proto, meta, out)
    return metrics


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, required=True, help="exported change detector (ONNX)")
    p.add_argument("--val-preprocessed", type=Path, required=True, help="preprocess output of a validation site")
    p.add_argument("--domains", default="flooring", help="domains of that output to validate on")
    p.add_argument("--out", type=Path, help="where to write the rescored model (default: over --model)")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    metrics = rescore(args.model, args.val_preprocessed, args.domains.split(","), args.out or args.model, args.batch, args.threads)
    val = metrics["val"]
    print(
        f"{args.out or args.model}: uncertainty product {'on' if val['uncertainty_product'] else 'off'}; "
        f"F1 {val['with_uncertainty']['at_threshold']['f1']:.3f} with it (threshold {val['with_uncertainty']['threshold']}), "
        f"{val['without_uncertainty']['at_threshold']['f1']:.3f} without (threshold {val['without_uncertainty']['threshold']})"
    )


if __name__ == "__main__":
    main()
