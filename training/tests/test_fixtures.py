import numpy as np
import onnxruntime as ort

from changedet_training.fixtures import GAIN, SHIFT, SIZE, aligner_fixture, aligner_metadata
from changedet_training.export import save_with_metadata


def test_the_aligner_fixture_fits_the_contract_and_computes_what_it_says(tmp_path):
    path = tmp_path / "aligner.onnx"
    save_with_metadata(aligner_fixture(), aligner_metadata(), path)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["source", "target"]
    assert [o.name for o in session.get_outputs()] == ["flow", "uncertainty"]
    assert session.get_modelmeta().custom_metadata_map["changedet.kind"] == "aligner"

    h, w = SIZE
    rng = np.random.default_rng(0)
    source = rng.random((2, 3, h, w), dtype=np.float32)
    target = source.copy()
    target[1, :, 10:20, 30:40] += 0.1  # the second pair differs in one block
    flow, uncertainty = session.run(None, {"source": source, "target": target})
    assert flow.shape == (2, 2, h, w) and uncertainty.shape == (2, 1, h, w)
    assert np.all(flow[:, 0] == SHIFT[0]) and np.all(flow[:, 1] == SHIFT[1])
    assert np.all(uncertainty[0] == 0.0)
    assert np.allclose(uncertainty[1, 0, 10:20, 30:40], 0.1 * GAIN, atol=1e-5)
    outside = uncertainty[1, 0].copy()
    outside[10:20, 30:40] = 0.0
    assert np.all(outside == 0.0)
