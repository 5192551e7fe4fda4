#!/usr/bin/env python3
"""What knowing the exact CAD surface gives on the noisy evaluation clouds: a reference for the noisy targets.

    python3 models/experiments/noise_floor.py [--sigma 0.5] [--out models/eval/noise_floor.md]

The noisy condition of evaluate.py moves every point by Gaussian noise of sigma x h and scores it against the clean
point's normal and label. An estimator that knew the part's mesh exactly, and only the noisy position of a point,
would still not know which face a point near a sharp edge came from. This script scores that estimator on the same
clouds (`evaluate.with_noise`): the normal of the surface point nearest the noisy point (the corner normals
interpolated there), and "sharp" when the noisy point lies within h of a sharp mesh edge. It is not a strict bound
(a Bayes estimator could blend the faces' normals where the dihedral angle is small), but no estimator that sees
only the noisy points knows more than it does.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.join(os.path.dirname(HERE), "training")
sys.path.insert(0, TRAINING)
import data  # noqa: E402
from evaluate import (FP_BANDS_H, SMOOTH_H, fp_band_headers, mean_dict, normal_metrics,  # noqa: E402
                      sharp_distance_h, sharp_metrics, with_noise)


def nearest_surface_oracle(mesh, points, h):
    """(unit normals, sharp mask) of the mesh surface point nearest each of `points`."""
    import trimesh
    tm = trimesh.Trimesh(mesh["v"], mesh["f"], process=False)
    closest, _, fid = trimesh.proximity.closest_point(tm, points.astype(np.float64))
    bary = trimesh.triangles.points_to_barycentric(tm.triangles[fid], closest)
    _, normals = data.surface_points(mesh, fid, np.clip(bary, 0.0, 1.0))
    sharp = data.distance_to_edges(points.astype(np.float64), mesh["v"], mesh["sharp_edges"], h) <= h
    return normals, sharp


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sigma", type=float, default=0.5, help="noise sigma in units of h")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(HERE), "eval", "noise_floor.md"))
    a = ap.parse_args()
    rows = []
    for mid in data.VAL_IDS:
        c = data.load_cloud(mid)
        noisy = with_noise(c, mid, a.sigma)
        n, s = nearest_surface_oracle(data.load_mesh(mid), noisy["points"], float(c["h"]))
        dist_h = sharp_distance_h(c["points"], c["sharp"].astype(bool), float(c["h"]))
        m = {**normal_metrics(n, c["normals"], c["sharp"], dist_h > SMOOTH_H), **sharp_metrics(s, c["sharp"], dist_h)}
        rows.append(m)
        print(f"{mid}: angular loss {m['ang_loss']:.4f}, near-sharp {m['ang_loss_sharp']:.3f}, "
              f"smooth {m['ang_loss_smooth']:.4f}, "
              f"balanced accuracy {m['balanced_accuracy']:.4f}, IoU {m['iou']:.3f}", flush=True)
    mean = mean_dict(rows)
    lines = [f"# The exact CAD surface on the noisy validation clouds (sigma = {a.sigma} h)", "",
             "`python3 models/experiments/noise_floor.py --sigma " + f"{a.sigma}`: the normal of the mesh point "
             "nearest each noisy point, and sharp = the noisy point within h of a sharp mesh edge, on evaluate.py's "
             "noisy clouds of the 4 validation parts.", "",
             "| model | angular loss | near-sharp angular loss | angular loss smooth (> " + f"{SMOOTH_H:g} h from sharp) "
             "| mean angle | sharp balanced accuracy | sharp IoU | " + " | ".join(fp_band_headers()) + " |",
             "|---|---|---|---|---|---|---|" + "---|" * len(FP_BANDS_H)]
    for mid, m in zip(data.VAL_IDS + ["mean"], rows + [mean]):
        lines.append(f"| {mid} | {m['ang_loss']:.4f} | {m['ang_loss_sharp']:.3f} | {m['ang_loss_smooth']:.4f} | "
                     f"{m['mean_angle_deg']:.2f}° | "
                     f"{m['balanced_accuracy']:.4f} | {m['iou']:.3f} | "
                     + " | ".join(f"{m[k]:.4f}" for k in FP_BANDS_H) + " |")
    with open(a.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines[-1:]))


if __name__ == "__main__":
    main()
