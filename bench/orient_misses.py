#!/usr/bin/env python3
"""What the orientation's misses on one ABC model are: the points of bench/orient_abc.py's table whose oriented
normal disagrees with the outward CAD normal, split the way the table scores them.

For each model and normals (`--models pca,ga`), on the same ~32k-point cloud as orient_abc.py:
- misses where the normal is defined (within 45° of the CAD normal) and off coincident shells, and how far the
  unoriented normal of those misses is from the CAD line (median angle: PCA mixing two walls shows here);
- misses where the normal is undefined (more than 45° off): how many lie within 16 neighbours of a sharp edge
  (a neighbour whose CAD normal is more than 25° off), and how many agree in sign with their 10 neighbours'
  mean oriented normal (signed as their neighbourhood: the estimate, not the orientation, is what is off).

    python3 bench/orient_misses.py --ids 00002300,00000049 --models pca,ga
Prints one line per (model, normals); writes nothing.
"""
from __future__ import annotations

import argparse
import os
import tempfile

import numpy as np
from scipy.spatial import cKDTree

import orient_abc  # noqa: E402  (same cloud, scores and geoattn run as the 16-model table)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ids", default="00002300,00000049")
    ap.add_argument("--models", default="pca,ga")
    ap.add_argument("--binary", default=os.path.join(REPO, "target", "release", "geoattn"))
    ap.add_argument("--models-dir", default=os.path.join(REPO, "models"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as work:
        for mid in args.ids.split(","):
            c = orient_abc.data.load_cloud(mid)
            pts, truth, h = c["points"].astype(np.float32), c["normals"].astype(np.float32), float(c["h"])
            dist, nb = orient_abc.nearest(pts)
            shells = orient_abc.coincident_opposite(pts, truth, h, dist, nb)
            _, near16 = cKDTree(pts).query(pts, k=17)
            by_edge = (np.einsum("nd,nkd->nk", truth, truth[near16]) < np.cos(np.radians(25.0))).any(1)
            for model in args.models.split(","):
                oriented, _ = orient_abc.run_geoattn(args.binary, args.models_dir, pts, model, work)
                cos = (oriented * truth).sum(1)
                wrong, defined = cos < 0, np.abs(cos) >= orient_abc.DEFINED_COS
                fair = wrong & defined & ~shells
                undefined = wrong & ~defined
                mean_nb = oriented[nb[:, 1:]].mean(1)
                with_nb = (mean_nb * oriented).sum(1) > 0
                angle = np.degrees(np.arccos(np.clip(np.abs(cos[fair]), 0, 1)))
                print(f"{mid} {model}: {len(pts)} points, {int(wrong.sum())} misses; "
                      f"defined & off shells {int(fair.sum())} of {int((defined & ~shells).sum())} "
                      f"(median {np.median(angle) if fair.any() else float('nan'):.0f}° off the CAD line); "
                      f"undefined {int(undefined.sum())}: {int((undefined & by_edge).sum())} within 16 neighbours of "
                      f"a sharp edge, {int((undefined & with_nb).sum())} signed as their neighbours' mean", flush=True)


if __name__ == "__main__":
    main()
