"""Test clouds: a plane (normals ±z) and a cube surface (sharp edges, flat face centres)."""

import numpy as np


def plane(n=40):
    rng = np.random.default_rng(1)
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    pts = np.stack([u.ravel(), v.ravel(), np.full(n * n, 0.5)], axis=1)
    pts[:, :2] += rng.uniform(-0.1 / n, 0.1 / n, size=(n * n, 2))
    return pts.astype(np.float32)


def cube(n=30):
    """Grid points on the six faces of the unit cube, with masks of edge points and face centres."""
    g = np.linspace(0, 1, n)
    u, v = [a.ravel() for a in np.meshgrid(g, g)]
    faces = []
    for axis in range(3):
        for side in (0.0, 1.0):
            p = np.empty((n * n, 3))
            others = [a for a in range(3) if a != axis]
            p[:, axis] = side
            p[:, others[0]] = u
            p[:, others[1]] = v
            faces.append(p)
    pts = np.unique(np.concatenate(faces).round(6), axis=0).astype(np.float32)
    at_bound = ((pts < 1e-6) | (pts > 1 - 1e-6)).sum(axis=1)
    edge = at_bound >= 2
    # Face centres: on one face, far from every other face.
    centre = (at_bound == 1) & (np.abs(pts - 0.5).max(axis=1) >= 0.5 - 1e-6) & (
        np.sort(np.abs(pts - 0.5), axis=1)[:, 1] < 0.2)
    return pts, edge, centre


def angle_ok(normals, axis, degrees):
    """Fraction of unit normals within `degrees` of ±axis."""
    return float(np.mean(np.abs(normals @ np.asarray(axis, dtype=np.float32)) >= np.cos(np.radians(degrees))))
