"""Rewrites the correlation layers of an exported change detector into the current ``correlate``.

A detector exported before ``correlate`` became batched matrix products (``models/correlation.py``) holds
each correlation layer as some 500–750 Slice / Mul / ReduceMean nodes. Its weights do not change, so the
layer is re-expressed in place rather than retrained: every node of the layer's namespace (``/corr_half/``,
``/corr_eighth/``: the module names in ``models/siamese.py``) is replaced by a fresh export of
``Correlation`` with that layer's displacement settings, wired to the same two feature maps and the same
output. The result is checked against the original on random inputs (batch of 2) before it is written.
Run it on the float32 model, then quantise (``changedet_training.quantize``) as usual.

    python -m changedet_training.regraph --model ../models/change_detector.onnx --out /tmp/detector.onnx
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from .export import DETECTORS, OPSET, save_with_metadata
from .models.correlation import Correlation

LAYERS = ("corr_half", "corr_eighth")
"""The correlation modules of ``SiameseChangeNet``; their ONNX namespaces are ``/NAME/``."""


def _layer_export(layer: Correlation, channels: int, size: tuple[int, int]) -> onnx.GraphProto:
    """``layer`` alone as an ONNX graph: inputs ``f1``, ``f2`` [N, C, H, W], output ``corr``."""
    example = (torch.rand(1, channels, *size), torch.rand(1, channels, *size))
    buffer = io.BytesIO()
    torch.onnx.export(
        layer,
        example,
        buffer,
        input_names=["f1", "f2"],
        output_names=["corr"],
        dynamic_axes={"f1": {0: "N"}, "f2": {0: "N"}, "corr": {0: "N"}},
        opset_version=OPSET,
        dynamo=False,
    )
    return onnx.load_from_string(buffer.getvalue()).graph


def _splice(graph: onnx.GraphProto, namespace: str, layer: Correlation, shapes: dict[str, list[int]]) -> bool:
    """Replaces the nodes of ``namespace`` in ``graph`` by an export of ``layer`` (``NAMESPACEgemm/``); false,
    and nothing changed, when the layer already is in that form."""
    rewritten = namespace + "gemm/"
    old = [n for n in graph.node if n.name.startswith(namespace) and not n.name.startswith(rewritten)]
    if not old:
        if any(n.name.startswith(rewritten) for n in graph.node):
            return False
        raise ValueError(f"no node in namespace {namespace}")
    produced = {o for n in old for o in n.output}
    inputs = {i for n in old for i in n.input if i and i not in produced}
    used_outside = {i for n in graph.node if not n.name.startswith(namespace) for i in n.input}
    used_outside |= {o.name for o in graph.output}
    outputs = [o for n in old for o in n.output if o in used_outside]
    # The zero padding belongs to f2 (the reference branch); the other input is f1.
    pads = [n for n in old if n.op_type == "Pad"]
    if len(inputs) != 2 or len(outputs) != 1 or len(pads) != 1 or pads[0].input[0] not in inputs:
        raise ValueError(f"{namespace} is not a correlation layer of two feature maps")
    f2 = pads[0].input[0]
    (f1,) = inputs - {f2}
    _, channels, h, w = shapes[f1]
    fresh = _layer_export(layer, channels, (h, w))
    rename = {"f1": f1, "f2": f2, "corr": outputs[0]}

    def name(tensor: str) -> str:
        return rename.get(tensor, f"{rewritten}{tensor}" if tensor else tensor)

    for node in fresh.node:
        node.name = f"{rewritten}{node.name}"
        node.input[:] = [name(i) for i in node.input]
        node.output[:] = [name(o) for o in node.output]
    for initializer in fresh.initializer:
        initializer.name = name(initializer.name)
    first = next(i for i, n in enumerate(graph.node) if n.name.startswith(namespace))
    kept = [n for n in graph.node if not n.name.startswith(namespace)]
    del graph.node[:]
    graph.node.extend(kept[:first] + list(fresh.node) + kept[first:])
    graph.initializer.extend(fresh.initializer)
    return True


def regraph(model: onnx.ModelProto) -> tuple[onnx.ModelProto, list[str]]:
    """A copy of ``model`` with each correlation layer in the current form, and the layers rewritten (a
    layer already in that form is left as it is)."""
    meta = {p.key: p.value for p in model.metadata_props}
    config = DETECTORS[meta["changedet.arch"]]().config
    settings = {"corr_half": config.corr_half, "corr_eighth": config.corr_eighth}
    out = onnx.ModelProto()
    out.CopyFrom(model)
    inferred = onnx.shape_inference.infer_shapes(model).graph
    shapes = {
        v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
        for v in [*inferred.value_info, *inferred.input]
    }
    changed = []
    for layer in LAYERS:
        if _splice(out.graph, f"/{layer}/", Correlation(*settings[layer]).eval(), shapes):
            changed.append(layer)
    return out, changed


def largest_difference(a: onnx.ModelProto, b: onnx.ModelProto, seed: int = 0) -> float:
    """Max |a − b| of the two models' output on random inputs of a batch of 2 (binary attention)."""
    rng = np.random.default_rng(seed)
    first, second = (ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]) for m in (a, b))
    feeds = {}
    for i in first.get_inputs():
        shape = [2, *i.shape[1:]]
        values = rng.random(shape, dtype=np.float32)
        feeds[i.name] = (values > 0.3).astype(np.float32) if i.name == "attention" else values
    (x,), (y,) = first.run(None, feeds), second.run(None, feeds)
    return float(np.abs(x - y).max())


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, required=True, help="exported change detector (float32)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--tolerance", type=float, default=1e-4, help="largest output difference accepted")
    args = p.parse_args(argv)
    model = onnx.load(str(args.model))
    rewritten, changed = regraph(model)
    if not changed:
        print(f"{args.model}: every correlation layer is already in the current form; nothing written")
        return
    difference = largest_difference(model, rewritten)
    if difference > args.tolerance:
        raise SystemExit(f"the rewritten model differs from the original by {difference:.2e} (> {args.tolerance})")
    save_with_metadata(rewritten, {p.key: p.value for p in model.metadata_props}, args.out)
    nodes = (len(model.graph.node), len(rewritten.graph.node))
    print(f"wrote {args.out}: {', '.join(changed)} rewritten, {nodes[0]} → {nodes[1]} nodes, "
          f"largest output difference {difference:.2e}")


if __name__ == "__main__":
    main()
