#!/usr/bin/env python3
"""Normal orientation on the fandisk demo cloud, scored against its mesh.

../shared/data/pcpnet/fandisk100k.normals are PCPNet's reference normals, which are *not* consistently oriented
(their flux Σ(p − c)·n is negative and about 2% of 10-NN pairs point opposite ways), so scoring an orientation
against them gives ~52% whatever the method. The mesh (fandisk.off, watertight, consistently wound) is the truth:
each point takes the normal of its closest face, outward by the mesh's positive volume.

    python3 bench/orient_fandisk.py [--models pca,ga] [--binary target/release/geoattn]
"""
from __future__ import annotations

import argparse
import os
import tempfile

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from orient_abc import DEFINED_COS, REPO, run_geoattn

DATA = os.path.join(REPO, "..", "shared", "data", "pcpnet")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default="pca,ga")
    ap.add_argument("--binary", default=os.path.join(REPO, "target", "release", "geoattn"))
    ap.add_argument("--models-dir", default=os.path.join(REPO, "models"))
    args = ap.parse_args()

    points = np.loadtxt(os.path.join(DATA, "fandisk100k.xyz"), dtype=np.float32)
    reference = np.loadtxt(os.path.join(DATA, "fandisk100k.normals"))
    mesh = trimesh.load(os.path.join(DATA, "fandisk.off"), process=True)
    assert mesh.is_watertight and mesh.is_winding_consistent, "fandisk.off should be a closed, consistently wound mesh"
    if mesh.volume < 0:
        mesh.invert()
    _, _, face = trimesh.proximity.closest_point(mesh, points.astype(np.float64))
    truth = mesh.face_normals[face]

    _, nb = cKDTree(points).query(points, k=11)
    opposite = (np.einsum("nd,nkd->nk", reference, reference[nb[:, 1:]]) < -0.5).mean()
    flux = float(((points - points.mean(0)) * reference).sum())
    print(f"PCPNet reference normals: {100 * opposite:.2f}% of 10-NN pairs opposite, flux {flux:+.1f}, "
          f"outward vs mesh {100 * ((reference * truth).sum(1) > 0).mean():.2f}%")

    with tempfile.TemporaryDirectory() as work:
        for model in [m for m in args.models.split(",") if m]:
            normals, _ = run_geoattn(args.binary, args.models_dir, points, model, work)
            cos = (normals * truth).sum(1)
            defined = np.abs(cos) >= DEFINED_COS
            print(f"{model}: outward vs mesh {100 * (cos > 0).mean():.3f}%, where defined {100 * (cos[defined] > 0).mean():.3f}% "
                  f"({100 * defined.mean():.1f}% of points)")


if __name__ == "__main__":
    main()
