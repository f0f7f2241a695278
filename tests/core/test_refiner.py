"""The pluggable ONNX refiner: contract checks, numerics through onnxruntime, and use inside the Fuser."""

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from freecap_core.errors import ModelError, ShapeError
from freecap_core.frames import LidarPersons
from freecap_core.fusion import Fuser, FusionConfig
from freecap_core.refiner import OnnxRefiner


def mean_window_model(path, T=4, with_conf=True, input_name="joints"):
    """A model whose output is the window's mean pose (a temporal smoother): (N, T, 24, 3) -> (N, 24, 3)."""
    inputs = [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["N", T, 24, 3])]
    if with_conf:
        inputs.append(helper.make_tensor_value_info("confidence", TensorProto.FLOAT, ["N", T, 24]))
    out = helper.make_tensor_value_info("refined", TensorProto.FLOAT, ["N", 24, 3])
    axes = helper.make_tensor("axes", TensorProto.INT64, [1], [1])
    node = helper.make_node("ReduceMean", [input_name, "axes"], ["refined"], keepdims=0)
    graph = helper.make_graph([node], "mean_window", inputs, [out], initializer=[axes])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def test_refiner_runs_the_model_in_the_documented_frame(tmp_path):
    rng = np.random.default_rng(0)
    ref = OnnxRefiner(mean_window_model(tmp_path / "m.onnx", T=4))
    assert ref.window == 4
    J = rng.normal(0, 0.3, (3, 4, 24, 3)) + np.array([8.0, 2.0, -0.8])
    out = ref.refine(J, np.ones((3, 4, 24)))
    # pelvis-relative to the last frame, mean over the window, pelvis added back (float32 round-off)
    root = J[:, -1, 0]
    expect = (J - root[:, None, None]).mean(1) + root[:, None]
    np.testing.assert_allclose(out, expect, atol=1e-5)


def test_refiner_contract_violations(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        OnnxRefiner(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot load"):
        OnnxRefiner(tmp_path / "junk.onnx")
    with pytest.raises(ModelError, match="named 'joints'"):
        OnnxRefiner(mean_window_model(tmp_path / "bad.onnx", input_name="x", with_conf=False))
    ref = OnnxRefiner(mean_window_model(tmp_path / "m.onnx", T=3, with_conf=False))
    with pytest.raises(ShapeError):
        ref.refine(np.zeros((2, 5, 24, 3)))
    with pytest.raises(ShapeError):
        ref.refine(np.full((2, 3, 24, 3), np.nan))


def test_fuser_applies_the_refiner_after_the_window_fills(tmp_path):
    path = mean_window_model(tmp_path / "m.onnx", T=3)
    rng = np.random.default_rng(1)
    base = rng.normal(0, 0.3, (24, 3)) + np.array([9.0, 0.0, -0.8])
    plain, refined = Fuser(), Fuser(FusionConfig(refiner_path=str(path)))
    outs_p, outs_r = [], []
    for f in range(5):
        L = (base + rng.normal(0, 0.03, (24, 3)))[None]
        fr = LidarPersons("lidar0", 0.1 * f, f, [3], L, np.ones((1, 24)), L.mean(1))
        outs_p.append(plain.process(fr).joints[0])
        outs_r.append(refined.process(fr).joints[0])
    # before the window is full the refiner is not used: identical to the plain fuser
    np.testing.assert_allclose(outs_r[0], outs_p[0])
    np.testing.assert_allclose(outs_r[1], outs_p[1])
    # from the third frame on the output is the window mean (static person: closer to the truth)
    assert not np.allclose(outs_r[2], outs_p[2])
    err_r = np.mean([np.linalg.norm(o - base, axis=-1).mean() for o in outs_r[2:]])
    err_p = np.mean([np.linalg.norm(o - base, axis=-1).mean() for o in outs_p[2:]])
    assert err_r < err_p
