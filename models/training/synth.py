"""Synthetic CAD shapes (manifold3d booleans of boxes, cylinders, plates, holes, slots, chamfers).

    python3 models/training/synth.py [--n 60]      # -> models/training/cache/synth/, split 4:1:1 by shape

Normals and sharp edges come from construction: a mesh edge is sharp when its dihedral angle exceeds 30 degrees
(faceted cylinder seams, ~5.6 degrees at 64 segments, and tangent edges are not). Corner normals are the area-weighted
mean of the normals of the faces around the corner's vertex that lie within 30 degrees of the corner's face (smooth
across cylinder facets, exact on planes). Each shape is sampled with the ABC sampler/labeller of data.py.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import data  # noqa: E402

SYNTH_DIR = os.path.join(data.CACHE_DIR, "synth")
SHARP_DEG = 30.0
SEGMENTS = 64
N_POINTS = 16384
SPLITS = ("train", "val", "test")


def split_of(i):
    r = i % 6
    return "train" if r < 4 else ("val" if r == 4 else "test")


def make_shape(rng):
    import manifold3d as m3
    M = m3.Manifold

    def box(sx, sy, sz, x=0.0, y=0.0, z=0.0):
        return M.cube([sx, sy, sz], True).translate([x, y, z])

    def cyl(r, h, x=0.0, y=0.0, z=0.0, axis="z"):
        c = M.cylinder(h, r, r, SEGMENTS, True)
        if axis == "x":
            c = c.rotate([0, 90, 0])
        elif axis == "y":
            c = c.rotate([90, 0, 0])
        return c.translate([x, y, z])

    kind = rng.integers(4)
    sx, sy = rng.uniform(1.0, 2.5, 2)
    sz = rng.uniform(0.15, 0.5) if kind == 1 else rng.uniform(0.5, 1.5)
    if kind == 2:  # cylindrical base
        r0 = rng.uniform(0.6, 1.2)
        shape = cyl(r0, sz)
        sx = sy = 2 * r0 * 0.7
    elif kind == 3:  # L-shape
        shape = box(sx, sy, sz) + box(sx * 0.4, sy, sz * 2, -sx * 0.3, 0, sz * 0.5)
    else:  # block or plate
        shape = box(sx, sy, sz)
    top = sz / 2
    for _ in range(rng.integers(0, 3)):  # bosses
        x, y = rng.uniform(-0.3, 0.3, 2) * [sx, sy]
        h = rng.uniform(0.2, 0.6)
        if rng.random() < 0.5:
            shape = shape + cyl(rng.uniform(0.1, 0.3), h, x, y, top + h / 2 - 0.01)
        else:
            shape = shape + box(rng.uniform(0.15, 0.5), rng.uniform(0.15, 0.5), h, x, y, top + h / 2 - 0.01)
    for _ in range(rng.integers(1, 4)):  # holes and slots
        x, y = rng.uniform(-0.35, 0.35, 2) * [sx, sy]
        t = rng.random()
        if t < 0.4:
            shape = shape - cyl(rng.uniform(0.05, 0.25), 4.0, x, y, 0)
        elif t < 0.6:
            shape = shape - cyl(rng.uniform(0.05, 0.15), 6.0, 0, y, rng.uniform(-0.2, 0.2) * sz, axis="x")
        elif t < 0.85:
            w, l = rng.uniform(0.08, 0.25), rng.uniform(0.3, 0.8)
            d = rng.uniform(0.1, 0.5) * sz
            slot = box(l, w, 2 * d, x, y, top) + cyl(w / 2, 2 * d, x - l / 2, y, top) + cyl(w / 2, 2 * d, x + l / 2, y, top)
            shape = shape - slot.rotate([0, 0, float(rng.uniform(0, 180))])
        else:  # pocket
            shape = shape - box(rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.6) * sz * 2, x, y, top)
    if rng.random() < 0.5:  # chamfer one vertical edge of the base (45 degrees)
        c = rng.uniform(0.1, 0.3)
        shape = shape - box(c, c, 10.0, 0, 0, 0).rotate([0, 0, 45]).translate([sx / 2, sy / 2, 0])
    return shape


def to_mesh_dict(shape):
    import trimesh
    mm = shape.to_mesh()
    v = np.asarray(mm.vert_properties, np.float64)[:, :3]
    f = np.asarray(mm.tri_verts, np.int64)
    tm = trimesh.Trimesh(v, f, process=True)
    tm.merge_vertices()
    v, f = np.asarray(tm.vertices), np.asarray(tm.faces)
    fnrm = np.asarray(tm.face_normals)
    area = np.asarray(tm.area_faces)
    ang = np.asarray(tm.face_adjacency_angles)
    sharp_edges = np.asarray(tm.face_adjacency_edges)[ang > np.radians(SHARP_DEG)]
    # corner normals: area-weighted mean of the vertex's faces within SHARP_DEG of the corner's face
    cos_t = np.cos(np.radians(SHARP_DEG))
    vf = [[] for _ in range(len(v))]
    for fi, tri in enumerate(f):
        for vi in tri:
            vf[vi].append(fi)
    vn = np.zeros((len(f) * 3, 3))
    for fi, tri in enumerate(f):
        for c, vi in enumerate(tri):
            nb = np.asarray(vf[vi])
            ok = nb[fnrm[nb] @ fnrm[fi] > cos_t]
            s = (fnrm[ok] * area[ok, None]).sum(0)
            vn[3 * fi + c] = s / max(np.linalg.norm(s), 1e-30)
    fn = np.arange(len(f) * 3).reshape(-1, 3)
    return dict(v=v, vn=vn, f=f, fn=fn, sharp_edges=sharp_edges.astype(np.int64))


def build(n_shapes=60, seed=data.SEED):
    os.makedirs(SYNTH_DIR, exist_ok=True)
    counts = {s: 0 for s in SPLITS}
    for i in range(n_shapes):
        sp = split_of(i)
        path = os.path.join(SYNTH_DIR, f"{sp}_{i:04d}.npz")
        if not os.path.exists(path):
            rng = np.random.default_rng([seed, i])
            mesh = to_mesh_dict(make_shape(rng))
            c = data.make_cloud(mesh, N_POINTS, seed + i)
            np.savez(path, **c)
            print(f"shape {i} ({sp}): {len(mesh['f'])} faces, {len(c['points'])} pts, "
                  f"sharp {c['sharp'].mean()*100:.1f}%", flush=True)
        counts[sp] += 1
    with open(os.path.join(SYNTH_DIR, "manifest.json"), "w") as fh:
        json.dump({"n_shapes": n_shapes, "seed": seed, "counts": counts, "points": N_POINTS}, fh)
    return counts


def available(split):
    return os.path.exists(os.path.join(SYNTH_DIR, "manifest.json")) and bool(
        glob.glob(os.path.join(SYNTH_DIR, f"{split}_*.npz")))


def load_split(split):
    out = []
    for p in sorted(glob.glob(os.path.join(SYNTH_DIR, f"{split}_*.npz"))):
        d = np.load(p)
        out.append({k: d[k] for k in d.files})
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=60)
    print(build(ap.parse_args().n))
