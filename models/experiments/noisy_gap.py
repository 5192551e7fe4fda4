#!/usr/bin/env python3
"""Where the served networks' error on noisy clouds lies, and what serving them differently does to it.

    python3 models/experiments/noisy_gap.py [--threads 1] [--out models/eval/noisy_gap.md]

On evaluate.py's clean and noisy (sigma = 0.5 h) validation clouds, every prediction through the release binary:

1. **Near-sharp normals, by kind of error.** For each sharp point, the true normals within 2.5 h of its clean position
   are the faces it could belong to. A normal more than 18 degrees (1 - (n.m)^2 > 0.1) from every one of them lies
   between faces; one within 18 degrees of one of them but with a loss over 0.3 against its own is on the wrong face.
   Between two faces is where 1 - (n.n')^2 puts an estimator that cannot tell which face a point came from (for an
   even chance, the bisector is its minimum), so that share measures the nets' uncertainty, not a defect of the loss.
2. **GA and DGCNN together**: the principal direction of the sum of their n n^T, and the mean of their sharp
   probabilities against 0.5 (twice the work of one).
3. **GA again on denoised points**: the cloud's points moved along GA's served normals towards their neighbours'
   tangent planes (PASSES passes of a bilateral height filter over the NEIGHBOURS nearest, counting only neighbours
   whose normal is within AGREE_DEG of the point's and weighting them by exp(-(d / 2h)^2)), then predicted again.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np
from scipy.spatial import cKDTree

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.join(os.path.dirname(HERE), "training")
sys.path.insert(0, TRAINING)
import data  # noqa: E402
from evaluate import (CORRUPTIONS, MODELS_DIR, REPO, mean_dict, normal_metrics, predict_with_binary,  # noqa: E402
                      sharp_metrics)

FACES_WITHIN_H = 2.5  # the true normals within this distance of a sharp point are the faces it may belong to
BETWEEN_SIN2 = 0.1  # 1 - (n.m)^2 above this (18 degrees) from every face normal nearby: between faces
WRONG_FACE_LOSS = 0.3  # a loss above this against the point's own normal, while near another face's: the wrong face
PASSES, NEIGHBOURS, AGREE_DEG = 2, 16, 37.0


def unit(n):
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def error_kinds(normals, clean_points, true_normals, sharp, h):
    """(share between faces, share on the wrong face) of the sharp points' `normals` (section 1 of the docstring)."""
    normals, at = unit(normals), np.flatnonzero(sharp)
    faces = cKDTree(clean_points).query_ball_point(clean_points[at], FACES_WITHIN_H * h)
    nearest_face = np.array([(1 - (true_normals[f] @ normals[i]) ** 2).min() for i, f in zip(at, faces)])
    own = 1 - (normals[at] * true_normals[at]).sum(1) ** 2
    between = nearest_face > BETWEEN_SIN2
    wrong = ~between & (own > WRONG_FACE_LOSS)
    return float(between.mean()), float(wrong.mean())


def tensor_mean(*normals):
    """The principal direction of the sum of n n^T over the given unit normals, per point (sign-blind)."""
    t = sum(np.einsum("ni,nj->nij", u, u) for u in map(unit, normals))
    return np.linalg.eigh(t)[1][:, :, 2]


def move_along_normals(points, normals, h, passes=PASSES, k=NEIGHBOURS, agree_deg=AGREE_DEG):
    """`points` moved along their `normals` towards the weighted mean height of their agreeing neighbours."""
    p, n = points.astype(np.float64).copy(), unit(normals.astype(np.float64))
    cos_min = np.cos(np.radians(agree_deg))
    for _ in range(passes):
        d, idx = cKDTree(p).query(p, k=k)
        agree = np.abs(np.einsum("nkj,nj->nk", n[idx], n)) >= cos_min
        w = np.exp(-(d / (2 * h)) ** 2) * agree
        height = np.einsum("nkj,nj->nk", p[idx] - p[:, None], n)
        p += n * ((w * height).sum(1) / np.maximum(w.sum(1), 1e-30))[:, None]
    return p.astype(np.float32)


def scores(normals, sharp_probability, c):
    sharp = c["sharp"].astype(bool)
    m = normal_metrics(normals, c["normals"], sharp)
    s = sharp_metrics(sharp_probability > 0.5, sharp)
    return {"ang_loss": m["ang_loss"], "ang_loss_sharp": m["ang_loss_sharp"],
            "balanced_accuracy": s["balanced_accuracy"], "iou": s["iou"]}


def evaluate_cloud(c, binary, models_dir, threads, workdir):
    """{method: scores} and {net: (between, wrong face)} of one corrupted cloud."""
    h = float(c["h"])
    clean_points = c.get("clean_points", c["points"])
    served = {net: predict_with_binary(binary, models_dir, net, c["points"], threads, workdir)[:2]
              for net in ("ga", "dgcnn")}
    moved = move_along_normals(c["points"], served["ga"][0], h)
    again = predict_with_binary(binary, models_dir, "ga", moved, threads, workdir)[:2]
    both = (tensor_mean(served["ga"][0], served["dgcnn"][0]), 0.5 * (served["ga"][1] + served["dgcnn"][1]))
    methods = {"ga": served["ga"], "dgcnn": served["dgcnn"], "ga + dgcnn": both, "ga on denoised points": again}
    kinds = {net: error_kinds(n, clean_points, c["normals"], c["sharp"].astype(bool), h)
             for net, (n, _) in served.items()}
    return {m: scores(n, s, c) for m, (n, s) in methods.items()}, kinds


def markdown(results, kinds, threads):
    lines = ["# Where the noisy error lies, and serving the networks differently", "",
             f"`python3 models/experiments/noisy_gap.py --threads {threads}`, on evaluate.py's clean and noisy "
             "(σ = 0.5 h) clouds of the 4 validation parts, every prediction by `target/release/geoattn predict` "
             "with the shipped files (normal filter included). Mean over the parts; the script's docstring defines "
             "each row.", "",
             "## Near-sharp normals on the noisy clouds, by kind of error", "",
             "| net | near-sharp angular loss | between faces (> 18° from every true normal within 2.5 h) "
             "| on the wrong face |", "|---|---|---|---|"]
    for net, (between, wrong) in kinds.items():
        lines.append(f"| `{net}` | {results['noisy'][net]['ang_loss_sharp']:.3f} | {between:.1%} | {wrong:.1%} |")
    lines += ["", "## Serving them differently", "",
              "| condition | served as | angular loss | near-sharp angular loss | sharp balanced accuracy | sharp IoU |",
              "|---|---|---|---|---|---|"]
    for condition, by_method in results.items():
        for method, r in by_method.items():
            lines.append(f"| {condition} | {method} | {r['ang_loss']:.4f} | {r['ang_loss_sharp']:.3f} | "
                         f"{r['balanced_accuracy']:.4f} | {r['iou']:.3f} |")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default=os.path.join(REPO, "target", "release", "geoattn"))
    ap.add_argument("--models-dir", default=MODELS_DIR)
    ap.add_argument("--threads", type=int, default=1, help="the binary's --threads")
    ap.add_argument("--out", default=os.path.join(MODELS_DIR, "eval", "noisy_gap.md"))
    a = ap.parse_args()
    results, kinds = {}, {}
    for condition in ("clean", "noisy"):
        per_cloud, per_kinds = [], []
        for mid in data.VAL_IDS:
            c = CORRUPTIONS[condition](data.load_cloud(mid), mid)
            with tempfile.TemporaryDirectory() as w:
                r, k = evaluate_cloud(c, a.binary, a.models_dir, a.threads, w)
            per_cloud.append(r)
            per_kinds.append(k)
            print(condition, mid, {m: round(v["ang_loss"], 4) for m, v in r.items()}, flush=True)
        results[condition] = {m: mean_dict([r[m] for r in per_cloud]) for m in per_cloud[0]}
        if condition == "noisy":
            kinds = {net: tuple(np.mean([k[net] for k in per_kinds], 0)) for net in per_kinds[0]}
    with open(a.out, "w") as fh:
        fh.write(markdown(results, kinds, a.threads))
    print(a.out)


if __name__ == "__main__":
    main()
