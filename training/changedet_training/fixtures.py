"""Contract fixtures: small hand-built ONNX graphs that the Rust tests load through ONNX Runtime.

No trained aligner ships: DESIGN §1 makes the Rust DIS aligner the default because PDCNet weights cannot
be had here. The service must still load any model that fits the ``aligner`` contract of DESIGN §3 and use
it in place of DIS, and that path needs a real ONNX file to be tested with. This one is the smallest honest
aligner: it claims one constant displacement for every pixel and is uncertain where the two frames differ,
so a test can predict exactly what the service must do with its outputs.

    python -m changedet_training.fixtures aligner --out ../tests/fixtures/aligner_constant_shift.onnx

Inputs ``source`` (reference) and ``target`` (live), [N,3,H,W] float32 in [0, 1]; outputs ``flow``
[N,2,H,W] (target → source, pixels of the model's input, here the constant ``SHIFT``) and
``uncertainty`` [N,1,H,W] = clip(``GAIN`` · mean over channels of |target − source|, 0, 1).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from .export import CONTRACT_VERSION, OPSET, save_with_metadata

SIZE = (240, 320)  # (height, width): half the working size, so the service must rescale the flow
SHIFT = (4.0, -2.0)  # (dx, dy) in pixels of the model's input
GAIN = 4.0


def aligner_fixture() -> onnx.ModelProto:
    """The constant-shift aligner described in the module docstring."""
    h, w = SIZE
    image = ["N", 3, h, w]
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, image) for n in ("source", "target")]
    outputs = [
        helper.make_tensor_value_info("flow", TensorProto.FLOAT, ["N", 2, h, w]),
        helper.make_tensor_value_info("uncertainty", TensorProto.FLOAT, ["N", 1, h, w]),
    ]
    constants = [
        numpy_helper.from_array(np.array(GAIN, np.float32), "gain"),
        numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
        numpy_helper.from_array(np.array(1.0, np.float32), "one"),
        numpy_helper.from_array(np.array(SHIFT, np.float32).reshape(1, 2, 1, 1), "shift"),
    ]
    nodes = [
        helper.make_node("Sub", ["target", "source"], ["difference"]),
        helper.make_node("Abs", ["difference"], ["absolute"]),
        helper.make_node("ReduceMean", ["absolute"], ["mean"], axes=[1], keepdims=1),
        helper.make_node("Mul", ["mean", "gain"], ["scaled"]),
        helper.make_node("Clip", ["scaled", "zero", "one"], ["uncertainty"]),
        # [N,1,H,W] · 0 + [1,2,1,1] broadcasts the shift to every pixel of every batch item.
        helper.make_node("Mul", ["mean", "zero"], ["zeros"]),
        helper.make_node("Add", ["zeros", "shift"], ["flow"]),
    ]
    graph = helper.make_graph(nodes, "aligner_constant_shift", inputs, outputs, initializer=constants)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="changedet")


def aligner_metadata() -> dict[str, str]:
    return {
        "changedet.kind": "aligner",
        "changedet.version": CONTRACT_VERSION,
        "changedet.input_height": str(SIZE[0]),
        "changedet.input_width": str(SIZE[1]),
        "changedet.training": f"none: contract fixture (flow = {SHIFT} px, uncertainty = {GAIN}·|target − source|)",
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Write a contract fixture model")
    p.add_argument("kind", choices=["aligner"])
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    save_with_metadata(aligner_fixture(), aligner_metadata(), args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
