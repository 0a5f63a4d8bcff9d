"""8-bit quantisation of an exported change detector, calibrated on ``changedet preprocess`` output.

The change detector is the largest single cost of a detection on CPU (about 240 ms of the 2-core machine's
≈ 540 ms at 512×384). ONNX Runtime's static quantisation turns it into int8 kernels (QDQ format, weights
per output channel, activations unsigned per tensor): 150 ms instead of 235 ms per call here
(models/README.md), with the same validation and test F1. Activation ranges are calibrated on real
detector inputs — live frame, warped reference and attention from the pipeline — of a site that is not a
test site; the file keeps every ``changedet.*`` key of the source model and gets
``changedet.quantization``. Re-choose its scoring afterwards with ``changedet_training.rescore``, since
quantisation moves the probabilities a little.

    python -m changedet_training.quantize --model ../models/change_detector.onnx \
        --calibration ../data/training/pre-flooring-15 --out ../data/training/change_detector_int8.onnx
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import onnx
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from .data import preprocessed
from .export import save_with_metadata


class Calibration(CalibrationDataReader):
    """Feeds the detector's three inputs of each calibration sample, one sample at a time."""

    def __init__(self, samples: list[preprocessed.StoredSample]):
        self.batches = iter(samples)

    def get_next(self) -> dict | None:
        sample = next(self.batches, None)
        if sample is None:
            return None
        live, reference, attention, _ = preprocessed.collate([sample])
        return {"live": live.numpy(), "reference": reference.numpy(), "attention": attention.numpy()}


def quantize(model: Path, calibration: Path, domains: list[str], frames: int, out: Path) -> dict[str, str]:
    """Writes the int8 model to ``out``; returns its metadata."""
    meta = {p.key: p.value for p in onnx.load(str(model), load_external_data=False).metadata_props}
    samples, manifest = preprocessed.detector_samples(model, meta, calibration, domains)
    chosen = samples[:: max(1, len(samples) // frames)][:frames]
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quantized = Path(tmp) / "quantized.onnx"
        quant_pre_process(str(model), str(prepared), skip_symbolic_shape=True)
        quantize_static(
            str(prepared),
            str(quantized),
            Calibration(chosen),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
        )
        proto = onnx.load(str(quantized))
    meta["changedet.quantization"] = json.dumps(
        {
            "method": "onnxruntime quantize_static, QDQ, int8 weights per channel, uint8 activations (min-max)",
            "source_model": model.name,
            "calibration_data": manifest["dataset"],
            "calibration_data_seed": manifest["dataset_seed"],
            "calibration_frames": len(chosen),
        },
        sort_keys=True,
    )
    save_with_metadata(proto, meta, out)
    return meta


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, required=True, help="exported change detector (float32 ONNX)")
    p.add_argument("--calibration", type=Path, required=True, help="preprocess output of a non-test site")
    p.add_argument("--domains", default="flooring")
    p.add_argument("--frames", type=int, default=32, help="calibration frames, evenly spaced")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    quantize(args.model, args.calibration, args.domains.split(","), args.frames, args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
