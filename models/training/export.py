"""Export the trained nets to the server's ONNX contract: one graph per architecture, both heads.

    python3 models/training/export.py --arch dgcnn ga [--metrics models/eval/results.json]

Contract (`geoattn.features = local-pca-v1`): the server computes each patch's xyz kNN (`geoattn.k` columns,
nearest first, itself first; `neighbours_of` below) and from it the net's input features, and hands in
`features` float32 [B,N,F] and `pca_normals` float32 [B,N,3|6] (`serving_net.serving_inputs`, the reference of
src/geometry/patch_features.rs: F = 20, or 37 for the multi-scale nets, whose pca_normals are n16 then n64, or 43
with the centroid offsets too), and
for DGCNN `neighbours` int64 [B,N,16], the first columns of that kNN. Outputs `normals` float32 [B,N,3] (unit) and
`sharp_logit` float32 [B,N]; dynamic B and N (N >= geoattn.k). The graph is `serving_net.ServingNet`, the exact
rewrite of the trained net (same weights, same function). Older contracts, which the server also reads:
`--contract neighbours` (`points` float32 [B,N,3] raw coordinates and `neighbours` [B,N,geoattn.k]: the features
in-graph) and `--contract in-graph` (`points` alone, the xyz kNN a sorted TopK inside the graph).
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
from data import DATA_RECIPE, trained_on  # noqa: E402
from nets import IN_FEATS, IN_FEATS_OFFSETS, K, WIDE_K, GeoNet, from_state, weights_file  # noqa: E402
from serving_net import FeaturesInput, ServingNet, serving_inputs  # noqa: E402

MODELS_DIR = os.path.dirname(HERE)
CKPT_DIR = os.path.join(MODELS_DIR, "checkpoints")
PATCH_POINTS = 1024  # the training patches (train.py --P), and the traced example's size
# The server's patches (geoattn.patch_points): more context than the training patches' raises every validation
# figure but one-view scans' sharp balanced accuracy (models/experiments/patch_sweep.py, models/eval/patch_sweep.md).
SERVED_PATCH_POINTS = 2048
VERSION = "0.2.0"
MULTISCALE_VERSION = "0.3.0"  # multi-scale inputs, fine-tuned from a 0.2.0 net (train.py --init-from)
OFFSETS_VERSION = "0.4.0"  # the centroid offsets too, fine-tuned from a 0.3.0 net
SHARP_CONTEXT_VERSION = "0.5.0"  # a 0.3.0 net whose sharp head reads its neighbours' features (GA takes `neighbours`)
OUTPUTS = ["normals", "sharp_logit"]
TASKS = "normals,sharp"
FEATURES = "local-pca-v1"
CONTRACTS = ("features", "neighbours", "in-graph")


def load_net(arch, ckpt=None):
    net = GeoNet(arch)
    step = 0
    path = ckpt or os.path.join(CKPT_DIR, f"{arch}.pt")
    if ckpt and not os.path.exists(ckpt):  # a named file that is not there must not export random weights
        raise FileNotFoundError(ckpt)
    if os.path.exists(path):
        st = torch.load(path, map_location="cpu", weights_only=False)
        net = from_state(st, arch)
        net.load_state_dict(st["model"])
        step = int(st["step"])
        net.finetune = trained_on(st)  # the data of a fine-tune run (train.py --name), None for the base run
        net.run = os.path.splitext(os.path.basename(path))[0]  # train.py's run name (its checkpoint's stem)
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


def set_patch_points(path, patch_points):
    """Set geoattn.patch_points, the patches the server cuts for the graph, in the ONNX file `path`; the graph and
    the other metadata stay as they are."""
    meta = {e.key: e.value for e in onnx.load(path, load_external_data=False).metadata_props}
    meta["geoattn.patch_points"] = patch_points
    set_metadata(path, meta)


def neighbours_of(points, k=WIDE_K):
    """points [B,N,3] -> int64 [B,N,min(k, N)]: each point's nearest points of its patch, nearest first, itself
    first (the `neighbours` input; a point's duplicate may precede it, which changes no feature)."""
    from scipy.spatial import cKDTree
    points = np.asarray(points, dtype=np.float32)
    k = min(k, points.shape[1])
    return np.stack([cKDTree(p).query(p, k)[1].reshape(len(p), k) for p in points]).astype(np.int64)


def feeds(session, points):
    """What an onnxruntime `session` of an exported graph takes for these raw patches, whichever its contract."""
    points = np.asarray(points, dtype=np.float32)
    names = {i.name: i for i in session.get_inputs()}
    if "features" not in names:
        out = {"points": points}
        if "neighbours" in names:
            out["neighbours"] = neighbours_of(points, names["neighbours"].shape[2])
        return out
    width = names["features"].shape[2]
    multiscale, offsets = width > IN_FEATS, width == IN_FEATS_OFFSETS
    wide = neighbours_of(points, WIDE_K if multiscale else K)
    with torch.no_grad():
        feat, normals = serving_inputs(torch.from_numpy(points), torch.from_numpy(wide), multiscale, offsets)
    out = {"features": feat.numpy(), "pca_normals": normals.numpy()}
    if "neighbours" in names:
        out["neighbours"] = np.ascontiguousarray(wide[..., :names["neighbours"].shape[2]])
    return out


def version(net, step):
    """geoattn.version: the graph's shape, then the run and step its weights come from."""
    if not net.multiscale:
        return f"{VERSION}+step{step}"
    shape = SHARP_CONTEXT_VERSION if net.sharp_context else OFFSETS_VERSION if net.offsets else MULTISCALE_VERSION
    return f"{shape}+{getattr(net, 'run', 'finetune')}-step{step}"


def export(net, arch, step, out_dir, metrics_path=None, contract="features", patch_points=SERVED_PATCH_POINTS):
    path = os.path.join(out_dir, f"{arch}.onnx")
    serving = ServingNet(net)
    dummy = torch.randn(2, PATCH_POINTS, 3)
    wide = torch.from_numpy(neighbours_of(dummy.numpy(), serving.neighbours_k))
    batch = {0: "B", 1: "N"}
    dyn = {"normals": batch, "sharp_logit": batch}
    meta = {}
    if contract == "features":
        graph = FeaturesInput(serving)
        with torch.no_grad():
            feat, normals = serving_inputs(dummy, wide, net.multiscale, net.offsets)
        args, names = (feat, normals), ["features", "pca_normals"]
        if graph.takes_neighbours:
            args, names = args + (wide[..., :net.k].contiguous(),), names + ["neighbours"]
        meta["geoattn.features"] = FEATURES
    elif contract == "neighbours":
        graph, args, names = serving, (dummy, wide), ["points", "neighbours"]
    else:
        graph, args, names = serving, (dummy,), ["points"]
    dyn.update({name: batch for name in names})
    with torch.no_grad():
        torch.onnx.export(graph, args, path, input_names=names, output_names=OUTPUTS,
                          dynamic_axes=dyn, opset_version=17, dynamo=False, do_constant_folding=True)
    set_metadata(path, {
        "geoattn.arch": arch, "geoattn.tasks": TASKS, "geoattn.patch_points": patch_points, "geoattn.k": WIDE_K if net.multiscale else K,
        "geoattn.version": version(net, step),
        "geoattn.data": DATA_RECIPE + (f"; fine-tune {net.finetune}" if getattr(net, "finetune", None) else ""),
        "geoattn.metrics": metrics_for(arch, metrics_path), **meta})
    return path


def check(path):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    for B, N in ((2, 1024), (1, 3000)):
        n, logit = s.run(OUTPUTS, feeds(s, np.random.default_rng(0).normal(size=(B, N, 3))))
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
    ap.add_argument("--contract", choices=CONTRACTS, default="features",
                    help="the graph's inputs (module docstring); the server reads all three")
    ap.add_argument("--patch-points", type=int, default=SERVED_PATCH_POINTS,
                    help="the patches the server cuts for the graph (geoattn.patch_points)")
    ap.add_argument("--metadata-only", action="store_true",
                    help="set --patch-points in the existing <out-dir>/<arch>.onnx files, their graphs untouched")
    a = ap.parse_args(argv)
    a.checkpoint = dict(c.split("=", 1) for c in a.checkpoint)
    if a.metadata_only:
        for arch in a.arch:
            p = os.path.join(a.out_dir, f"{arch}.onnx")
            set_patch_points(p, a.patch_points)
            print(f"{p}: geoattn.patch_points {a.patch_points}", flush=True)
        return
    torch.set_num_threads(a.threads)
    for arch in a.arch:
        net, step = load_net(arch, a.checkpoint.get(arch))
        if a.out_dir == MODELS_DIR:  # the exact weights behind the shipped files (used by the parity test)
            torch.save(weights_file(net, step), os.path.join(CKPT_DIR, f"{arch}-export.pt"))
        p = export(net, arch, step, a.out_dir, a.metrics, a.contract, a.patch_points)
        check(p)
        print(f"exported {p} (step {step})", flush=True)


if __name__ == "__main__":
    main()
