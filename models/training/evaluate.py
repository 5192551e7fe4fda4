"""Whole-cloud evaluation of the shipped ONNX models and the classical baseline on the validation ABC models.

    python3 models/training/evaluate.py [--threads 2] [--models-dir models] [--out models/eval]

Each validation model is sampled to ~32k points (data.py recipe), tiled into covering patches (seeds drawn among
not-yet-covered points until every point is in >= 1 patch; each patch = P nearest neighbours of its seed), predicted
with onnxruntime, and merged per point: normals sign-aligned to the first prediction of that point, then averaged
with weights exp(-d^2/sigma^2), d = distance to the patch seed, sigma = half the patch radius; sharp probabilities
averaged with the same weights. Baseline on the same clouds: PCA normals (k=16 on the whole cloud) and surface
variation thresholded at the value maximising balanced accuracy on the 12 training models (pooled).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import data  # noqa: E402

MODELS_DIR = os.path.dirname(HERE)
PROTOCOL = "abc-val4-whole32k-knntiles-v1"


# ------------------------------------------------------------------------------------ baseline
def pca_cloud(points, k=16):
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx].astype(np.float64)
    d = nb - nb.mean(1, keepdims=True)
    C = np.einsum("nki,nkj->nij", d, d) / k
    w, V = np.linalg.eigh(C)
    return V[:, :, 0], w[:, 0] / np.maximum(w.sum(1), 1e-30)


def best_threshold(scores, labels):
    qs = np.unique(np.quantile(scores, np.linspace(0.5, 0.999, 400)))
    best = (-1, None)
    for t in qs:
        ba = balanced_accuracy(scores > t, labels)
        if ba > best[0]:
            best = (ba, float(t))
    return best[1], best[0]


# ------------------------------------------------------------------------------------ metrics
def balanced_accuracy(pred, gt):
    gt = gt.astype(bool)
    tpr = (pred & gt).sum() / max(gt.sum(), 1)
    tnr = (~pred & ~gt).sum() / max((~gt).sum(), 1)
    return float(0.5 * (tpr + tnr))


def normal_metrics(n, gt, sharp):
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    dot = np.abs((n * gt).sum(1)).clip(0, 1)
    ang = 1 - dot ** 2
    deg = np.degrees(np.arccos(dot))
    aligned = gt * np.sign((n * gt).sum(1))[:, None]
    out = {"ang_loss": float(ang.mean()), "mean_angle_deg": float(deg.mean()), "pct_lt10": float((deg < 10).mean() * 100),
           "rmse": float(np.sqrt(((n - aligned) ** 2).sum(1).mean()))}
    if sharp.any():
        out.update({"ang_loss_sharp": float(ang[sharp].mean()), "mean_angle_deg_sharp": float(deg[sharp].mean()),
                    "pct_lt10_sharp": float((deg[sharp] < 10).mean() * 100)})
    return out


def sharp_metrics(pred, gt):
    gt = gt.astype(bool)
    inter, union = (pred & gt).sum(), (pred | gt).sum()
    return {"balanced_accuracy": balanced_accuracy(pred, gt), "iou": float(inter / max(union, 1)),
            "tpr": float((pred & gt).sum() / max(gt.sum(), 1)), "tnr": float((~pred & ~gt).sum() / max((~gt).sum(), 1))}


def mean_dict(ds):
    keys = sorted(set().union(*ds))
    return {k: float(np.mean([d[k] for d in ds if k in d])) for k in keys}


# ------------------------------------------------------------------------------------ tiling
def covering_tiles(points, P, seed=0):
    tree = cKDTree(points)
    rng = np.random.default_rng(seed)
    covered = np.zeros(len(points), bool)
    tiles = []
    while not covered.all():
        s = rng.choice(np.flatnonzero(~covered))
        idx = data.knn_patch(tree, points, s, P)
        covered[idx] = True
        tiles.append((s, idx))
    return tiles


def predict_cloud(session, points, tiles, task, batch=8):
    n_pts = len(points)
    acc = np.zeros((n_pts, 3)) if task == "normals" else np.zeros(n_pts)
    ref = np.zeros((n_pts, 3))
    has_ref = np.zeros(n_pts, bool)
    wsum = np.zeros(n_pts)
    for b in range(0, len(tiles), batch):
        chunk = tiles[b:b + batch]
        X = np.stack([points[idx] for _, idx in chunk]).astype(np.float32)
        Y = session.run(None, {"points": X})[0]
        for (s, idx), y in zip(chunk, Y):
            d2 = ((points[idx] - points[s]) ** 2).sum(1)
            sigma2 = (0.5 * np.sqrt(d2.max())) ** 2 + 1e-30
            w = np.exp(-d2 / sigma2)
            if task == "normals":
                new = ~has_ref[idx]
                ref[idx[new]] = y[new]
                has_ref[idx[new]] = True
                sgn = np.sign((y * ref[idx]).sum(1))
                sgn[sgn == 0] = 1
                acc[idx] += (w * sgn)[:, None] * y
            else:
                acc[idx] += w / (1 + np.exp(-y.astype(np.float64)))
            wsum[idx] += w
    if task == "normals":
        return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-30)
    return acc / wsum


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--models-dir", default=MODELS_DIR)
    ap.add_argument("--archs", nargs="+", default=["dgcnn", "ga"])
    ap.add_argument("--out", default=os.path.join(MODELS_DIR, "eval"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--P", type=int, default=1024)
    ap.add_argument("--embed", action="store_true", help="write geoattn.metrics into the evaluated ONNX files")
    ap.add_argument("--set", default="abc-val", choices=["abc-val", "synth-test", "fandisk"],
                    help="abc-val: the 4 validation ABC models (results.*); synth-test: the synthetic test shapes")
    a = ap.parse_args(argv)
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1

    t0 = time.time()
    # surface-variation threshold from the training models only
    sv_tr, lab_tr = [], []
    for mid in data.TRAIN_IDS:
        c = data.load_cloud(mid)
        sv_tr.append(pca_cloud(c["points"])[1]); lab_tr.append(c["sharp"])
    thr, ba_tr = best_threshold(np.concatenate(sv_tr), np.concatenate(lab_tr))
    print(f"surface-variation threshold {thr:.5g} (train balanced acc {ba_tr:.4f})", flush=True)

    if a.set == "abc-val":
        eval_clouds = [(mid, data.load_cloud(mid)) for mid in data.VAL_IDS]
        stem, protocol = "results", PROTOCOL
    elif a.set == "fandisk":  # PCPNet fandisk100k: ground-truth normals only (no sharp labels)
        d = os.path.join(data.SHARED_DATA, "pcpnet")
        pts = np.loadtxt(f"{d}/fandisk100k.xyz", dtype=np.float32)
        nrm = np.loadtxt(f"{d}/fandisk100k.normals", dtype=np.float32)
        eval_clouds = [("fandisk100k", {"points": pts, "normals": nrm, "sharp": np.zeros(len(pts), bool)})]
        stem, protocol = "results_fandisk", "pcpnet-fandisk100k-knntiles-v1"
    else:
        import synth
        eval_clouds = [(f"synth{i}", c) for i, c in enumerate(synth.load_split("test"))]
        stem, protocol = "results_synth-test", "synth-test10-whole16k-knntiles-v1"
    res = {"protocol": protocol, "val_ids": [m for m, _ in eval_clouds], "data": data.DATA_RECIPE, "P": a.P,
           "sv_threshold": thr, "sv_threshold_train_balacc": ba_tr, "models": {}}
    per = {}
    sessions = {}
    for arch in a.archs:
        for task in ("normals", "sharp"):
            p = os.path.join(a.models_dir, f"{arch}-{task}.onnx")
            if os.path.exists(p) and not (a.set == "fandisk" and task == "sharp"):
                sessions[f"{arch}-{task}"] = ort.InferenceSession(p, so, providers=["CPUExecutionProvider"])
    for mid, c in eval_clouds:
        pts, gt_n, gt_s = c["points"], c["normals"], c["sharp"].astype(bool)
        n_pca, sv = pca_cloud(pts)
        per.setdefault("pca-normals", {})[mid] = normal_metrics(n_pca, gt_n, gt_s)
        if gt_s.any():
            per.setdefault("sv-sharp", {})[mid] = sharp_metrics(sv > thr, gt_s)
        tiles = covering_tiles(pts, a.P, seed=0)
        res.setdefault("tiles", {})[mid] = len(tiles)
        for name, sess in sessions.items():
            task = name.split("-")[1]
            t1 = time.time()
            y = predict_cloud(sess, pts, tiles, task)
            m = normal_metrics(y, gt_n, gt_s) if task == "normals" else sharp_metrics(y > 0.5, gt_s)
            m["seconds"] = time.time() - t1
            per.setdefault(name, {})[mid] = m
        print(f"{mid}: {len(pts)} pts, {len(tiles)} tiles, sharp {gt_s.mean()*100:.1f}%  " + "  ".join(
            f"{k}: {v[mid].get('ang_loss', v[mid].get('balanced_accuracy')):.4f}" for k, v in per.items()), flush=True)
    for name, d in per.items():
        res["models"][name] = {"per_model": d, "mean": mean_dict(list(d.values()))}
    res["wall_s"] = time.time() - t0
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, f"{stem}.json"), "w") as fh:
        json.dump(res, fh, indent=1, sort_keys=True)
    with open(os.path.join(a.out, f"{stem}.md"), "w") as fh:
        fh.write(markdown(res))
    print(markdown(res))
    if a.embed and a.set == "abc-val":
        from export import metrics_for, set_metadata
        import onnx
        for name in sessions:
            arch, task = name.split("-")
            p = os.path.join(a.models_dir, f"{name}.onnx")
            meta = {e.key: e.value for e in onnx.load(p).metadata_props}
            meta["geoattn.metrics"] = metrics_for(arch, task, os.path.join(a.out, "results.json"))
            set_metadata(p, meta)
            print(f"embedded metrics into {p}")


def markdown(res):
    L = [f"Protocol `{res['protocol']}`, clouds {', '.join(res['val_ids'])}, P={res['P']}, "
         f"surface-variation threshold {res['sv_threshold']:.4g} (chosen on training models).", "",
         "### Normals (mean over the evaluated clouds)", "",
         "| method | ang. loss | mean angle ° | % < 10° | ang. loss sharp | mean angle sharp ° | % < 10° sharp | RMSE |",
         "|---|---|---|---|---|---|---|---|"]
    for name, r in res["models"].items():
        if name.endswith("normals"):
            m = r["mean"]
            L.append(f"| {name} | {m['ang_loss']:.4f} | {m['mean_angle_deg']:.2f} | {m['pct_lt10']:.1f} | "
                     f"{m.get('ang_loss_sharp', float('nan')):.4f} | {m.get('mean_angle_deg_sharp', float('nan')):.2f} | "
                     f"{m.get('pct_lt10_sharp', float('nan')):.1f} | {m['rmse']:.4f} |")
    L += ["", "### Sharp features (mean over the evaluated clouds)", "",
          "| method | balanced acc. | IoU | TPR | TNR |", "|---|---|---|---|---|"]
    for name, r in res["models"].items():
        if name.endswith("sharp"):
            m = r["mean"]
            L.append(f"| {name} | {m['balanced_accuracy']:.4f} | {m['iou']:.4f} | {m['tpr']:.4f} | {m['tnr']:.4f} |")
    L += ["", "### Per model", "", "| method | model | ang. loss | ang. loss sharp | mean angle ° | bal. acc. | IoU |",
          "|---|---|---|---|---|---|---|"]
    for name, r in res["models"].items():
        for mid, m in r["per_model"].items():
            if "ang_loss" in m:
                L.append(f"| {name} | {mid} | {m['ang_loss']:.4f} | {m.get('ang_loss_sharp', float('nan')):.4f} | "
                         f"{m['mean_angle_deg']:.2f} | | |")
            else:
                L.append(f"| {name} | {mid} | | | | {m['balanced_accuracy']:.4f} | {m['iou']:.4f} |")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
