"""Generated stand-ins for the 2D pose ONNX models: the real input/output signatures, known outputs.

:func:`make_box_detector_onnx` builds a detector with the YOLOX/RTMDet end2end outputs whose boxes
are the extents of the bright pixels of each input channel; :func:`make_blob_pose_onnx` an
RTMPose-like model whose SimCC peaks sit at the brightest column/row of one channel. Their own
compute is a few reductions, so every expected output is known by hand (the pose tests) and the
cost of the pipeline around the models can be measured (``freecap models overhead``). They need
the ``onnx`` package (a test dependency), which only these builders import.
"""

from __future__ import annotations

import os

import numpy as np


def make_box_detector_onnx(
    path, *, input_wh: tuple[int, int] = (64, 64), threshold: float = 0.5, dynamic: bool = False
) -> None:
    """A detector with YOLOX/RTMDet end2end outputs whose boxes are known functions of the input.

    Input ``input`` (1, 3, H, W) float32 (normalised). For each channel c the model returns the
    bounding box of the pixels whose value exceeds ``threshold`` — ``x0, y0, x1, y1`` in input
    pixels (pixel centres, inclusive) — and score 1 (0 when no pixel does): ``dets`` (1, 3, 5)
    float32 and ``labels`` (1, 3) int64 zeros (all "person"). ``dynamic`` leaves H, W symbolic.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    W, H = input_wh
    big = 1e6
    xs = np.arange(W, dtype=np.float32)
    ys = np.arange(H, dtype=np.float32)
    inits = [
        numpy_helper.from_array(np.array(threshold, np.float32), "thr"),
        numpy_helper.from_array(xs, "xs"),
        numpy_helper.from_array(ys, "ys"),
        numpy_helper.from_array(np.array(big, np.float32), "big"),
        numpy_helper.from_array(np.array(1.0, np.float32), "one"),
        numpy_helper.from_array(np.zeros((1, 3), np.int64), "labels_const"),
    ]
    n = helper.make_node
    nodes = [
        n("Greater", ["input", "thr"], ["gt"]),
        n("Cast", ["gt"], ["mask"], to=TensorProto.FLOAT),
        n("ReduceMax", ["mask"], ["col"], axes=[2], keepdims=0),  # (1, 3, W)
        n("ReduceMax", ["mask"], ["row"], axes=[3], keepdims=0),  # (1, 3, H)
    ]
    for axis_name, prof, coords in (("x", "col", "xs"), ("y", "row", "ys")):
        nodes += [
            n("Sub", ["one", prof], [f"not_{prof}"]),
            n("Mul", [prof, coords], [f"{axis_name}_in"]),
            n("Mul", [f"not_{prof}", "big"], [f"{axis_name}_pen"]),
            n("Add", [f"{axis_name}_in", f"{axis_name}_pen"], [f"{axis_name}_lo"]),
            n("Sub", [f"{axis_name}_in", f"{axis_name}_pen"], [f"{axis_name}_hi"]),
            n("ReduceMin", [f"{axis_name}_lo"], [f"{axis_name}0"], axes=[2], keepdims=1),
            n("ReduceMax", [f"{axis_name}_hi"], [f"{axis_name}1"], axes=[2], keepdims=1),
        ]
    nodes += [
        n("ReduceMax", ["col"], ["score"], axes=[2], keepdims=1),
        n("Concat", ["x0", "y0", "x1", "y1", "score"], ["dets"], axis=2),
        n("Identity", ["labels_const"], ["labels"]),
    ]
    hw = ["H", "W"] if dynamic else [H, W]
    graph = helper.make_graph(
        nodes, "box_detector",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, *hw])],
        [helper.make_tensor_value_info("dets", TensorProto.FLOAT, [1, 3, 5]),
         helper.make_tensor_value_info("labels", TensorProto.INT64, [1, 3])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="freecap-test")
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, os.fspath(path))


def make_blob_pose_onnx(
    path,
    *,
    input_wh: tuple[int, int] = (30, 40),
    split: int = 2,
    channel: int = 1,
    shifts=None,
    weights=None,
    batch: int | None = None,
    num_keypoints: int = 17,
) -> None:
    """An RTMPose-like model: SimCC peaks at the brightest column/row of one input channel.

    Input ``input`` (N, 3, H, W) float32 (N symbolic unless ``batch``). With ``p_x`` the max over
    rows of channel ``channel`` (a profile over the W columns), keypoint k's ``simcc_x`` (N, K,
    W*split) has ``weights[k] * p_x[c]`` at bin ``split*c + shifts[k]`` and 0 in bins no column
    maps to; ``simcc_y`` (N, K, H*split) likewise over rows. So for a single bright pixel (value
    1.0 after normalisation) at crop column c, row r, keypoint k decodes to crop
    ``(c + shifts[k]/split, r + shifts[k]/split)`` with score ``weights[k]``.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    W, H = input_wh
    K = num_keypoints
    shifts = np.zeros(K, np.int64) if shifts is None else np.asarray(shifts, np.int64)
    weights = np.ones(K, np.float32) if weights is None else np.asarray(weights, np.float32)

    def upsample(n_px):
        U = np.zeros((K, n_px, n_px * split), np.float32)
        for k in range(K):
            c = np.arange(n_px)
            b = split * c + shifts[k]
            ok = (b >= 0) & (b < n_px * split)
            U[k, c[ok], b[ok]] = weights[k]
        return U

    inits = [
        numpy_helper.from_array(np.array(channel, np.int64), "chan"),
        numpy_helper.from_array(upsample(W), "Ux"),
        numpy_helper.from_array(upsample(H), "Uy"),
        numpy_helper.from_array(np.array([1], np.int64), "ax1"),
        numpy_helper.from_array(np.array([2], np.int64), "ax2"),
    ]
    n = helper.make_node
    nodes = [
        n("Gather", ["input", "chan"], ["g"], axis=1),               # (N, H, W)
        n("ReduceMax", ["g"], ["px"], axes=[1], keepdims=1),          # (N, 1, W)
        n("ReduceMax", ["g"], ["py_t"], axes=[2], keepdims=1),        # (N, H, 1)
        n("Transpose", ["py_t"], ["py"], perm=[0, 2, 1]),             # (N, 1, H)
        n("Unsqueeze", ["px", "ax1"], ["px4"]),                       # (N, 1, 1, W)
        n("Unsqueeze", ["py", "ax1"], ["py4"]),
        n("MatMul", ["px4", "Ux"], ["sx4"]),                          # (N, K, 1, W*split)
        n("MatMul", ["py4", "Uy"], ["sy4"]),
        n("Squeeze", ["sx4", "ax2"], ["simcc_x"]),
        n("Squeeze", ["sy4", "ax2"], ["simcc_y"]),
    ]
    b = batch if batch is not None else "N"
    graph = helper.make_graph(
        nodes, "blob_pose",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [b, 3, H, W])],
        [helper.make_tensor_value_info("simcc_x", TensorProto.FLOAT, [b, K, W * split]),
         helper.make_tensor_value_info("simcc_y", TensorProto.FLOAT, [b, K, H * split])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="freecap-test")
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, os.fspath(path))
