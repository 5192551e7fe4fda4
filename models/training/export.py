"""Export the trained nets to the server's ONNX contract: one graph per architecture, both heads.

    python3 models/training/export.py --arch dgcnn ga [--metrics models/eval/results.json]

Contract: input `points` float32 [B,N,3] raw patch coordinates (centring, unit-ball scaling and kNN are in-graph),
outputs `normals` float32 [B,N,3] (unit) and `sharp_logit` float32 [B,N]; dynamic B and N (N >= k). The graph is
`serving_net.ServingNet`, the exact rewrite of the trained net (same weights, same function).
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
from nets import K, WIDE_K, GeoNet  # noqa: E402
from serving_net import ServingNet  # noqa: E402

MODELS_DIR = os.path.dirname(HERE)
CKPT_DIR = os.path.join(MODELS_DIR, "checkpoints")
PATCH_POINTS = 1024
VERSION = "0.2.0"
OUTPUTS = ["normals", "sharp_logit"]
TASKS = "normals,sharp"


def load_net(arch, ckpt=None):
    net = GeoNet(arch)
    step = 0
    path = ckpt or os.path.join(CKPT_DIR, f"{arch}.pt")
    if os.path.exists(path):
        st = torch.load(path, map_location="cpu", weights_only=False)
        net = GeoNet(arch, multiscale=bool(st.get("multiscale", False)))
        net.load_state_dict(st["model"])
        step = int(st["step"])
    else:
        torch.manual_seed(0)
        net = GeoNet(arch)
    net.eval()
    return net, step


def metrics_for(arch, metrics_path):
    """Validation metrics of both heads, as recorded by evaluate.py (`<arch>-normals`, `<arch>-sharp`)."""
    if metrics_path and os.path.exists(metrics_path):
        with open(metrics_path) as fh:
            res = json.load(fh)
        found = {t: res.get("models", {}).get(f"{arch}-{t}") for t in ("normals", "sharp")}
        if any(found.values()):
            out = {"eval": res.get("protocol", "")}
            for t, m in found.items():
                if m is not None:
                    out[t] = m["mean"]
            return json.dumps(out, sort_keys=True)
    return json.dumps({"status": "not evaluated"})


def set_metadata(path, meta):
    m = onnx.load(path)
    del m.metadata_props[:]
    for k, v in meta.items():
        e = m.metadata_props.add()
        e.key, e.value = k, str(v)
    onnx.save(m, path)


def export(net, arch, step, out_dir, metrics_path=None):
    path = os.path.join(out_dir, f"{arch}.onnx")
    dummy = torch.randn(2, PATCH_POINTS, 3)
    dyn = {"points": {0: "B", 1: "N"}, "normals": {0: "B", 1: "N"}, "sharp_logit": {0: "B", 1: "N"}}
    with torch.no_grad():
        torch.onnx.export(ServingNet(net), (dummy,), path, input_names=["points"], output_names=OUTPUTS,
                          dynamic_axes=dyn, opset_version=17, dynamo=False, do_constant_folding=True)
    set_metadata(path, {
        "geoattn.arch": arch, "geoattn.tasks": TASKS, "geoattn.patch_points": PATCH_POINTS, "geoattn.k": WIDE_K if net.multiscale else K,
        "geoattn.version": f"{VERSION}+step{step}", "geoattn.data": DATA_RECIPE,
        "geoattn.metrics": metrics_for(arch, metrics_path)})
    return path


def check(path):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    for B, N in ((2, 1024), (1, 3000)):
        n, logit = s.run(OUTPUTS, {"points": np.random.default_rng(0).normal(size=(B, N, 3)).astype(np.float32)})
        assert n.shape == (B, N, 3) and logit.shape == (B, N), (path, n.shape, logit.shape)
        assert np.isfinite(n).all() and np.isfinite(logit).all(), path
    return True


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--arch", nargs="+", default=["dgcnn", "ga"])
    ap.add_argument("--out-dir", default=MODELS_DIR)
    ap.add_argument("--metrics", default=os.path.join(MODELS_DIR, "eval", "results.json"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--checkpoint", nargs="*", default=[], metavar="ARCH=PATH",
                    help="weights to export for an arch (default models/checkpoints/<arch>.pt)")
    a = ap.parse_args(argv)
    a.checkpoint = dict(c.split("=", 1) for c in a.checkpoint)
    torch.set_num_threads(a.threads)
    for arch in a.arch:
        net, step = load_net(arch, a.checkpoint.get(arch))
        if a.out_dir == MODELS_DIR:  # the exact weights behind the shipped files (used by the parity test)
            torch.save({"model": net.state_dict(), "step": step, "multiscale": net.multiscale},
                       os.path.join(CKPT_DIR, f"{arch}-export.pt"))
        p = export(net, arch, step, a.out_dir, a.metrics)
        check(p)
        print(f"exported {p} (step {step})", flush=True)


if __name__ == "__main__":
    main()
