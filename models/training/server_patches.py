"""Training patches cut as the server cuts them.

The server tiles a whole cloud (src/geometry/tiling.rs: compact cells of 0.78 of a patch, each with the band of
points nearest it) and merges each point's votes weighted by their depth in their patches (src/geometry/merge.rs),
so a point's answer is, nearly always, its prediction in the patch whose centre it lies nearest to. This sampler
does the same to its training clouds: a whole cloud is corrupted as a scanner would (one view, thinning, noise,
stray points, a random pose: `data.Corruption`, drawn once per cloud), tiled by the release binary itself
(`geoattn tile`), and its patches are drawn in random order; a point's loss weight is 1 in the patch the server
would serve it from, `band_weight` in the others, and 0 for the stray points.

    sampler = ServerPatchSampler(clouds, corruption=data.Corruption(noise=0.5, scan=0.2), seed=0)
    X, N, S, W = sampler.sample_weighted(8)
"""
from __future__ import annotations

import os
import subprocess
import tempfile

import numpy as np

import data

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BINARY = os.environ.get("GEOATTN_BINARY", os.path.join(REPO, "target", "release", "geoattn"))
# merge.rs: a vote's weight is a Gaussian of its distance to the patch centre, sigma = WEIGHT_SIGMA x radius.
WEIGHT_SIGMA = 0.25
MIN_WEIGHT = 1e-6


def available(binary=BINARY):
    return os.access(binary, os.X_OK)


def tile(points, P=1024, cell_fraction=0.78, binary=BINARY, workdir=None):
    """The server's patches of `points` [M,3]: int64 [patches, P], each row its centre first, then by distance."""
    with tempfile.TemporaryDirectory(dir=workdir) as d:
        src, dst = os.path.join(d, "cloud.npy"), os.path.join(d, "tiles.npy")
        np.save(src, np.ascontiguousarray(points, dtype=np.float32))
        run = subprocess.run([binary, "tile", src, "-o", dst, "--patch-points", str(P), "--cell-fraction",
                              str(cell_fraction)], capture_output=True, text=True, timeout=600)
        if run.returncode != 0:
            raise RuntimeError(f"geoattn tile failed: {run.stderr.strip()[-2000:]}")
        return np.load(dst).astype(np.int64)


def serving_patch(points, patches):
    """Per point, the patch whose vote weighs most in the server's merge (merge.rs's vote_weight)."""
    centres = points[patches[:, 0]].astype(np.float64)
    d = np.linalg.norm(points[patches].astype(np.float64) - centres[:, None], axis=-1)
    radius = d.max(axis=1, keepdims=True)
    t = d / np.maximum(radius * WEIGHT_SIGMA, 1e-300)
    w = np.maximum(np.exp(-0.5 * t * t), MIN_WEIGHT).ravel()
    pid = np.repeat(np.arange(len(patches)), patches.shape[1])
    idx = patches.ravel()
    order = np.lexsort((pid, -w, idx))  # per point, its heaviest vote first (ties: the lower patch)
    first = np.ones(len(order), bool)
    first[1:] = idx[order][1:] != idx[order][:-1]
    best = np.full(len(points), -1, np.int64)
    best[idx[order][first]] = pid[order][first]
    return best


class ServerPatchSampler:
    """Patches of whole corrupted clouds, tiled by the server's cover. `pool` tiled clouds are open at once and each
    gives `per_cloud` of its patches before a fresh one replaces it, so a batch mixes clouds."""

    def __init__(self, clouds, P=1024, seed=0, weights=None, corruption=None, band_weight=1.0, cell_fraction=0.78,
                 pool=8, per_cloud=6, binary=BINARY):
        self.clouds, self.P, self.binary = clouds, P, binary
        self.h = [data.cloud_spacing(c) for c in clouds]
        self.corruption = corruption or data.Corruption()
        self.band_weight, self.cell_fraction = band_weight, cell_fraction
        self.rng = np.random.default_rng(seed)
        self.w = data.draw_probabilities(weights, len(clouds))
        self.per_cloud = per_cloud
        self.open = [self._tiled_cloud() for _ in range(pool)]

    def corrupted_cloud(self, ci):
        """Cloud `ci` as one scan of it: (points, normals, sharp, stray mask), posed at random."""
        c, h, rng = self.clouds[ci], self.h[ci], self.rng
        view = self.corruption.scan_view(c, h, rng, self.P)
        idx, rays = (np.arange(len(c["points"])), None) if view is None else view
        keep = self.corruption.keep_fraction(rng)
        if keep < 1.0:
            chosen = np.sort(self.corruption.thin(rng, c["points"][idx].astype(np.float64),
                                                  max(self.P, int(round(keep * len(idx))))))
            idx, rays = idx[chosen], None if rays is None else rays[chosen]
        x, n = c["points"][idx].astype(np.float64), c["normals"][idx].astype(np.float64)
        h_here = h / np.sqrt(len(idx) / (len(c["points"]) if view is None else len(view[0])))
        x = self.corruption.add_noise(rng, x, h_here, rays)
        stray = self.corruption.stray(rng, x, h_here)
        R = data.random_rotation(rng)
        return (x @ R.T).astype(np.float32), (n @ R.T).astype(np.float32), c["sharp"][idx], stray

    def _tiled_cloud(self):
        ci = self.rng.choice(len(self.clouds), p=self.w)
        x, n, s, stray = self.corrupted_cloud(ci)
        patches = tile(x, self.P, self.cell_fraction, self.binary)
        return {"x": x, "n": n, "s": s, "keep": (~stray).astype(np.float32), "patches": patches,
                "best": serving_patch(x, patches), "order": list(self.rng.permutation(len(patches))[:self.per_cloud])}

    def sample_weighted(self, B):
        """B patches (points [B,P,3], unit normals [B,P,3], sharp [B,P]) and each point's loss weight [B,P]."""
        X = np.empty((B, self.P, 3), np.float32)
        N = np.empty((B, self.P, 3), np.float32)
        S = np.empty((B, self.P), np.float32)
        W = np.empty((B, self.P), np.float32)
        for b in range(B):
            slot = int(self.rng.integers(len(self.open)))
            t = self.open[slot]
            pid = t["order"].pop()
            idx = t["patches"][pid]
            X[b], N[b], S[b] = t["x"][idx], t["n"][idx], t["s"][idx]
            W[b] = np.where(t["best"][idx] == pid, 1.0, self.band_weight) * t["keep"][idx]
            if not t["order"]:
                self.open[slot] = self._tiled_cloud()
        return X, N, S, W

    def sample(self, B):
        return self.sample_weighted(B)[:3]
