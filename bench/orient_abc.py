#!/usr/bin/env python3
"""Normal orientation on the 16 real ABC models: agreement with the outward CAD normals.

For every model in ../shared/data/abc: sample the evenly spaced ~32k-point cloud of the training
pipeline (models/training/data.py, same seed), run `geoattn predict --orient consistent` with each
requested model (pca and the learned ones), and score the oriented normals against the CAD normals:

- outward:        fraction of points whose normal points the same way as the CAD normal;
- per component:  the same, allowing one global flip per connected component of the 10-NN graph;
- where defined:  outward agreement among the points whose unoriented normal is within 45° of the CAD normal
                  (a normal that is off by more than that — on plates thinner than the sampling distance, say —
                  has no meaningful sign to get right or wrong; the share of such points is reported too);
- off coincident shells: the same, leaving out also the points of coincident CAD shells with opposite normals
                  (the contact faces of an assembly's touching bodies), where no orientation can agree with both.

With --open3d, Open3D's orient_normals_consistent_tangent_plane(k=10) runs on the same PCA normals
(estimate_normals, KNN 16) for comparison, timed on the same machine.

    python3 bench/orient_abc.py --models pca,ga [--open3d] [--out bench/results/orient_abc.md]
    python3 bench/orient_abc.py --models '' --open3d --json bench/results/orient_open3d.json   # slow: ~1 min a cloud
    python3 bench/orient_abc.py --models pca,ga --include bench/results/orient_open3d.json --out ...
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "models", "training"))
import data  # noqa: E402  (the training pipeline's sampler and labels)


def nearest(points: np.ndarray, k: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Distances to and indices of each point's k nearest others (one query for both scores below)."""
    dist, idx = cKDTree(points).query(points, k=k + 1)
    return dist[:, 1:], idx[:, 1:]


def components(idx: np.ndarray) -> np.ndarray:
    """Connected components of the kNN graph given by `idx` (from `nearest`)."""
    n, k = idx.shape
    rows = np.repeat(np.arange(n), k)
    graph = coo_matrix((np.ones(n * k), (rows, idx.ravel())), shape=(n, n))
    return connected_components(graph, directed=False)[1]


DEFINED_COS = np.cos(np.radians(45.0))


def coincident_opposite(points: np.ndarray, truth: np.ndarray, h: float, dist: np.ndarray, nb: np.ndarray) -> np.ndarray:
    """Which points have a neighbour (from `nearest`, within 1.5 h) whose CAD normal is opposite (cos < −0.9)
    although it lies on the same tangent plane (|n·d| < h/4): coincident shells with opposite normals, as in
    assemblies whose parts touch. No orientation can agree with both shells, so at most about half of those
    points can score."""
    opposite = np.einsum("nd,nkd->nk", truth, truth[nb]) < -0.9
    on_plane = np.abs(np.einsum("nd,nkd->nk", truth, points[nb] - points[:, None])) < 0.25 * h
    return (opposite & on_plane & (dist < 1.5 * h)).any(1)


def defined_scores(normals: np.ndarray, truth: np.ndarray, shells: np.ndarray) -> tuple[float, float, float]:
    """(outward where defined, share of points where defined, outward where defined and off coincident shells)."""
    cos = (normals * truth).sum(1)
    defined = np.abs(cos) >= DEFINED_COS
    return float((cos[defined] > 0).mean()), float(defined.mean()), float((cos[defined & ~shells] > 0).mean())


def score(normals: np.ndarray, truth: np.ndarray, comp: np.ndarray, shells: np.ndarray) -> tuple[float, ...]:
    """(outward, per component, outward where defined, share of points where defined, outward where defined
    and off coincident shells)."""
    agree = (normals * truth).sum(1) > 0
    per_comp = 0
    for c in np.unique(comp):
        m = comp == c
        a = int(agree[m].sum())
        per_comp += max(a, int(m.sum()) - a)
    return (float(agree.mean()), per_comp / len(agree), *defined_scores(normals, truth, shells))


def run_geoattn(binary: str, models_dir: str, cloud: np.ndarray, model: str, work: str) -> tuple[np.ndarray, float]:
    src, dst = os.path.join(work, "in.npy"), os.path.join(work, "out.npy")
    np.save(src, cloud.astype(np.float32))
    t = time.perf_counter()
    subprocess.run(
        [binary, "predict", src, "-o", dst, "--model", model, "--orient", "consistent", "--models-dir", models_dir],
        check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    wall = time.perf_counter() - t
    out = np.load(dst)
    return out[:, 3:6], wall


def run_open3d(cloud: np.ndarray) -> tuple[np.ndarray, float]:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.astype(np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=16))
    t = time.perf_counter()
    pcd.orient_normals_consistent_tangent_plane(10)
    wall = time.perf_counter() - t
    return np.asarray(pcd.normals), wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default="pca", help="comma-separated geoattn models (pca, dgcnn, ga)")
    ap.add_argument("--open3d", action="store_true", help="also run Open3D's tangent-plane propagation")
    ap.add_argument("--binary", default=os.path.join(REPO, "target", "release", "geoattn"))
    ap.add_argument("--models-dir", default=os.path.join(REPO, "models"))
    ap.add_argument("--ids", default="", help="comma-separated ABC ids (default: all 16)")
    ap.add_argument("--out", default="", help="write the markdown table here as well")
    ap.add_argument("--json", default="", help="write the raw figures here")
    ap.add_argument("--include", default="", help="add the rows of an earlier run's --json file (e.g. the slow Open3D run)")
    args = ap.parse_args()

    ids = args.ids.split(",") if args.ids else sorted(data.TRAIN_IDS + data.VAL_IDS)
    methods = [m for m in args.models.split(",") if m] + (["open3d"] if args.open3d else [])
    rows: dict[str, dict[str, tuple]] = {m: {} for m in methods}
    ceiling: dict[str, float] = {}
    if args.include:
        with open(args.include) as f:
            earlier = json.load(f)
        for m, per_model in earlier.items():
            # Rows of files written before the "where defined" score have 3 fields; those cells show "—".
            if m not in rows and all(i in per_model for i in ids):
                rows[m] = {i: tuple(per_model[i]) for i in ids}
                methods.append(m)
    with tempfile.TemporaryDirectory() as work:
        for mid in ids:
            cloud = data.load_cloud(mid)
            pts, truth = cloud["points"], cloud["normals"]
            dist, nb = nearest(pts)
            comp = components(nb)
            shells = coincident_opposite(pts, truth, float(cloud["h"]), dist, nb)
            ceiling[mid] = 1.0 - 0.5 * float(shells.mean())
            for m in methods:
                if mid in rows[m]:
                    continue
                normals, wall = run_open3d(pts) if m == "open3d" else run_geoattn(args.binary, args.models_dir, pts, m, work)
                outward, per_comp, where_defined, defined, off_shells = score(normals, truth, comp, shells)
                rows[m][mid] = (outward, per_comp, wall, where_defined, defined, off_shells)
                print(f"{mid} {m:7s} outward {outward:.4f}  per-component {per_comp:.4f}  where defined {where_defined:.4f} "
                      f"({100 * defined:.1f}% of points)  {wall:6.2f} s", flush=True)

    lines = [
        "| model | " + " | ".join(ids) + " | mean | worst |",
        "|---|" + "---|" * (len(ids) + 2),
    ]
    for m in methods:
        out = [rows[m][i][0] for i in ids]
        lines.append(f"| {m} outward | " + " | ".join(f"{100 * v:.1f}" for v in out) + f" | {100 * np.mean(out):.2f} | {100 * min(out):.1f} |")
        pc = [rows[m][i][1] for i in ids]
        lines.append(f"| {m} per comp. | " + " | ".join(f"{100 * v:.1f}" for v in pc) + f" | {100 * np.mean(pc):.2f} | {100 * min(pc):.1f} |")
        if all(len(rows[m][i]) >= 5 for i in ids):
            wd = [rows[m][i][3] for i in ids]
            lines.append(f"| {m} where defined | " + " | ".join(f"{100 * v:.1f}" for v in wd)
                         + f" | {100 * np.mean(wd):.2f} | {100 * min(wd):.1f} |")
            sh = [1 - rows[m][i][4] for i in ids]
            lines.append(f"| {m}: % of points > 45° off | " + " | ".join(f"{100 * v:.1f}" for v in sh)
                         + f" | {100 * np.mean(sh):.2f} | {100 * max(sh):.1f} |")
        if all(len(rows[m][i]) >= 6 for i in ids):
            os_ = [rows[m][i][5] for i in ids]
            lines.append(f"| {m} where defined, off coincident shells | " + " | ".join(f"{100 * v:.1f}" for v in os_)
                         + f" | {100 * np.mean(os_):.2f} | {100 * min(os_):.1f} |")
    ce = [ceiling[i] for i in ids]
    lines.append("| ceiling: 100 − ½ coincident-opposite % | " + " | ".join(f"{100 * v:.1f}" for v in ce)
                 + f" | {100 * np.mean(ce):.2f} | {100 * min(ce):.1f} |")
    wall_lines = [f"- {m}: median {np.median([rows[m][i][2] for i in ids]):.2f} s per cloud" for m in methods]
    table = "\n".join(lines)
    note = (
        "% of points whose orientation agrees with the outward CAD normal (16 ABC models, ~32k points each); "
        "'per comp.' forgives one flip per connected component of the 10-NN graph; 'where defined' counts only the points "
        "whose unoriented normal is within 45° of the CAD normal, and the row below it gives the share of points left out "
        "(for that row the last two columns are the mean and the largest share). 'ceiling' is what any orientation can reach "
        "where the CAD model holds coincident shells with opposite normals (points within h/4 of a neighbour's tangent plane "
        "and 1.5 h of it, with a CAD normal opposite to that neighbour's: about half of them must disagree); "
        "'where defined, off coincident shells' leaves those points out as well: what is left has one right answer.\n"
        "geoattn times are whole `geoattn predict` runs (load, inference, orientation); Open3D's is the "
        "orientation call alone.\n"
    )
    print("\n" + table + "\n\n" + "\n".join(wall_lines))
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            f.write(f"Command: `python3 {' '.join(sys.argv)}`\n\n")
            f.write(note + "\n" + table + "\n\n" + "\n".join(wall_lines) + "\n")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
