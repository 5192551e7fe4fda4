#!/usr/bin/env python3
"""Whether picking a face per point beats the networks' answers near sharp edges of noisy clouds.

    python3 models/experiments/face_pick.py [--models ga dgcnn] [--conditions noisy clean] \
        [--out models/eval/face_pick.md]

Near an edge the served normals of a noisy cloud (sigma = 0.5 h) lean between the two faces (noisy_gap.md). A
classical repair picks, for each point, one candidate normal among its own and its k nearest points' normals: the
one whose plane through the point the neighbourhood fits best, score_a = sum_j exp(-(c_a . (p_j - p_i))^2 /
(2 (alpha r_i)^2)) exp(-(1 - (c_a . c_j)^2) / s), r_i the distance to the k-th neighbour (k = 32, alpha = 0.2, s =
0.05). Scored here on evaluate.py's clouds of the 4 validation parts, by distance to the nearest sharp point (in h,
on the clean positions) as refine_sweep.py scores: with the exact normals as candidates (`truth`, what the repair
could reach with a perfect estimator behind it), with the served normals (the binary's answer, filter included),
and the served normals as they are. noise_floor.md has the other bound, the normal of the exact surface nearest
each noisy point.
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
import evaluate  # noqa: E402
import refine_sweep  # noqa: E402

K, ALPHA, S = 32, 0.2, 0.05


def picked(points, normals, k=K, alpha=ALPHA, s=S, chunk=2048):
    """Each point's candidate normal (its own or one of its k nearest points') whose plane through the point the
    neighbourhood fits best; signs as `normals`."""
    dist, idx = cKDTree(points).query(points, k=k + 1)
    out = np.empty_like(normals)
    for lo in range(0, len(points), chunk):
        rows = slice(lo, lo + chunk)
        nb = idx[rows]
        offsets = points[nb] - points[rows][:, None]
        cand = normals[nb]
        residual = np.einsum("cai,cji->caj", cand, offsets)
        agree = np.einsum("cai,cji->caj", cand, cand)
        tau = alpha * dist[rows, -1][:, None, None]
        score = (np.exp(-0.5 * (residual / np.maximum(tau, 1e-30)) ** 2)
                 * np.exp(-(1 - agree ** 2).clip(min=0) / s)).sum(-1)
        best = cand[np.arange(len(nb)), score.argmax(1)]
        out[rows] = best * np.where(np.sum(best * normals[rows], 1, keepdims=True) < 0, -1.0, 1.0)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default=os.path.join(evaluate.REPO, "target", "release", "geoattn"))
    ap.add_argument("--models", nargs="+", default=["ga", "dgcnn"])
    ap.add_argument("--conditions", nargs="+", default=["noisy", "clean"], choices=["noisy", "clean"])
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(evaluate.MODELS_DIR, "eval", "face_pick.md"))
    a = ap.parse_args(argv)
    bands = " | ".join(f"{lo}-{hi} h" if np.isfinite(hi) else f"> {lo} h" for lo, hi in refine_sweep.BANDS_H)
    lines = ["# Picking a face per point near sharp edges", "",
             "`python3 models/experiments/face_pick.py` (its docstring says how). Angular loss 1 - (n.n_gt)^2 by "
             "distance to the nearest sharp point; `all` is evaluate.py's angular loss.", ""]
    for condition in a.conditions:
        clouds = refine_sweep.scored_clouds("abc-val", condition)
        lines += [f"## {condition}", "", f"| normals | {bands} | all |",
                  "|---|" + "---|" * (len(refine_sweep.BANDS_H) + 1)]
        rows = [("exact, picked", lambda c: picked(c["points"], c["truth"].astype(np.float64)))]
        for model in a.models:
            with tempfile.TemporaryDirectory() as work:
                for c in clouds:
                    c[model] = evaluate.predict_with_binary(a.binary, evaluate.MODELS_DIR, model, c["points"],
                                                            a.threads, work)[0].astype(np.float64)
            rows += [(f"`{model}` served", lambda c, m=model: c[m]),
                     (f"`{model}` served, picked", lambda c, m=model: picked(c["points"], c[m]))]
        for label, normals_of in rows:
            figures = refine_sweep.banded_loss(clouds, normals_of)
            lines.append(f"| {label} | " + " | ".join(f"{x:.4f}" for x in figures) + " |")
            print(condition, label, " ".join(f"{x:.4f}" for x in figures), flush=True)
        lines.append("")
    with open(a.out, "w") as fh:
        fh.write("\n".join(lines))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
