"""ONNX reading and writing of MLP controllers (the ``onnx`` package; graphs are parsed
and validated, never executed).

Supported: Gemm, MatMul followed by Add, Relu, LeakyRelu, Tanh, Sigmoid, Identity,
Flatten/Reshape/Squeeze/Unsqueeze of a vector (including MATLAB-style [1, 1, 1, n]
inputs), and constant Sub/Div/Mul/Add on the input (normalisation) or the output
(scaling). Anything else raises an error naming the op and the node.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["read_onnx", "write_onnx"]

_ACT = {"Relu": "relu", "Tanh": "tanh", "Sigmoid": "sigmoid", "LeakyRelu": "leaky_relu", "Identity": None}
_SHAPE = {"Flatten", "Reshape", "Squeeze", "Unsqueeze", "Identity", "Dropout"}


def read_onnx(cls, path):
    """An MLPController (``cls``) from an ONNX file of a feed-forward network (Gemm/MatMul + Add,
    activations, the normalisation and scaling ``write_onnx`` writes); ValueError naming an
    unsupported op."""
    # onnx deferred: a heavy package (protobuf) that only reading and writing files needs
    import onnx
    from onnx import numpy_helper

    path = os.fspath(path)
    try:
        model = onnx.load(path)
    except Exception as exc:  # onnx raises several types for broken files
        raise ValueError(f"{path}: not a readable ONNX model ({exc})") from exc
    g = model.graph
    consts = {t.name: numpy_helper.to_array(t).astype(np.float64) for t in g.initializer}
    for node in g.node:
        if node.op_type == "Constant":
            for a in node.attribute:
                if a.name == "value":
                    consts[node.output[0]] = numpy_helper.to_array(a.t).astype(np.float64)
    inputs = [i for i in g.input if i.name not in consts]
    if len(inputs) != 1:
        raise ValueError(f"{path}: expected one network input, found {[i.name for i in inputs]}")
    dims = [d.dim_value for d in inputs[0].type.tensor_type.shape.dim]
    sized = [d for d in dims if d > 1]
    if len(sized) != 1:
        raise ValueError(f"{path}: input shape {dims} is not a vector (batch or [1, 1, 1, n] shapes are fine)")
    n_in = sized[0]
    meta = {p.key: p.value for p in model.metadata_props}

    # Walk the chain: the state is "before the first layer" (input affine) or after layers.
    cur = inputs[0].name
    in_shift, in_scale = np.zeros(n_in), np.ones(n_in)  # z = (x - shift) * scale  (input normalisation)
    out_mul, out_add = None, None
    ws, acts, slope = [], [], 0.01
    for node in g.node:
        op = node.op_type
        if op == "Constant":
            continue
        data_in = [i for i in node.input if i and i not in consts]
        if cur not in node.input:
            raise ValueError(f"{path}: node {node.name or op!r} ({op}) does not continue the single chain; "
                             "only sequential networks are supported")
        const_in = [consts[i] for i in node.input if i in consts]
        if op in _SHAPE:
            pass
        elif op in ("Gemm", "MatMul") and out_mul is not None:
            raise ValueError(f"{path}: node {node.name!r}: scaling between layers is not supported")
        elif op == "Gemm":
            attrs = {a.name: (a.i if a.type == 2 else a.f) for a in node.attribute}
            W = const_in[0]
            if attrs.get("transA", 0):
                raise ValueError(f"{path}: node {node.name!r}: Gemm with transA is not supported")
            W = W if attrs.get("transB", 0) else W.T  # stored as (out, in)
            W = W * attrs.get("alpha", 1.0)
            b = const_in[1].reshape(-1) * attrs.get("beta", 1.0) if len(const_in) > 1 else np.zeros(W.shape[0])
            _close_layer(ws, acts)
            ws.append([W, b])
        elif op == "MatMul":
            if len(const_in) != 1 or len(data_in) != 1:
                raise ValueError(f"{path}: node {node.name!r}: MatMul needs one constant matrix")
            _close_layer(ws, acts)
            W = const_in[0].T if node.input[1] in consts else const_in[0]
            ws.append([W, np.zeros(W.shape[0])])
        elif op in ("Add", "Sub", "Mul", "Div"):
            if len(const_in) != 1:
                raise ValueError(f"{path}: node {node.name!r}: {op} of two data tensors is not supported")
            c = const_in[0].reshape(-1)
            if op == "Sub" and node.input[0] in consts:
                raise ValueError(f"{path}: node {node.name!r}: constant minus data is not supported")
            if op == "Div" and node.input[0] in consts:
                raise ValueError(f"{path}: node {node.name!r}: constant divided by data is not supported")
            if not ws:  # input normalisation
                if op == "Add":
                    in_shift = in_shift - c / in_scale
                elif op == "Sub":
                    in_shift = in_shift + c / in_scale
                elif op == "Mul":
                    in_scale = in_scale * c
                else:
                    in_scale = in_scale / c
            elif len(ws) > len(acts) and op == "Add" and ws[-1] is not None:
                ws[-1][1] = ws[-1][1] + c  # the bias of a MatMul (or an extra bias)
            elif len(ws) == len(acts) or len(ws) > len(acts):  # output scaling after the last layer
                m = ws[-1][0].shape[0]
                _close_layer(ws, acts)
                mul = np.ones(m) if out_mul is None else out_mul
                add = np.zeros(m) if out_add is None else out_add
                if op == "Add":
                    add = add + c
                elif op == "Sub":
                    add = add - c
                elif op == "Mul":
                    mul, add = mul * c, add * c
                else:
                    mul, add = mul / c, add / c
                out_mul, out_add = mul, add
        elif op in _ACT:
            if not ws or len(ws) != len(acts) + 1:
                raise ValueError(f"{path}: node {node.name!r}: activation {op} does not follow an affine layer")
            if op == "LeakyRelu":
                slope = next((a.f for a in node.attribute if a.name == "alpha"), 0.01)
            acts.append(_ACT[op] or "identity")
        else:
            raise ValueError(f"{path}: unsupported ONNX op '{op}' in node {node.name!r}; supported: Gemm, MatMul, "
                             "Add, Sub, Mul, Div (constants), Relu, LeakyRelu, Tanh, Sigmoid, Flatten, Reshape, "
                             "Identity")
        cur = node.output[0]
    if out_mul is not None and len(ws) > len(acts):
        _close_layer(ws, acts)
    _close_layer(ws, acts)
    if not ws:
        raise ValueError(f"{path}: no affine layer found")
    periodic = tuple(int(v) for v in meta.get("rovercore.periodic_inputs", "").split(",") if v != "")
    n_raw = int(meta.get("rovercore.n_inputs", n_in - len(periodic)))
    if n_raw + len(periodic) != n_in:
        raise ValueError(f"{path}: metadata says {n_raw} inputs with {len(periodic)} periodic, but the graph "
                         f"takes {n_in} features")
    extra = {"in_mean": in_shift, "in_std": 1.0 / in_scale}  # on the (embedded) features
    net_in = n_raw
    if "rovercore.u_lo" in meta:
        extra["u_lo"] = [float(v) for v in meta["rovercore.u_lo"].split(",")]
        extra["u_hi"] = [float(v) for v in meta["rovercore.u_hi"].split(",")]
    return cls([(np.asarray(W, np.float32), np.asarray(b, np.float32)) for W, b in ws], tuple(acts), net_in,
               periodic, out_scale=out_mul, out_offset=out_add, leaky_slope=slope,
               name=os.path.basename(path), **extra)


def _close_layer(ws, acts):
    """A layer with no activation node gets the identity."""
    if len(ws) > len(acts):
        acts.append("identity")


def write_onnx(ctrl, path) -> str:
    """Export the network: normalisation (Sub, Div), Gemm + activation layers, output scaling.

    The sin/cos embedding and the input/actuator clips are recorded as metadata (ONNX
    verifiers then see the network on the embedded features, as it is trained).
    """
    # onnx deferred: a heavy package (protobuf) that only reading and writing files needs
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    path = os.fspath(path)
    nf = ctrl.n_features
    init, nodes = [], []

    def const(name, arr):
        init.append(numpy_helper.from_array(np.asarray(arr, np.float32), name))
        return name

    cur = "input"
    nodes.append(helper.make_node("Sub", [cur, const("in_mean", ctrl.in_mean)], ["z_sub"]))
    nodes.append(helper.make_node("Div", ["z_sub", const("in_std", ctrl.in_std)], ["z0"]))
    cur = "z0"
    ops = {"relu": "Relu", "tanh": "Tanh", "sigmoid": "Sigmoid", "leaky_relu": "LeakyRelu"}
    for k, ((W, b), a) in enumerate(zip(ctrl.weights, ctrl.activations)):
        nodes.append(helper.make_node("Gemm", [cur, const(f"W{k}", W), const(f"b{k}", b)], [f"h{k}"], transB=1))
        cur = f"h{k}"
        if a != "identity":
            kw = {"alpha": float(ctrl.leaky_slope)} if a == "leaky_relu" else {}
            nodes.append(helper.make_node(ops[a], [cur], [f"a{k}"], **kw))
            cur = f"a{k}"
    nodes.append(helper.make_node("Mul", [cur, const("out_scale", ctrl.out_scale)], ["y_mul"]))
    nodes.append(helper.make_node("Add", ["y_mul", const("out_offset", ctrl.out_offset)], ["output"]))
    graph = helper.make_graph(nodes, ctrl.name, [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, nf])],
                              [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, ctrl.m])], init)
    model = helper.make_model(graph, producer_name="rovercore")
    meta = {"rovercore.n_inputs": str(ctrl.n_inputs),
            "rovercore.periodic_inputs": ",".join(map(str, ctrl.periodic_inputs)),
            "rovercore.u_lo": ",".join(str(float(v)) for v in np.asarray(ctrl.u_lo)),
            "rovercore.u_hi": ",".join(str(float(v)) for v in np.asarray(ctrl.u_hi))}
    onnx.helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    tmp = path + ".tmp"
    onnx.save(model, tmp)
    os.replace(tmp, path)
    return path
