"""Fold a PointNet's broadcast global feature out of its per-point convolution (an exact rewrite, dev-only: needs onnx).

A two-stage PointNet concatenates each point's local feature ``a`` (B, Ca, N) with the global feature
``g`` (B, Cg, 1) copied to every point (``Expand``) and runs a 1 x 1 convolution over the (B, Ca + Cg, N)
result. Since ``W [a; g] + b = W_a a + (W_g g + b)``, the global half needs computing once per person, not
once per point:

    Conv(Concat(a, Expand(g)), W, b)  ->  Add(Conv(a, W_a), Conv(g, W_g, b))      (the Add broadcasts over N)

For the LiDAR pose model (Ca = Cg = 128 into 256 channels, 96 points) that removes a quarter of the
multiply-adds of the whole network and the (B, 256, N) concatenated copy: onnxruntime runs it some 20-30 %
faster on one thread. The answers are the same up to float32 rounding (the sum runs in another order:
about 1e-6 m on the joints, docs/lidar.md "Throughput").

    python training/fold_pointnet_onnx.py IN.onnx OUT.onnx     # OUT may be IN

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


def main(argv=None) -> int:
    import onnx

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print(__doc__.split("\n\n")[-2].strip(), file=sys.stderr)
        return 2
    onnx.save(fold_global_features(onnx.load(args[0])), args[1])
    print(f"wrote {args[1]}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
