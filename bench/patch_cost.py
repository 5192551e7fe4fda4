#!/usr/bin/env python3
"""CPU time of one 1024-point patch through ONNX files, float32 and int8 variants.

    python3 bench/patch_cost.py [FILES...] [--int8] [--out bench/results/patch_cost.md]

Each file runs one real ABC patch (validation model 00000830, 1024 nearest neighbours of a fixed seed) with one
intra-op thread; the figure is the minimum process CPU time of 8 runs after a warm-up (CPU time, so that other load
on the machine counts less than in wall time). `--int8` also times, for every file, ONNX Runtime's dynamic int8
quantisation of the MatMuls that have weights, and a static QDQ quantisation of the same MatMuls calibrated on 16
training patches (kNN and attention scores, TopK and everything else stay float32).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "models", "training"))
import data  # noqa: E402
from export import feeds  # noqa: E402


def cpu_ms(path: str, x: np.ndarray) -> float:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    inputs = feeds(s, x)
    s.run(None, inputs)
    times = []
    for _ in range(8):
        t = time.process_time()
        s.run(None, inputs)
        times.append(time.process_time() - t)
    return min(times) * 1e3


def quantised(path: str, work: str) -> dict[str, str]:
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_dynamic, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    stem = os.path.join(work, os.path.basename(path)[:-5])
    pre = stem + "-pre.onnx"
    quant_pre_process(path, pre)
    m = onnx.load(pre)
    weights = {i.name for i in m.graph.initializer}
    nodes = [n.name for n in m.graph.node if n.op_type in ("MatMul", "Gemm") and any(i in weights for i in n.input)]
    quantize_dynamic(pre, stem + "-int8-dynamic.onnx", weight_type=QuantType.QInt8, nodes_to_quantize=nodes)
    import onnxruntime as ort
    session = ort.InferenceSession(pre, providers=["CPUExecutionProvider"])
    clouds = [data.load_cloud(mid) for mid in data.TRAIN_IDS[:4]]
    X, _, _ = data.PatchSampler(clouds, P=1024, seed=1).sample(16)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter([feeds(session, X[i:i + 1]) for i in range(len(X))])

        def get_next(self):
            return next(self.it, None)

    quantize_static(pre, stem + "-int8-qdq.onnx", Reader(), quant_format=QuantFormat.QDQ, nodes_to_quantize=nodes,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True)
    return {"int8 dynamic": stem + "-int8-dynamic.onnx", "int8 QDQ": stem + "-int8-qdq.onnx"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="*", default=[os.path.join(REPO, "models", f) for f in ("ga.onnx", "dgcnn.onnx")])
    ap.add_argument("--int8", action="store_true")
    ap.add_argument("--out", default=os.path.join(REPO, "bench", "results", "patch_cost.md"))
    a = ap.parse_args()
    from scipy.spatial import cKDTree

    c = data.load_cloud(data.VAL_IDS[0])
    pts = c["points"]
    _, idx = cKDTree(pts).query(pts[0], 1024)
    x = pts[idx][None].astype(np.float32)
    rows = ["| file | variant | CPU ms per patch |", "|---|---|---:|"]
    with tempfile.TemporaryDirectory() as work:
        for f in a.files:
            rows.append(f"| `{os.path.relpath(f, REPO)}` | float32 | {cpu_ms(f, x):.1f} |")
            if a.int8:
                for name, q in quantised(f, work).items():
                    rows.append(f"| `{os.path.relpath(f, REPO)}` | {name} | {cpu_ms(q, x):.1f} |")
            print(rows[-1], flush=True)
    text = f"`python3 bench/patch_cost.py {' '.join(os.path.relpath(f, REPO) for f in a.files)}{' --int8' if a.int8 else ''}`\n\n" + "\n".join(rows) + "\n"
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
