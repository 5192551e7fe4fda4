"""FLOPs per patch of an ONNX network, counted from the graph.

Dense FLOPs = 2 x multiply-accumulates of every MatMul, Gemm and Conv, with the operand shapes of a real
run at B=1, N=patch_points: every such node's inputs are exposed as extra graph outputs and one patch is
run through ONNX Runtime, so the shapes are exact even where static shape inference leaves a dimension
unknown (data-dependent Reshape targets). Elementwise and reduction work (activations, softmax, TopK,
normalisation) is reported separately as the element count of those nodes' outputs, 1 FLOP per element:
a rough lower bound, not included in the dense figure.
"""

from __future__ import annotations

import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent

DENSE = ("MatMul", "Gemm", "Conv", "FusedMatMul")
ELEMENTWISE = (
    "Add", "Sub", "Mul", "Div", "Relu", "LeakyRelu", "Sigmoid", "Tanh", "Exp", "Log", "Sqrt", "Pow", "Softmax",
    "LogSoftmax", "ReduceSum", "ReduceMean", "ReduceMax", "ReduceL2", "BatchNormalization", "Clip", "Neg",
    "Abs", "Max", "Min", "Erf", "TopK", "LayerNormalization", "InstanceNormalization", "Where",
)


def matmul_flops(a: tuple, b: tuple) -> int:
    """numpy-style matmul with broadcasting; 1-D operands promoted as numpy does."""
    a, b = list(a), list(b)
    if len(a) == 1:
        a = [1] + a
    if len(b) == 1:
        b = b + [1]
    m, k = a[-2], a[-1]
    k2, n = b[-2], b[-1]
    if k != k2:
        raise ValueError(f"matmul inner dims differ: {a} x {b}")
    batch = np.broadcast_shapes(tuple(a[:-2]), tuple(b[:-2])) if (len(a) > 2 or len(b) > 2) else ()
    return 2 * int(np.prod(batch, dtype=np.int64)) * m * k * n


def count(path: str, patch_points: int) -> dict:
    import onnx
    import onnxruntime as ort

    model = onnx.load(path)
    graph = model.graph
    inits = {i.name for i in graph.initializer}
    init_shapes = {i.name: tuple(i.dims) for i in graph.initializer}
    const_shapes = {}
    for n in graph.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.name == "value":
                    const_shapes[n.output[0]] = tuple(a.t.dims)
    wanted = []
    for n in graph.node:
        if n.op_type in DENSE:
            wanted += [x for x in n.input[:3] if x and x not in inits and x not in const_shapes]
        elif n.op_type in ELEMENTWISE:
            wanted.append(n.output[0])
    existing = {o.name for o in graph.output}
    for name in dict.fromkeys(wanted):
        if name not in existing:
            vi = onnx.ValueInfoProto()
            vi.name = name
            graph.output.append(vi)
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # keep the nodes as exported
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1, patch_points, 3)).astype(np.float32)
    names = [o.name for o in sess.get_outputs()]
    sys.path.insert(0, str(REPO / "models" / "training"))
    from export import feeds  # the graphs' inputs: points, and the xyz kNN where a graph takes it

    values = sess.run(names, feeds(sess, x))
    shapes = {n: tuple(v.shape) for n, v in zip(names, values)}
    shapes.update(init_shapes)
    shapes.update(const_shapes)

    dense = 0
    by_op = defaultdict(int)
    for n in graph.node:
        if n.op_type in ("MatMul", "FusedMatMul"):
            f = matmul_flops(shapes[n.input[0]], shapes[n.input[1]])
        elif n.op_type == "Gemm":
            a, b = shapes[n.input[0]], shapes[n.input[1]]
            ta = next((at.i for at in n.attribute if at.name == "transA"), 0)
            tb = next((at.i for at in n.attribute if at.name == "transB"), 0)
            m, k = (a[1], a[0]) if ta else (a[0], a[1])
            n_ = b[0] if tb else b[1]
            f = 2 * m * k * n_
        elif n.op_type == "Conv":
            w = shapes[n.input[1]]  # [Cout, Cin/groups, k...]
            out_name = n.output[0]
            # Output spatial size: from the input with the usual formula is fiddly; ask for it instead.
            out = shapes.get(out_name)
            if out is None:
                raise ValueError(f"Conv output {out_name} shape unknown")
            f = 2 * int(np.prod(out, dtype=np.int64)) * int(np.prod(w[1:], dtype=np.int64))
        else:
            continue
        dense += f
        by_op[n.op_type] += f
    elementwise = sum(int(np.prod(shapes[n.output[0]], dtype=np.int64)) for n in graph.node if n.op_type in ELEMENTWISE and n.output[0] in shapes)
    params = sum(int(np.prod(i.dims, dtype=np.int64)) for i in graph.initializer)
    return {
        "file": path,
        "patch_points": patch_points,
        "dense_flops": int(dense),
        "dense_by_op": {k: int(v) for k, v in by_op.items()},
        "elementwise_flops_lower_bound": int(elementwise),
        "parameters": int(params),
        "nodes": len(graph.node),
    }


def cpu_peak(cores: int, ghz: float, fma_units: int = 2, lanes: int = 16) -> float:
    """FP32 peak in FLOP/s: cores x GHz x FMA units x SIMD lanes (AVX-512: 16 fp32) x 2 (multiply + add)."""
    return cores * ghz * 1e9 * fma_units * lanes * 2


def human(f: float) -> str:
    for unit, div in (("T", 1e12), ("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(f) >= div:
            return f"{f / div:.2f} {unit}"
    return f"{f:.0f} "


if __name__ == "__main__":
    import sys

    for p in sys.argv[1:]:
        r = count(p, 1024)
        print(p, human(r["dense_flops"]) + "FLOP dense", human(r["elementwise_flops_lower_bound"]) + "FLOP elementwise", r["dense_by_op"], f"{r['parameters']} params", math.nan)
