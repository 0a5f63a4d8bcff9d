"""ONNX export with the DESIGN §3 contract, and the parity check against PyTorch.

Every file carries ``metadata_props`` under the ``changedet.`` prefix (listed in models/README.md) that
the service checks at load. Inputs are fixed-size except the batch dimension, so the input size in the
metadata is also the only size the graph accepts.

    python -m changedet_training.export descriptor --checkpoint ../data/training/checkpoints/descriptor/last.pt \
        --out ../models/patch_descriptor.onnx --metrics ../data/training/checkpoints/descriptor/eval.json
    python -m changedet_training.export detector --arch cscdnet-lite \
        --checkpoint ../data/training/checkpoints/detector-lite/last.pt --out ../models/change_detector.onnx
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from .models.cscdnet import cscdnet
from .models.cscdnet_lite import cscdnet_lite, cscdnet_lite_dilated, cscdnet_lite_gated
from .models.patch_descriptor import PatchDescriptor
from .models.siamese import SiameseChangeNet

OPSET = 17
CONTRACT_VERSION = "1"
DESCRIPTOR_SIZE = (480, 640)  # (height, width): the attention grid is 30×40 at this size
DETECTORS = {
    "cscdnet": cscdnet,
    "cscdnet-lite": cscdnet_lite,
    "cscdnet-lite-gated": cscdnet_lite_gated,
    "cscdnet-lite-dilated": cscdnet_lite_dilated,
}


def descriptor_metadata(model: PatchDescriptor, size: tuple[int, int], extra: dict[str, str]) -> dict[str, str]:
    return {
        "changedet.kind": "patch_descriptor",
        "changedet.version": CONTRACT_VERSION,
        "changedet.input_height": str(size[0]),
        "changedet.input_width": str(size[1]),
        "changedet.stride": str(model.stride),
        "changedet.dim": str(model.dim),
        **extra,
    }


def detector_metadata(model: SiameseChangeNet, polarity: str, extra: dict[str, str]) -> dict[str, str]:
    c = model.config
    return {
        "changedet.kind": "change_detector",
        "changedet.version": CONTRACT_VERSION,
        "changedet.arch": c.arch,
        "changedet.input_height": str(c.input_size[0]),
        "changedet.input_width": str(c.input_size[1]),
        "changedet.attention_grid": f"{c.attention_grid[0]}x{c.attention_grid[1]}",
        "changedet.polarity": polarity,
        **extra,
    }


def _export(
    model: torch.nn.Module, inputs: dict[str, torch.Tensor], output: str, path: Path, metadata: dict[str, str]
) -> None:
    model.eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        model,
        tuple(inputs.values()),
        str(path),
        input_names=list(inputs),
        output_names=[output],
        dynamic_axes={name: {0: "N"} for name in [*inputs, output]},
        opset_version=OPSET,
        dynamo=False,
    )
    proto = onnx.load(str(path))
    # The exporter leaves some output dims symbolic; inputs are fixed-size, so write them out.
    with torch.no_grad():
        shape = model(*inputs.values()).shape
    for dim, size in zip(proto.graph.output[0].type.tensor_type.shape.dim[1:], shape[1:]):
        dim.dim_value = size
    save_with_metadata(proto, metadata, path)


def save_with_metadata(proto: onnx.ModelProto, metadata: dict[str, str], path: Path) -> None:
    """Replaces the model's ``metadata_props`` with ``metadata``, checks the model and writes it to ``path``."""
    del proto.metadata_props[:]
    for key, value in metadata.items():
        proto.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


def export_descriptor(
    model: PatchDescriptor, path: Path, extra: dict[str, str] | None = None, size: tuple[int, int] = DESCRIPTOR_SIZE
) -> dict[str, torch.Tensor]:
    """Writes ``path``; returns the example inputs used (for the parity check)."""
    inputs = {"image": torch.rand(1, 3, *size)}
    _export(model, inputs, "descriptors", path, descriptor_metadata(model, size, extra or {}))
    return inputs


def export_detector(
    model: SiameseChangeNet, path: Path, polarity: str, extra: dict[str, str] | None = None
) -> dict[str, torch.Tensor]:
    h, w = model.config.input_size
    inputs = {
        "live": torch.rand(1, 3, h, w),
        "reference": torch.rand(1, 3, h, w),
        "attention": (torch.rand(1, 1, *model.config.attention_grid) > 0.3).float(),
    }
    _export(model, inputs, "change_prob", path, detector_metadata(model, polarity, extra or {}))
    return inputs


def parity(model: torch.nn.Module, path: Path, inputs: dict[str, torch.Tensor]) -> float:
    """Max |onnxruntime − PyTorch| over the output, on ``inputs`` with a batch of 2 (exercises N)."""
    batch = {k: torch.cat([v, v.flip(-1)]) for k, v in inputs.items()}
    with torch.no_grad():
        expected = model.eval()(*batch.values()).numpy()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (got,) = session.run(None, {k: v.numpy() for k, v in batch.items()})
    return float(np.abs(got - expected).max())


def _load_weights(model: torch.nn.Module, checkpoint: Path) -> dict:
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    model.load_state_dict(state["model"])
    return state.get("extra", {})


def detector_scoring(
    val: dict,
    threshold: float | None = None,
    threshold_without_uncertainty: float | None = None,
    uncertainty_product: str | None = None,
) -> dict[str, str]:
    """The detector's default scoring metadata: the given values, else the validation's
    (``train_detector.pixel_metrics``: ``with_uncertainty`` / ``without_uncertainty`` when it measured both,
    else one ``threshold``). Keys left out fall back to the service's defaults (product on, 0.5)."""
    measured_both = "with_uncertainty" in val
    if threshold is None:
        threshold = val["with_uncertainty"]["threshold"] if measured_both else val.get("threshold")
    if threshold_without_uncertainty is None and measured_both:
        threshold_without_uncertainty = val["without_uncertainty"]["threshold"]
    if uncertainty_product is None and measured_both:
        uncertainty_product = str(val["uncertainty_product"]).lower()
    values = {
        "changedet.threshold": threshold,
        "changedet.threshold_without_uncertainty": threshold_without_uncertainty,
    }
    out = {}
    for key, value in values.items():
        if value is None:
            continue
        if not 0 < value < 1:
            raise SystemExit(f"{key} must be in (0, 1), got {value}")
        out[key] = str(value)
    if uncertainty_product is not None:
        out["changedet.uncertainty_product"] = uncertainty_product
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Export a trained model to ONNX with changedet metadata")
    p.add_argument("kind", choices=["descriptor", "detector"])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--arch", choices=sorted(DETECTORS), default="cscdnet-lite")
    p.add_argument("--polarity", default="none", help="attention polarity the detector was trained with")
    p.add_argument("--metrics", type=Path, help="JSON file of metrics to embed as changedet.metrics")
    p.add_argument("--training", default=None, help="text for changedet.training (default: from checkpoint)")
    p.add_argument(
        "--threshold", type=float, help="changedet.threshold (default: the validation threshold in --metrics, if any)"
    )
    p.add_argument(
        "--threshold-without-uncertainty",
        type=float,
        help="changedet.threshold_without_uncertainty (default: from --metrics, if it measured both scorings)",
    )
    p.add_argument(
        "--uncertainty-product",
        choices=["true", "false"],
        help="changedet.uncertainty_product (default: the scoring --metrics chose, if any)",
    )
    args = p.parse_args(argv)

    model = PatchDescriptor() if args.kind == "descriptor" else DETECTORS[args.arch]()
    info = _load_weights(model, args.checkpoint)
    extra = {"changedet.training": args.training or json.dumps(info, sort_keys=True)}
    if args.metrics:
        metrics = json.loads(args.metrics.read_text())
        extra["changedet.metrics"] = json.dumps(metrics, sort_keys=True)
    if args.kind == "detector":
        val = metrics.get("val", {}) if args.metrics else {}
        extra.update(
            detector_scoring(val, args.threshold, args.threshold_without_uncertainty, args.uncertainty_product)
        )
    if args.kind == "descriptor":
        inputs = export_descriptor(model, args.out, extra)
    else:
        inputs = export_detector(model, args.out, args.polarity, extra)
    diff = parity(model, args.out, inputs)
    print(f"{args.out}: {args.out.stat().st_size / 1e6:.1f} MB, parity max |Δ| = {diff:.2e}")
    if diff > 1e-4:
        raise SystemExit(f"parity check failed: {diff:.2e} > 1e-4")


if __name__ == "__main__":
    main()
