import onnx
import torch
from torch.nn import functional as F

from changedet_training import regraph
from changedet_training.export import export_detector
from changedet_training.models import correlation
from changedet_training.models.cscdnet_lite import cscdnet_lite

from test_export import calibrate_batchnorm


def correlate_by_slices(f1, f2, max_displacement, stride):
    """The form the first exports used (one Slice, Mul and ReduceMean per displacement): the input here."""
    d = max_displacement
    _, _, h, w = f1.shape
    padded = F.pad(f2, (d, d, d, d))
    products = [
        (f1 * padded[:, :, d + dy : d + dy + h, d + dx : d + dx + w]).mean(dim=1, keepdim=True)
        for dy, dx in correlation.displacements(d, stride)
    ]
    return torch.cat(products, dim=1)


def ops_in(model: onnx.ModelProto, namespace: str) -> set[str]:
    """Operator types of the nodes of ``namespace``, not counting those ``regraph`` added (``NAMESPACEgemm/``)."""
    added = namespace + "gemm/"
    return {n.op_type for n in model.graph.node if n.name.startswith(namespace) and not n.name.startswith(added)}


def added_ops(model: onnx.ModelProto, namespace: str) -> set[str]:
    return {n.op_type for n in model.graph.node if n.name.startswith(namespace + "gemm/")}


def test_an_old_export_is_rewritten_to_the_same_function_with_few_nodes(tmp_path, monkeypatch):
    model = cscdnet_lite()
    h, w = model.config.input_size
    calibrate_batchnorm(model, torch.rand(2, 3, h, w), torch.rand(2, 3, h, w), torch.ones(2, 1, 30, 40))
    monkeypatch.setattr(correlation, "correlate", correlate_by_slices)
    path = tmp_path / "old.onnx"
    export_detector(model, path, "unexplained", {"changedet.threshold": "0.9"})
    monkeypatch.undo()
    old = onnx.load(str(path))
    assert "ReduceMean" in ops_in(old, "/corr_half/")

    new, changed = regraph.regraph(old)

    assert changed == list(regraph.LAYERS)
    assert regraph.largest_difference(old, new) <= 1e-5
    for layer in regraph.LAYERS:
        assert ops_in(new, f"/{layer}/") == set(), "every node of the old layer is gone"
        assert {"MatMul", "GatherElements"} <= added_ops(new, f"/{layer}/")
    assert len(new.graph.node) < len(old.graph.node) // 2
    assert [(p.key, p.value) for p in new.metadata_props] == [(p.key, p.value) for p in old.metadata_props]
    onnx.checker.check_model(new)
    again, changed = regraph.regraph(new)
    assert changed == [] and len(again.graph.node) == len(new.graph.node), "a rewritten layer is left alone"


def test_a_model_without_correlation_namespaces_is_refused():
    model = onnx.helper.make_model(
        onnx.helper.make_graph([], "empty", [], []),
        opset_imports=[onnx.helper.make_opsetid("", 17)],
    )
    model.metadata_props.add(key="changedet.arch", value="cscdnet-lite")
    try:
        regraph.regraph(model)
    except ValueError as e:
        assert "no node in namespace /corr_half/" in str(e)
    else:
        raise AssertionError("accepted a model without correlation layers")
