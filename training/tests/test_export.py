import dataclasses

import onnx
import pytest
import torch
from torch import nn

from changedet_training.export import detector_scoring, export_descriptor, export_detector, parity
from changedet_training.models.cscdnet import cscdnet
from changedet_training.models.cscdnet_lite import CONFIG as LITE
from changedet_training.models.cscdnet_lite import cscdnet_lite, cscdnet_lite_dilated, cscdnet_lite_gated
from changedet_training.models.patch_descriptor import PatchDescriptor
from changedet_training.models.siamese import SiameseChangeNet


def metadata(path) -> dict[str, str]:
    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


def io(path) -> tuple[list, list]:
    graph = onnx.load(str(path), load_external_data=False).graph
    shape = lambda v: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
    return [(v.name, shape(v)) for v in graph.input], [(v.name, shape(v)) for v in graph.output]


def test_descriptor_export_contract_and_parity(tmp_path):
    model = PatchDescriptor().eval()
    path = tmp_path / "d.onnx"
    inputs = export_descriptor(model, path, {"changedet.training": "test"})
    assert parity(model, path, inputs) <= 1e-4
    meta = metadata(path)
    assert meta["changedet.kind"] == "patch_descriptor"
    assert (meta["changedet.stride"], meta["changedet.dim"]) == ("16", "128")
    assert (meta["changedet.input_height"], meta["changedet.input_width"]) == ("480", "640")
    assert io(path) == ([("image", ["N", 3, 480, 640])], [("descriptors", ["N", 128, 30, 40])])
    assert onnx.load(str(path)).opset_import[0].version >= 17


def calibrate_batchnorm(model: nn.Module, *inputs: torch.Tensor) -> nn.Module:
    """Give BatchNorm the statistics of real activations, as training would.

    With fresh running statistics (mean 0, variance 1) nothing is normalised in eval mode, activations
    grow with depth through 40 random layers, and the softmax saturates where float32 rounding differs
    between runtimes: parity would test the initialisation, not the graph.
    """
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.reset_running_stats()
            m.momentum = None  # cumulative average
    model.train()
    with torch.no_grad():
        model(*inputs)
    return model.eval()


def check_detector(model, path):
    h, w = model.config.input_size
    calibrate_batchnorm(model, torch.rand(2, 3, h, w), torch.rand(2, 3, h, w), torch.ones(2, 1, 30, 40))
    inputs = export_detector(model, path, "none")
    assert parity(model, path, inputs) <= 1e-4
    meta = metadata(path)
    assert meta["changedet.kind"] == "change_detector"
    assert meta["changedet.arch"] == model.config.arch
    assert meta["changedet.attention_grid"] == "30x40"
    assert io(path) == (
        [("live", ["N", 3, h, w]), ("reference", ["N", 3, h, w]), ("attention", ["N", 1, 30, 40])],
        [("change_prob", ["N", 1, h, w])],
    )


@pytest.mark.parametrize("make", [cscdnet_lite, cscdnet_lite_gated, cscdnet_lite_dilated])
def test_lite_detector_export_contract_and_parity(tmp_path, make):
    check_detector(make().eval(), tmp_path / "lite.onnx")


def test_attention_resize_agrees_with_onnxruntime_at_the_faithful_size(tmp_path):
    """At 640×512 the 30×40 grid is resized to 64×80, where float-scaled nearest resizing goes wrong."""
    model = SiameseChangeNet(dataclasses.replace(LITE, input_size=(512, 640)))
    check_detector(model.eval(), tmp_path / "lite-640.onnx")


@pytest.mark.slow
def test_faithful_detector_export_contract_and_parity(tmp_path):
    check_detector(cscdnet().eval(), tmp_path / "cscdnet.onnx")


def test_detector_scoring_comes_from_validation_unless_the_command_line_says_otherwise():
    val = {
        "threshold": 0.9,
        "uncertainty_product": False,
        "with_uncertainty": {"threshold": 0.02},
        "without_uncertainty": {"threshold": 0.9},
    }
    assert detector_scoring(val) == {
        "changedet.threshold": "0.02",
        "changedet.threshold_without_uncertainty": "0.9",
        "changedet.uncertainty_product": "false",
    }
    assert detector_scoring(val, threshold=0.3, uncertainty_product="true")["changedet.threshold"] == "0.3"
    assert detector_scoring(val, threshold=0.3, uncertainty_product="true")["changedet.uncertainty_product"] == "true"
    # One scoring measured (GT-flow source), or no metrics: only what is known is written.
    assert detector_scoring({"threshold": 0.4}) == {"changedet.threshold": "0.4"}
    assert detector_scoring({}) == {}
    with pytest.raises(SystemExit, match="threshold_without_uncertainty must be in"):
        detector_scoring(val, threshold_without_uncertainty=1.5)
