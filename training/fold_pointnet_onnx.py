"""PointNet graph rewrites for onnxruntime (dev-only: needs onnx): the broadcast global feature folded out of the
per-point convolution, and the point axis in chunks (:func:`chunk_point_axis`, ``--chunks K``).

A two-stage PointNet concatenates each point's local feature ``a`` (B, Ca, N) with the global feature
``g`` (B, Cg, 1) copied to every point (``Expand``) and runs a 1 x 1 convolution over the (B, Ca + Cg, N)
result. Since ``W [a; g] + b = W_a a + (W_g g + b)``, the global half needs computing once per person, not
once per point:

    Conv(Concat(a, Expand(g)), W, b)  ->  Add(Conv(a, W_a), Conv(g, W_g, b))      (the Add broadcasts over N)

For the LiDAR pose model (Ca = Cg = 128 into 256 channels, 96 points) that removes a quarter of the
multiply-adds of the whole network and the (B, 256, N) concatenated copy: onnxruntime runs it some 20-30 %
faster on one thread. The answers are the same up to float32 rounding (the sum runs in another order:
about 1e-6 m on the joints, docs/lidar.md "Throughput").

    python training/fold_pointnet_onnx.py IN.onnx OUT.onnx [--chunks K]    # OUT may be IN

:func:`fold_global_features` works on any graph with that pattern (found by its structure, not by node
names) and raises ``ValueError`` when there is none; the training export
(``training/lidar_body_pose_net.py``) applies it to the models it writes.
"""

from __future__ import annotations

import sys

import numpy as np


def _static_channels(shapes: dict, name: str) -> int | None:
    dims = shapes.get(name)
    if dims is None or len(dims) != 3 or not dims[1].HasField("dim_value"):
        return None
    return int(dims[1].dim_value)


def fold_global_features(model):
    """A copy of the ``onnx.ModelProto`` ``model`` with each ``Conv(Concat(a, Expand(g)))`` folded (see above).

    Only 1 x 1, ungrouped, stride-1 convolutions whose weight (and bias) are initializers and whose
    concatenation runs over the channel axis (1) of rank-3 tensors are folded; ``Concat`` / ``Expand`` /
    ``Shape`` nodes left unused are dropped. Raises ``ValueError`` when no convolution matches.
    """
    import onnx
    from onnx import helper, numpy_helper

    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    inferred = onnx.shape_inference.infer_shapes(m)
    shapes = {v.name: v.type.tensor_type.shape.dim
              for v in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output)}
    producer = {o: n for n in g.node for o in n.output}
    inits = {i.name: i for i in g.initializer}
    new_nodes, folded = [], 0
    for n in g.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        cat = producer.get(n.input[0]) if n.op_type == "Conv" else None
        ok = (cat is not None and cat.op_type == "Concat" and len(cat.input) == 2
              and helper.get_attribute_value(next(a for a in cat.attribute if a.name == "axis")) == 1
              and n.input[1] in inits and (len(n.input) < 3 or n.input[2] in inits)
              and list(attrs.get("kernel_shape", [1])) == [1] and attrs.get("group", 1) == 1
              and all(v == 1 for v in attrs.get("strides", [1])) and all(v == 0 for v in attrs.get("pads", [0, 0])))
        if ok:
            expands = [k for k, x in enumerate(cat.input) if x in producer and producer[x].op_type == "Expand"]
            ok = len(expands) == 1
        if not ok:
            new_nodes.append(n)
            continue
        k_exp = expands[0]
        local, glob = cat.input[1 - k_exp], producer[cat.input[k_exp]].input[0]
        c_local, c_glob = _static_channels(shapes, local), _static_channels(shapes, glob)
        gdims = shapes.get(glob)
        W = numpy_helper.to_array(inits[n.input[1]])
        if (c_local is None or c_glob is None or c_local + c_glob != W.shape[1] or gdims is None
                or not gdims[2].HasField("dim_value") or gdims[2].dim_value != 1):
            new_nodes.append(n)
            continue
        w_parts = (W[:, :c_local], W[:, c_local:]) if k_exp == 1 else (W[:, c_glob:], W[:, :c_glob])
        base = n.output[0]
        wl, wg = f"{base}/fold_w_local", f"{base}/fold_w_global"
        g.initializer.extend([numpy_helper.from_array(np.ascontiguousarray(w_parts[0]), wl),
                              numpy_helper.from_array(np.ascontiguousarray(w_parts[1]), wg)])
        new_nodes.append(helper.make_node("Conv", [local, wl], [f"{base}/fold_local"], kernel_shape=[1]))
        new_nodes.append(helper.make_node("Conv", [glob, wg] + list(n.input[2:3]), [f"{base}/fold_global"],
                                          kernel_shape=[1]))
        new_nodes.append(helper.make_node("Add", [f"{base}/fold_local", f"{base}/fold_global"], [base]))
        folded += 1
    if not folded:
        raise ValueError("no Conv(Concat(a, Expand(g))) with a 1 x 1 initializer weight to fold")
    # drop what nothing reads any more (the Concat, its Expand and Shape, the unsplit weight)
    outputs = {o.name for o in g.output}
    while True:
        used = {i for x in new_nodes for i in x.input} | outputs
        keep = [x for x in new_nodes if x.op_type not in ("Concat", "Expand", "Shape") or any(o in used for o in x.output)]
        if len(keep) == len(new_nodes):
            break
        new_nodes = keep
    used = {i for x in new_nodes for i in x.input}
    del g.node[:]
    g.node.extend(new_nodes)
    kept = [i for i in g.initializer if i.name in used]
    del g.initializer[:]
    g.initializer.extend(kept)
    onnx.checker.check_model(m)
    return m


# ---------------------------------------------------------------------------- the point axis in chunks
#: ops that act on each point (or each channel) alone: run on a chunk of the points, they give its points' answers
_PER_POINT_OPS = {"Conv", "Relu", "Add", "Sub", "Mul", "Div", "BatchNormalization", "LeakyRelu", "Sigmoid", "Tanh",
                  "Clip", "Identity"}


def chunk_point_axis(model, chunks: int):
    """A copy of the ``onnx.ModelProto`` ``model`` whose per-point layers run on each person's points in ``chunks`` parts.

    The input (B, N, 3) is reshaped to (B * chunks, N / chunks, 3) before the first node; every per-point layer
    runs on that; each max over the points (``ReduceMax`` over axis 2 of a (B, C, N) tensor) is followed by a max
    over the chunks, which is the person's max exactly; a per-person tensor that feeds a per-point layer again
    (the global feature of :func:`fold_global_features`) is repeated over the chunks. The same network: each
    point's features come from the same layers, only the matrix products see N / chunks columns instead of N.
    The input's point axis becomes dynamic (``points``) and must be a multiple of ``chunks``.

    Why: onnxruntime's matrix product (MLAS) sums a 1 x 1 convolution's inputs in slices of 128 channels when
    the output has more than 64 columns (points), in one pass when it has 64 or fewer (its ``StrideK`` rule).
    At 96 points the 256 -> 256 layer took two passes; in chunks of 48 it takes one, which is faster, and a
    person's answer is then the same at every point count up to 64 per chunk, so a person with fewer points
    than the model's ``num_points`` can run on its distinct points alone
    (:class:`freecap_core.lidar_pose.LidarPoseEstimator`). The answers move from the unchunked graph's by
    float32 rounding only (the one-pass sum). Raises ``ValueError`` for a graph whose points reach anything
    but per-point layers and maxima over the points.
    """
    import onnx
    from onnx import helper, numpy_helper

    S = int(chunks)
    if S < 1:
        raise ValueError(f"chunks: expected >= 1, got {chunks}")
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    dims = g.input[0].type.tensor_type.shape.dim if len(g.input) == 1 else []
    if len(dims) != 3 or dims[2].dim_value != 3:
        raise ValueError("expected one input (B, N, 3)")
    inferred = onnx.shape_inference.infer_shapes(m)
    shapes = {v.name: v.type.tensor_type.shape.dim
              for v in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output)}
    consts = {i.name for i in g.initializer} | {o for n in g.node if n.op_type == "Constant" for o in n.output}
    src = g.input[0].name
    nodes = []

    def shape_const(name, values):
        g.initializer.append(numpy_helper.from_array(np.asarray(values, np.int64), name))
        return name

    def channels(name):
        d = shapes.get(name)
        if d is None or len(d) < 2 or not d[1].HasField("dim_value"):
            raise ValueError(f"{name!r}: no static channel count")
        return int(d[1].dim_value), len(d)

    # (B, N, 3) -> (B, S, N / S, 3) -> (B * S, N / S * 3) -> (B * S, N / S, 3)
    chunked = f"{src}/chunks"
    nodes.append(helper.make_node("Reshape", [src, shape_const(f"{chunked}/shape4", [0, S, -1, 3])], [f"{chunked}/4"]))
    nodes.append(helper.make_node("Flatten", [f"{chunked}/4"], [f"{chunked}/2"], axis=2))
    nodes.append(helper.make_node("Reshape", [f"{chunked}/2", shape_const(f"{chunked}/shape3", [0, -1, 3])], [chunked]))
    per_point = {src}  # tensors of shape (B * S, ...): one row per chunk
    repeated = {}  # a per-person tensor -> its copy repeated over the chunks

    def over_chunks(name):
        if name not in repeated:
            c, rank = channels(name)
            tail = [1] * (rank - 2)
            r = repeated[name] = f"{name}/per_chunk"
            nodes.append(helper.make_node("Reshape", [name, shape_const(f"{r}/s1", [-1, 1, c] + tail)], [f"{r}/1"]))
            nodes.append(helper.make_node("Expand", [f"{r}/1", shape_const(f"{r}/s2", [1, S, 1] + tail)], [f"{r}/2"]))
            nodes.append(helper.make_node("Reshape", [f"{r}/2", shape_const(f"{r}/s3", [-1, c] + tail)], [r]))
        return repeated[name]

    for n in g.node:
        if not any(i in per_point for i in n.input):
            nodes.append(n)
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        node = onnx.NodeProto()
        node.CopyFrom(n)
        for k, i in enumerate(node.input):
            if i == src:
                node.input[k] = chunked
            elif i and i not in per_point and i not in consts:
                node.input[k] = over_chunks(i)
        name = n.name or n.output[0]
        if n.op_type == "ReduceMax" and list(attrs.get("axes", [])) == [2] and len(shapes.get(n.input[0], [])) == 3:
            c, _ = channels(n.input[0])
            out = n.output[0]
            node.output[0] = f"{out}/chunk_max"
            nodes.append(node)
            tail = [1] if int(attrs.get("keepdims", 1)) else []
            nodes.append(helper.make_node("Reshape", [node.output[0], shape_const(f"{out}/s", [-1, S, c] + tail)],
                                          [f"{out}/chunks"]))
            nodes.append(helper.make_node("ReduceMax", [f"{out}/chunks"], [out], axes=[1], keepdims=0))
            continue
        if n.op_type == "Transpose":
            if list(attrs.get("perm", [])) != [0, 2, 1]:
                raise ValueError(f"Transpose {name!r}: perm {attrs.get('perm')} moves the batch axis")
        elif n.op_type not in _PER_POINT_OPS:
            raise ValueError(f"node {name!r} ({n.op_type}) takes the points but is neither a per-point layer nor a "
                             "max over the points")
        elif n.op_type == "Conv" and (list(attrs.get("kernel_shape", [1])) != [1] or attrs.get("group", 1) != 1):
            raise ValueError(f"Conv {name!r}: not a 1 x 1 ungrouped convolution, it mixes points")
        nodes.append(node)
        per_point.update(node.output)
    if any(o.name in per_point for o in g.output):
        raise ValueError("an output is per point; only maxima over the points may reach the outputs")
    del g.node[:]
    g.node.extend(nodes)
    d = g.input[0].type.tensor_type.shape.dim[1]
    d.ClearField("dim_value")
    d.dim_param = "points"
    onnx.checker.check_model(m)
    return m


def main(argv=None) -> int:
    import onnx

    args = list(sys.argv[1:] if argv is None else argv)
    chunks = None
    if "--chunks" in args:
        k = args.index("--chunks")
        chunks = int(args[k + 1])
        del args[k:k + 2]
    if len(args) != 2:
        print(__doc__.split("\n\n")[-2].strip(), file=sys.stderr)
        return 2
    model = onnx.load(args[0])
    try:
        model = fold_global_features(model)
    except ValueError:
        if chunks is None:
            raise
        print("nothing to fold (already folded?)", file=sys.stderr)
    if chunks is not None:
        model = chunk_point_axis(model, chunks)
    onnx.save(model, args[1])
    print(f"wrote {args[1]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
