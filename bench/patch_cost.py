#!/usr/bin/env python3
"""CPU time of one 1024-point patch through ONNX files, float32 and int8 variants.

    python3 bench/patch_cost.py [FILES...] [--int8] [--out bench/results/patch_cost.md]

Each file runs one real ABC patch (validation model 00000830, 1024 nearest neighbours of a fixed seed) with one
intra-op thread; the figure is the minimum process CPU time of 8 runs after a warm-up (CPU time, so that other load
on the machine counts less than in wall time). `--int8` also times, for every file, ONNX Runtime's dynamic int8
quantisation of the MatMuls that have weights, and a static QDQ quantisation of the same MatMuls calibrated on 16
training patches (kNN and attention scores, TopK and everything else stay float32). `--openvino` also times the
file through the OpenVINO runtime (`pip install openvino`; CPU plugin, one thread, f32 and bf16 inference
precision: on a CPU with AMX, bf16 runs the MatMuls on its tiles). `--profile` adds, per file, ONNX Runtime's own
per-operator times of the same patch (session profiling, one thread, 8 runs after a warm-up; profiling adds its
own overhead, so the total exceeds the CPU time above).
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


def _cpu_ms_to(queue, path: str, x: np.ndarray) -> None:
    queue.put(cpu_ms(path, x))


def cpu_ms_in_child(path: str, x: np.ndarray) -> float | None:
    """`cpu_ms` in a child process: a quantised graph can make ONNX Runtime abort (a failed C++ assertion in a
    graph optimiser), which is then reported as None instead of ending this script."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    child = ctx.Process(target=_cpu_ms_to, args=(queue, path, x))
    child.start()
    child.join()
    return queue.get() if child.exitcode == 0 and not queue.empty() else None


def openvino_ms(path: str, x: np.ndarray, precision: str) -> float:
    import openvino as ov

    config = {"INFERENCE_NUM_THREADS": 1, "NUM_STREAMS": 1, "INFERENCE_PRECISION_HINT": precision}
    request = ov.Core().compile_model(path, "CPU", config).create_infer_request()
    import onnxruntime as ort

    inputs = feeds(ort.InferenceSession(path, providers=["CPUExecutionProvider"]), x)  # what the graph takes
    request.infer(inputs)
    times = []
    for _ in range(8):
        t = time.process_time()
        request.infer(inputs)
        times.append(time.process_time() - t)
    return min(times) * 1e3


def operator_ms(path: str, x: np.ndarray, runs: int = 8) -> list[tuple[str, float]]:
    """ONNX Runtime's kernel time per operator type and run, largest first (the warm-up run left out)."""
    import json
    import onnxruntime as ort
    from collections import Counter

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    with tempfile.TemporaryDirectory() as work:
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(work, "profile")
        s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        inputs = feeds(s, x)
        for _ in range(runs + 1):
            s.run(None, inputs)
        with open(s.end_profiling()) as fh:
            events = [e for e in json.load(fh) if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    seen, per_type = set(), Counter()
    for e in sorted(events, key=lambda e: e["ts"]):
        if e["name"] not in seen:  # a node's first run is the warm-up
            seen.add(e["name"])
            continue
        per_type[e["args"]["op_name"]] += e["dur"]
    return [(op, us / runs / 1e3) for op, us in per_type.most_common()]


def quantised(path: str, work: str) -> dict[str, str | None]:
    """Int8 variants of `path` -> {variant: file, or None where ONNX Runtime's quantiser could not make it}."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    stem = os.path.join(work, os.path.basename(path)[:-5])
    pre = stem + "-pre.onnx"
    quant_pre_process(path, pre)
    m = onnx.load(pre)
    weights = {i.name for i in m.graph.initializer}
    nodes = [n.name for n in m.graph.node if n.op_type in ("MatMul", "Gemm") and any(i in weights for i in n.input)]
    quantize_dynamic(pre, stem + "-int8-dynamic.onnx", weight_type=QuantType.QInt8, nodes_to_quantize=nodes)
    # Static calibration runs ONNX Runtime on an augmented graph, which can abort the process (a failed C++
    # assertion): it runs in a child, and a crash there is reported, not fatal.
    import multiprocessing

    child = multiprocessing.get_context("spawn").Process(target=quantise_static, args=(pre, stem + "-int8-qdq.onnx", nodes))
    child.start()
    child.join()
    qdq = stem + "-int8-qdq.onnx" if child.exitcode == 0 else None
    if qdq is None:
        print(f"{path}: static QDQ quantisation failed (exit code {child.exitcode})", file=sys.stderr)
    return {"int8 dynamic": stem + "-int8-dynamic.onnx", "int8 QDQ": qdq}


def quantise_static(pre: str, out: str, nodes: list[str]) -> None:
    """Static QDQ int8 of `nodes`, calibrated on 16 training patches."""
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    session = ort.InferenceSession(pre, providers=["CPUExecutionProvider"])
    clouds = [data.load_cloud(mid) for mid in data.TRAIN_IDS[:4]]
    X, _, _ = data.PatchSampler(clouds, P=1024, seed=1).sample(16)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter([feeds(session, X[i:i + 1]) for i in range(len(X))])

        def get_next(self):
            return next(self.it, None)

    quantize_static(pre, out, Reader(), quant_format=QuantFormat.QDQ, nodes_to_quantize=nodes,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="*", default=[os.path.join(REPO, "models", f) for f in ("ga.onnx", "dgcnn.onnx")])
    ap.add_argument("--int8", action="store_true")
    ap.add_argument("--openvino", action="store_true")
    ap.add_argument("--profile", action="store_true")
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
                    ms = cpu_ms_in_child(q, x) if q else None
                    cell = f"{ms:.1f}" if ms is not None else ("ONNX Runtime aborted running it" if q else "the quantiser aborted")
                    rows.append(f"| `{os.path.relpath(f, REPO)}` | {name} | {cell} |")
            if a.openvino:
                for precision in ("f32", "bf16"):
                    rows.append(f"| `{os.path.relpath(f, REPO)}` | OpenVINO {precision} | {openvino_ms(f, x, precision):.1f} |")
            print(rows[-1], flush=True)
    flags = "".join(f" --{flag}" for flag in ("int8", "openvino", "profile") if getattr(a, flag))
    text = f"`python3 bench/patch_cost.py {' '.join(os.path.relpath(f, REPO) for f in a.files)}{flags}`\n\n" + "\n".join(rows) + "\n"
    if a.profile:
        for f in a.files:
            ops = operator_ms(f, x)
            total = sum(ms for _, ms in ops)
            text += (f"\nONNX Runtime's per-operator kernel time, `{os.path.relpath(f, REPO)}` ({total:.1f} ms per run under profiling):\n\n"
                     "| operator | ms per run | share |\n|---|---:|---:|\n")
            text += "".join(f"| {op} | {ms:.2f} | {100 * ms / total:.0f}% |\n" for op, ms in ops if ms >= 0.01 * total)
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
