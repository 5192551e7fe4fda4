"""Export the trained nets to the server's ONNX contract (one file per head).

    python3 models/training/export.py --arch dgcnn ga [--metrics models/eval/results.json]

Contract: input `points` float32 [B,N,3] raw patch coordinates (centring, unit-ball scaling and kNN are in-graph),
output `normals` float32 [B,N,3] (unit) or `sharp_logit` float32 [B,N]; dynamic B and N (N >= k).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import onnx
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from data import DATA_RECIPE  # noqa: E402
from nets import K, GeoNet, SingleHead  # noqa: E402

MODELS_DIR = os.path.dirname(HERE)
CKPT_DIR = os.path.join(MODELS_DIR, "checkpoints")
PATCH_POINTS = 1024
VERSION = "0.1.0"
OUT_NAME = {"normals": "normals", "sharp": "sharp_logit"}


def load_net(arch, ckpt=None):
    net = GeoNet(arch)
    step = 0
    path = ckpt or os.path.join(CKPT_DIR, f"{arch}.pt")
    if os.path.exists(path):
        st = torch.load(path, map_location="cpu", weights_only=False)
        net.load_state_dict(st["model"])
        step = int(st["step"])
    else:
        torch.manual_seed(0)
        net = GeoNet(arch)
    net.eval()
    return net, step


def metrics_for(arch, task, metrics_path):
    if metrics_path and os.path.exists(metrics_path):
        with open(metrics_path) as fh:
            res = json.load(fh)
        m = res.get("models", {}).get(f"{arch}-{task}")
        if m is not None:
            return json.dumps({"eval": res.get("protocol", ""), **m["mean"]}, sort_keys=True)
    return json.dumps({"status": "not evaluated"})


def set_metadata(path, meta):
    m = onnx.load(path)
    del m.metadata_props[:]
    for k, v in meta.items():
        e = m.metadata_props.add()
        e.key, e.value = k, str(v)
    onnx.save(m, path)


def export_one(net, arch, task, step, out_dir, metrics_path=None):
    path = os.path.join(out_dir, f"{arch}-{task}.onnx")
    out = OUT_NAME[task]
    dummy = torch.randn(2, PATCH_POINTS, 3)
    dyn = {"points": {0: "B", 1: "N"}, out: {0: "B", 1: "N"}}
    with torch.no_grad():
        torch.onnx.export(SingleHead(net, task), (dummy,), path, input_names=["points"], output_names=[out],
                          dynamic_axes=dyn, opset_version=17, dynamo=False, do_constant_folding=True)
    set_metadata(path, {
        "geoattn.arch": arch, "geoattn.task": task, "geoattn.patch_points": PATCH_POINTS, "geoattn.k": K,
        "geoattn.version": f"{VERSION}+step{step}", "geoattn.data": DATA_RECIPE,
        "geoattn.metrics": metrics_for(arch, task, metrics_path)})
    return path


def check(path):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    for B, N in ((2, 1024), (1, 3000)):
        y = s.run(None, {"points": np.random.default_rng(0).normal(size=(B, N, 3)).astype(np.float32)})[0]
        assert y.shape[:2] == (B, N) and np.isfinite(y).all(), (path, y.shape)
    return True


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", nargs="+", default=["dgcnn", "ga"])
    ap.add_argument("--out-dir", default=MODELS_DIR)
    ap.add_argument("--metrics", default=os.path.join(MODELS_DIR, "eval", "results.json"))
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    for arch in a.arch:
        net, step = load_net(arch)
        if a.out_dir == MODELS_DIR:  # the exact weights behind the shipped files (used by the parity test)
            torch.save({"model": net.state_dict(), "step": step}, os.path.join(CKPT_DIR, f"{arch}-export.pt"))
        for task in ("normals", "sharp"):
            p = export_one(net, arch, task, step, a.out_dir, a.metrics)
            check(p)
            print(f"exported {p} (step {step})", flush=True)


if __name__ == "__main__":
    main()
