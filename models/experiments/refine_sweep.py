#!/usr/bin/env python3
"""How the served normal filter was chosen (src/geometry/refine.rs): its constants on the validation parts.

    python3 models/experiments/refine_sweep.py [--set abc-val] [--models ga dgcnn pca] [--conditions clean noisy scan] \
        [--out models/eval/refine_sweep.md]   # refine_sweep_<set>.md for another --set

For each cloud of an evaluation set (evaluate.py's sets and conditions), the release binary's unfiltered normals
(`--refine-passes 0`) are filtered here by `refined` (this file's copy of refine.rs: each normal becomes the value at
the point of a weighted least-squares fit m(u, v) = a + b u + c v of its own and its k nearest others' normals, turned
to its side, over their offsets (u, v) in its tangent plane; w_j = exp(-(1 - (n.m_j)^2) / s); p passes) at a grid of
(k, s, p), and by `principal_axis`, the same weights without the linear terms (the principal axis of sum w_j m_j m_j^T),
and scored by distance to the nearest sharp point (in h, on the clean positions): 0-1, 1-2, 2-4 and over 4 h, and all
points (the mean over the clouds, as evaluate.py's angular loss). The binary's own filtered answer is scored beside
them, to show that the copy is the served filter. `pca` is filtered here only (the server serves the classical model
as it is), to show what the filter does for a classical estimator. The constants were chosen on `abc-val`; the first
order was chosen over the principal axis on what `--set step-test --conditions clean` shows (the principal axis
flattens faces curved within a neighbourhood; src/geometry/refine.rs's cylinder test).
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
import evaluate  # noqa: E402

BANDS_H = [(0, 1), (1, 2), (2, 4), (4, np.inf)]
# (neighbours, s, passes); the first is the served setting
GRID = [(32, 0.05, 2), (32, 0.05, 1), (32, 0.05, 3), (32, 0.03, 2), (32, 0.1, 2), (24, 0.05, 2), (16, 0.05, 2)]
RIDGE = 1e-3  # refine.rs's RIDGE
MODELS = ["ga", "dgcnn", "pca"]
CONDITIONS = {k: evaluate.CORRUPTIONS[k] for k in ("clean", "noisy", "scan")}


def tangent_basis(n):
    """refine.rs's tangent_basis: two unit vectors completing each unit row of n [M,3]."""
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def refined(points, normals, k, s, passes):
    """refine.rs's filter: `passes` rounds over unit normals [M,3] of `points` [M,3], each point with its k nearest
    others; a normal keeps the side it points to."""
    dist, idx = cKDTree(points).query(points, k=k + 1)  # itself first, then its k nearest others
    inverse = np.where(dist[:, -1:] > 0, 1.0 / np.maximum(dist[:, -1:], 1e-300), 0.0)
    n = normals.astype(np.float64)
    for _ in range(passes):
        nb = n[idx]
        c = np.einsum("mi,mki->mk", n, nb)
        w = np.exp(-(1.0 - c ** 2).clip(min=0) / s)
        nb = nb * np.where(c < 0, -1.0, 1.0)[:, :, None]
        t1, t2 = tangent_basis(n)
        d = (points[idx] - points[:, None, :]) * inverse[:, :, None]
        x = np.stack([np.ones_like(w), np.einsum("mki,mi->mk", d, t1), np.einsum("mki,mi->mk", d, t2)], -1)
        gram = np.einsum("mk,mki,mkj->mij", w, x, x) + RIDGE * np.eye(3)
        a = np.linalg.solve(gram, np.einsum("mk,mki,mkj->mij", w, x, nb))[:, 0, :]
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        n = a * np.where(np.sum(a * n, 1, keepdims=True) < 0, -1.0, 1.0)
    return n


def principal_axis(points, normals, k, s, passes):
    """The same weights without the linear terms: each normal the principal axis of sum w_j m_j m_j^T."""
    _, idx = cKDTree(points).query(points, k=k + 1)
    n = normals.astype(np.float64)
    for _ in range(passes):
        nb = n[idx]
        w = np.exp(-(1.0 - np.einsum("mi,mki->mk", n, nb) ** 2).clip(min=0) / s)
        axis = np.linalg.eigh(np.einsum("mk,mki,mkj->mij", w, nb, nb))[1][:, :, 2]
        n = axis * np.where(np.sum(axis * n, 1, keepdims=True) < 0, -1.0, 1.0)
    return n


def scored_clouds(set_name, condition):
    """evaluate.py's clouds of `set_name` under `condition`, each as {mid, points (float64), truth normals, dist_h:
    each point's distance to the nearest sharp point in h, on the clean positions}."""
    clouds = []
    for mid, c in evaluate.evaluation_set(set_name, condition, data.N_CLOUD)[0]:
        corrupted = evaluate.CORRUPTIONS[condition](c, mid)
        clouds.append({"mid": mid, "points": corrupted["points"].astype(np.float64), "truth": corrupted["normals"],
                       "dist_h": evaluate.sharp_distance_h(corrupted.get("clean_points", corrupted["points"]),
                                                           corrupted["sharp"], float(c["h"]))})
    return clouds


def banded_loss(clouds, normals_of):
    """[loss per band, all] of the normals `normals_of(cloud)`: band figures pooled over the points, `all` the mean
    of each cloud's mean."""
    sums, counts, means = np.zeros(len(BANDS_H)), np.zeros(len(BANDS_H)), []
    for c in clouds:
        loss = 1.0 - np.sum(normals_of(c) * c["truth"], 1) ** 2
        for b, (lo, hi) in enumerate(BANDS_H):
            at = (c["dist_h"] >= lo) & (c["dist_h"] < hi)
            sums[b] += loss[at].sum()
            counts[b] += at.sum()
        means.append(loss.mean())
    return list(sums / np.maximum(counts, 1)) + [float(np.mean(means))]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--binary", default=os.path.join(evaluate.REPO, "target", "release", "geoattn"))
    ap.add_argument("--set", default="abc-val", choices=["abc-val", "step-test", "synth-test", "sheets-val"])
    ap.add_argument("--models", nargs="+", default=MODELS)
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", help="default models/eval/refine_sweep.md, or refine_sweep_<set>.md for another set")
    a = ap.parse_args(argv)
    a.out = a.out or os.path.join(evaluate.MODELS_DIR, "eval",
                                  "refine_sweep.md" if a.set == "abc-val" else f"refine_sweep_{a.set}.md")
    bands = " | ".join(f"{lo}-{hi} h" if np.isfinite(hi) else f"> {lo} h" for lo, hi in BANDS_H)
    command = "python3 models/experiments/refine_sweep.py" + ("" if a.set == "abc-val" else f" --set {a.set}") + (
        "" if a.conditions == list(CONDITIONS) else " --conditions " + " ".join(a.conditions)) + (
        "" if a.models == MODELS else " --models " + " ".join(a.models))
    lines = [f"# The normal filter on the served normals of `{a.set}`", "",
             f"`{command}` (its docstring says how). Angular loss 1 - (n.n_gt)^2 by "
             "distance to the nearest sharp point; `all` is evaluate.py's angular loss. k: neighbours besides the "
             "point, s: the sin^2 at which a neighbour's weight is 1/e, p: passes. The first filtered row is the "
             "served setting (src/geometry/refine.rs); `served` is the binary's own filtered answer; `order 0` is "
             "the same weights without the fit's linear terms.", ""]
    for condition in a.conditions:
        clouds = scored_clouds(a.set, condition)
        lines += [f"## {condition}", "", f"| model | filter | {bands} | all |",
                  "|---|---|" + "---|" * (len(BANDS_H) + 1)]
        for model in a.models:
            with tempfile.TemporaryDirectory() as work:
                for c in clouds:
                    c["raw"] = evaluate.predict_with_binary(a.binary, evaluate.MODELS_DIR, model, c["points"],
                                                            a.threads, work, refine_passes=0)[0]
                    if model != "pca":
                        c["served"] = evaluate.predict_with_binary(a.binary, evaluate.MODELS_DIR, model, c["points"],
                                                                   a.threads, work)[0]
            rows = [("none", lambda c: c["raw"])]
            if model != "pca":
                rows.append(("served", lambda c: c["served"]))
            grid = GRID if model != "pca" else GRID[:1]
            rows += [(f"k {k}, s {s}, p {p}", lambda c, k=k, s=s, p=p: refined(c["points"], c["raw"], k, s, p))
                     for k, s, p in grid]
            rows.append((f"order 0, k {grid[0][0]}, s {grid[0][1]}, p {grid[0][2]}",
                         lambda c: principal_axis(c["points"], c["raw"], *grid[0])))
            for label, normals_of in rows:
                figures = banded_loss(clouds, normals_of)
                lines.append(f"| {model} | {label} | " + " | ".join(f"{x:.4f}" for x in figures) + " |")
                print(condition, model, label, " ".join(f"{x:.4f}" for x in figures), flush=True)
        lines.append("")
    with open(a.out, "w") as fh:
        fh.write("\n".join(lines))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
