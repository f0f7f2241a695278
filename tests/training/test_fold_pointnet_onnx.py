"""training/fold_pointnet_onnx.py: the folded and the chunked graphs are the same network; the committed model is both."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from freecap_core.lidar_pose import DEFAULT_MODEL_PATH, LidarPoseEstimator
from training.fold_pointnet_onnx import chunk_point_axis, fold_global_features

V4_PATH = DEFAULT_MODEL_PATH.with_name("lidar_pose_v4.onnx")  # committed unfolded; v5 keeps its network frozen


def _session(model_bytes):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(model_bytes, sess_options=opts, providers=["CPUExecutionProvider"])


def _points(batch, seed=0):
    # a person-sized cloud in the normalised frame: +-0.3 m across, 1.7 m tall
    rng = np.random.default_rng(seed)
    return (rng.uniform(-1, 1, (batch, 96, 3)) * [0.3, 0.3, 0.85] + [0, 0, 0.85]).astype(np.float32)


def test_folded_v4_gives_the_unfolded_answers():
    model = onnx.load(str(V4_PATH))
    folded = fold_global_features(model)
    ops, ops_folded = [n.op_type for n in model.graph.node], [n.op_type for n in folded.graph.node]
    assert "Expand" in ops and "Expand" not in ops_folded
    assert ops_folded.count("Conv") == ops.count("Conv") + 1  # the split convolution's two halves
    p = _points(7)
    (direct,), (fast,) = (_session(m.SerializeToString()).run(["joints"], {"points": p}) for m in (model, folded))
    # float32 rounding of a sum taken in another order: ~1e-6 m on joints of ~1 m (seeds 0-2: <= 6e-7 m)
    np.testing.assert_allclose(fast, direct, rtol=0, atol=1e-5)


def test_committed_default_model_is_folded_and_keeps_v4_joints():
    folded = onnx.load(str(DEFAULT_MODEL_PATH))
    made_by = {o: n.op_type for n in folded.graph.node for o in n.output}
    # no global feature copied to every point and concatenated (the chunks' Expand repeats it per chunk only)
    assert not any(n.op_type == "Concat" and any(made_by.get(i) == "Expand" for i in n.input) for n in folded.graph.node)
    p = _points(5, seed=1)
    joints_v5, _ = LidarPoseEstimator(mirror_average=False).predict(p)
    joints_v4, _ = LidarPoseEstimator(V4_PATH, mirror_average=False).predict(p)
    np.testing.assert_allclose(joints_v5, joints_v4, rtol=0, atol=1e-5)
    again, _ = LidarPoseEstimator(mirror_average=False).predict(p)
    np.testing.assert_array_equal(again, joints_v5)  # same input, same output


def test_graph_without_the_pattern_is_refused():
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 4])
    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "plain", [x], [y])
    with pytest.raises(ValueError, match="no Conv"):
        fold_global_features(helper.make_model(graph))


def test_chunked_v4_gives_the_unchunked_answers_at_any_even_point_count():
    folded = fold_global_features(onnx.load(str(V4_PATH)))
    chunked = chunk_point_axis(folded, 2)
    assert chunked.graph.input[0].type.tensor_type.shape.dim[1].dim_param == "points"
    p = _points(6, seed=2)
    (unchunked,), (fast,) = (_session(m.SerializeToString()).run(["joints"], {"points": p}) for m in (folded, chunked))
    # float32 rounding: the 256 -> 256 layer's sum in one pass instead of two slices (seeds 0-2: <= 5e-7 m)
    np.testing.assert_allclose(fast, unchunked, rtol=0, atol=1e-5)
    # a set of 20 points given as its 20 points, or cycled to 32, 64 or 96: the same bits (max pooling, and one pass)
    sess = _session(chunked.SerializeToString())
    cycled = p[:1, np.arange(96) % 20]
    (ref,) = sess.run(["joints"], {"points": cycled})
    for n in (20, 32, 64, 96):
        (got,) = sess.run(["joints"], {"points": np.ascontiguousarray(cycled[:, :n])})
        np.testing.assert_array_equal(got, ref)


def test_committed_default_model_is_chunked():
    model = onnx.load(str(DEFAULT_MODEL_PATH))
    assert model.graph.input[0].type.tensor_type.shape.dim[1].dim_param == "points"
    assert LidarPoseEstimator().set_input_multiple == 2


def test_a_graph_that_mixes_points_is_not_chunked():
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 8, 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["B", 3])
    graph = helper.make_graph([helper.make_node("ReduceMean", ["x"], ["y"], axes=[1], keepdims=0)], "mean", [x], [y])
    with pytest.raises(ValueError, match="ReduceMean"):
        chunk_point_axis(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), 2)
