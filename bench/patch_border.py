#!/usr/bin/env python3
"""Per-point normal error against the distance to the patch seed: where inside a patch the networks err.

    python3 bench/patch_border.py [--model models/ga.onnx] [--patches 12] [--out bench/results/patch_border.md]

For each validation ABC model (~32k points, models/training/data.py), `--patches` random seeds each give the patch
of their 1024 nearest neighbours (the shape the networks were trained on); the network predicts the patch, and each
point's angular loss 1 - (n.n_gt)^2 is binned by its distance to the seed over the patch radius.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "models", "training"))
import data  # noqa: E402
from export import feeds  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=os.path.join(REPO, "models", "ga.onnx"))
    ap.add_argument("--patches", type=int, default=12, help="random patches per validation model")
    ap.add_argument("--out", default=os.path.join(REPO, "bench", "results", "patch_border.md"))
    a = ap.parse_args()
    import onnxruntime as ort
    from scipy.spatial import cKDTree

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    session = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    edges = np.linspace(0, 1, 11)
    losses = [[] for _ in range(10)]
    for mid in data.VAL_IDS:
        c = data.load_cloud(mid)
        pts, gt = c["points"], c["normals"]
        tree = cKDTree(pts)
        for _ in range(a.patches):
            d, idx = tree.query(pts[rng.integers(len(pts))], 1024)
            normals = session.run(["normals"], feeds(session, pts[idx][None]))[0][0]
            loss = 1 - (normals * gt[idx]).sum(-1) ** 2
            ring = np.minimum((d / d.max() * 10).astype(int), 9)
            for k in range(10):
                losses[k] += list(loss[ring == k])
    rows = ["| distance to the seed / patch radius | points | angular loss |", "|---|---:|---:|"]
    for k in range(10):
        rows.append(f"| {edges[k]:.1f}–{edges[k + 1]:.1f} | {len(losses[k])} | {np.mean(losses[k]):.4f} |")
    text = (f"`python3 bench/patch_border.py --model {os.path.relpath(a.model, REPO)} --patches {a.patches}`: "
            f"{a.patches} random 1024-point kNN patches on each of {', '.join(data.VAL_IDS)}.\n\n" + "\n".join(rows) + "\n")
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
