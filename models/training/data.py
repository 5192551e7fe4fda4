"""ABC data: mesh loading, even surface sampling, CAD normals, sharp labels, kNN patches.

Regenerate the whole cache with one command:
    python3 models/training/data.py            # parses meshes, samples clouds -> models/training/cache/

Recipe (id in DATA_RECIPE): every mesh is sampled evenly (area-weighted oversampling x4, then greedy
Poisson-disk elimination with a radius tuned to ~32k points), normals are the barycentric interpolation of the
triangle's CAD corner normals (normalised), and a point is sharp when its distance to the nearest sharp mesh edge
(both endpoints on the same `sharp: true` curve) is <= h, h = mean nearest-neighbour spacing of the cloud.
Patches are the P nearest neighbours (cKDTree) of a random seed point of the cloud: the server's patch is a compact
cell of 0.78 P points and the band of the points nearest it (src/geometry/tiling.rs), which a kNN ball around the
cell's centre approximates; `PatchSampler`'s band weight weighs the loss as the server weighs its votes.
"""
from __future__ import annotations

import glob
import os
import re
import sys

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

HERE = os.path.dirname(os.path.abspath(__file__))
# The reference data lives in shared/ beside the repository (read-only); GEOATTN_SHARED_DATA overrides it.
SHARED_DATA = os.environ.get("GEOATTN_SHARED_DATA", os.path.join(HERE, "..", "..", "..", "shared", "data"))
ABC_DIR = os.path.join(SHARED_DATA, "abc")
CACHE_DIR = os.path.join(HERE, "cache")
N_CLOUD = 32768
SEED = 20261212
DATA_RECIPE = "abc16-split12/4-even32k-knnpatch1024-h1nn-v1+synth60-4:1:1@0.3"


def trained_on(checkpoint):
    """What a train.py checkpoint's weights were fine-tuned on: the data behind the weights its run started from
    (`init`), then its own data tag; None for a run from scratch."""
    data, init = checkpoint.get("data"), checkpoint.get("init")
    return f"{init}, then {data}" if init and data else data

# Fixed split by model (ids). 00006566 (no sharp curves) is in train.
VAL_IDS = ["00000830", "00001318", "00003689", "00005125"]
TRAIN_IDS = ["00000006", "00000008", "00000049", "00000658", "00002300",
             "00003828", "00005317", "00006566", "00007818", "00008857", "00009347", "00009724"]


# ----------------------------------------------------------------------------------------- parsing
def parse_obj(path):
    """Return v [V,3], vn [M,3], faces [F,3] (vertex idx), fn [F,3] (normal idx), all 0-based."""
    with open(path) as fh:
        txt = fh.read()
    v = np.array(re.findall(r"^v\s+(\S+)\s+(\S+)\s+(\S+)", txt, re.M), dtype=np.float64)
    vn = np.array(re.findall(r"^vn\s+(\S+)\s+(\S+)\s+(\S+)", txt, re.M), dtype=np.float64)
    f = np.array(re.findall(r"^f\s+(\d+)/\d*/(\d+)\s+(\d+)/\d*/(\d+)\s+(\d+)/\d*/(\d+)", txt, re.M),
                 dtype=np.int64) - 1
    return v, vn, f[:, 0::2].copy(), f[:, 1::2].copy()


def parse_sharp_curves(path):
    """List of vertex-index arrays of the `sharp: true` curves (curves section only, CSafeLoader)."""
    import yaml
    with open(path) as fh:
        txt = fh.read()
    cut = txt.find("\nsurfaces:")
    if cut >= 0:
        txt = txt[:cut]
    doc = yaml.load(txt, Loader=yaml.CSafeLoader) or {}
    return [np.asarray(c["vert_indices"], dtype=np.int64)
            for c in (doc.get("curves") or []) if c.get("sharp") and c.get("vert_indices")]


def sharp_edges_from_curves(faces, curves, n_vert):
    """Unique mesh edges whose two vertices belong to the same sharp curve. [E,2]."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    if not curves:
        return np.zeros((0, 2), np.int64)
    rows = np.concatenate(curves)
    cols = np.concatenate([np.full(len(c), i) for i, c in enumerate(curves)])
    m = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vert, len(curves)))
    m.data[:] = 1.0
    both = np.asarray(m[e[:, 0]].multiply(m[e[:, 1]]).sum(axis=1)).ravel() > 0
    return e[both]


def model_paths():
    out = {}
    for obj in sorted(glob.glob(os.path.join(ABC_DIR, "*_trimesh_*.obj"))):
        mid = os.path.basename(obj).split("_")[0]
        yml = obj.replace("_trimesh_", "_features_").replace(".obj", ".yml")
        out[mid] = (obj, yml)
    return out


def load_mesh(mid):
    """Parsed mesh + sharp edges, cached as npz."""
    os.makedirs(CACHE_DIR, exist_ok=True)
    cp = os.path.join(CACHE_DIR, f"mesh_{mid}.npz")
    if os.path.exists(cp):
        d = np.load(cp)
        return {k: d[k] for k in d.files}
    obj, yml = model_paths()[mid]
    v, vn, f, fn = parse_obj(obj)
    curves = parse_sharp_curves(yml)
    se = sharp_edges_from_curves(f, curves, len(v))
    d = dict(v=v, vn=vn, f=f, fn=fn, sharp_edges=se)
    np.savez(cp, **d)
    return d


# ----------------------------------------------------------------------------------------- sampling
def _area_sample(tri, n, rng):
    a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    fid = rng.choice(len(tri), size=n, p=a / a.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return fid, bary, a.sum()


def _poisson_eliminate(p, r, rng):
    """Greedy dart-throwing elimination: keep a point unless a kept point is within r. Returns kept indices."""
    pairs = cKDTree(p).query_pairs(r, output_type="ndarray")
    n = len(p)
    if len(pairs) == 0:
        return np.arange(n)
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    adj = sp.csr_matrix((np.ones(len(i), np.int8), (i, j)), shape=(n, n))
    indptr, indices = adj.indptr, adj.indices
    removed = np.zeros(n, bool)
    keep = []
    for q in rng.permutation(n):
        if removed[q]:
            continue
        keep.append(q)
        removed[indices[indptr[q]:indptr[q + 1]]] = True
    return np.sort(np.array(keep))


def sample_even(v, f, n_target, rng, oversample=4):
    """Evenly sample ~n_target points on a triangle mesh. Returns face ids and barycentric coordinates."""
    tri = v[f]
    fid, bary, area = _area_sample(tri, n_target * oversample, rng)
    p = np.einsum("nk,nkd->nd", bary, tri[fid])
    # Poisson-disk density: a maximal r-disk packing has about 0.7 * A / r^2 points
    r = np.sqrt(0.7 * area / n_target)
    for _ in range(3):
        keep = _poisson_eliminate(p, r, rng)
        ratio = len(keep) / n_target
        if 0.97 < ratio < 1.03:
            break
        r *= np.sqrt(ratio)
    return fid[keep], bary[keep]


def point_segment_distance(p, a, b):
    ab = b - a
    t = np.clip(np.einsum("nd,nd->n", p - a, ab) / np.maximum(np.einsum("nd,nd->n", ab, ab), 1e-30), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def distance_to_edges(points, v, edges, r_max):
    """Exact distance from each point to the nearest edge segment, for points within ~r_max (inf elsewhere)."""
    out = np.full(len(points), np.inf)
    if len(edges) == 0:
        return out
    a, b = v[edges[:, 0]], v[edges[:, 1]]
    seg_len = np.linalg.norm(b - a, axis=1)
    # cover each segment by sample points spaced <= step; a point within r_max of a segment is within
    # r_max + step/2 of one of its samples
    step = max(r_max, 1e-12)
    nsub = np.maximum(1, np.ceil(seg_len / step).astype(int))
    seg_id = np.repeat(np.arange(len(edges)), nsub + 1)
    t = np.concatenate([np.linspace(0, 1, k + 1) for k in nsub])
    s = a[seg_id] + t[:, None] * (b - a)[seg_id]
    tree = cKDTree(s)
    cand = tree.query_ball_point(points, r_max + step / 2 + 1e-12)
    for pi, c in enumerate(cand):
        if c:
            segs = np.unique(seg_id[c])
            out[pi] = point_segment_distance(np.repeat(points[pi:pi + 1], len(segs), 0), a[segs], b[segs]).min()
    return out


def surface_points(mesh, fid, bary):
    """Points and unit CAD normals (barycentric interpolation of the vertex normals) for sampled (fid, bary)."""
    v, vn, f, fn = mesh["v"], mesh["vn"], mesh["f"], mesh["fn"]
    pts = np.einsum("nk,nkd->nd", bary, v[f[fid]])
    nrm = np.einsum("nk,nkd->nd", bary, vn[fn[fid]])
    bad = np.linalg.norm(nrm, axis=1) < 1e-8  # degenerate corner normals: fall back to the face normal
    if bad.any():
        t = v[f[fid[bad]]]
        nrm[bad] = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    return pts, nrm


def label_cloud(mesh, fid, bary):
    """Points, unit CAD normals, sharp labels and sampling distance h for sampled (fid, bary)."""
    v = mesh["v"]
    pts, nrm = surface_points(mesh, fid, bary)
    h = spacing(pts)
    dist = distance_to_edges(pts, v, mesh["sharp_edges"], h)
    return pts.astype(np.float32), nrm.astype(np.float32), (dist <= h), h


def make_cloud(mesh, n=N_CLOUD, seed=SEED):
    rng = np.random.default_rng(seed)
    fid, bary = sample_even(mesh["v"], mesh["f"], n, rng)
    pts, nrm, sharp, h = label_cloud(mesh, fid, bary)
    return dict(points=pts, normals=nrm, sharp=sharp, h=np.float64(h))


def load_cloud(mid, n=N_CLOUD, seed=SEED):
    cp = os.path.join(CACHE_DIR, f"cloud_{mid}_{n}_{seed}.npz")
    if os.path.exists(cp):
        d = np.load(cp)
        return {k: d[k] for k in d.files}
    c = make_cloud(load_mesh(mid), n, seed)
    np.savez(cp, **c)
    return c


# ----------------------------------------------------------------------------------------- patches
def knn_patch(tree, points, seed_idx, P):
    """Indices of the P nearest neighbours of points[seed_idx] (the server's tiling rule)."""
    _, idx = tree.query(points[seed_idx], k=P)
    return np.asarray(idx)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def spacing(points):
    """Mean nearest-neighbour distance: a cloud's sampling distance h."""
    d, _ = cKDTree(points).query(points, k=2)
    return float(d[:, 1].mean())


def cloud_spacing(c):
    """A cloud's h: its recorded one, else measured."""
    return float(c["h"]) if "h" in c else spacing(c["points"])


def draw_probabilities(weights, n):
    """Per-cloud draw probabilities from relative `weights` (None: uniform over `n` clouds)."""
    w = np.ones(n) if weights is None else np.asarray(weights, float)
    return w / w.sum()


def seen_from(points, normals, h, direction, distance):
    """What a sensor at `distance` from the cloud's bounding-box centre, in unit `direction`, sees of the cloud:
    (mask of the seen points, unit rays from the sensor to every point, depths).

    A point is seen when its outward normal faces the sensor and nothing lies in front of it: a z-buffer over the
    perspective image, cells of ~1.5 h at the cloud's distance, keeps points within 3 h of their cell's nearest
    depth (the far side and self-occluded parts are missing, as in a real single view)."""
    p, n, d = points.astype(np.float64), normals.astype(np.float64), np.asarray(direction, np.float64)
    centre = 0.5 * (p.min(0) + p.max(0))
    eye = centre + distance * d
    ray = p - eye
    depth = np.linalg.norm(ray, axis=1)
    u = ray / depth[:, None]
    facing = (n * -u).sum(1) > 0
    e1 = np.cross(d, [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    forward = (u * -d).sum(1)
    img = np.stack([(u @ e1) / forward, (u @ e2) / forward], 1)
    cell = 1.5 * h / distance
    ij = np.floor(img / cell).astype(np.int64)
    key = (ij[:, 0] - ij[:, 0].min()) * (ij[:, 1].max() - ij[:, 1].min() + 1) + (ij[:, 1] - ij[:, 1].min())
    nearest = np.full(key.max() + 1, np.inf)
    np.minimum.at(nearest, key[facing], depth[facing])
    return facing & (depth <= nearest[key] + 3 * h), u, depth


class Corruption:
    """What a scanner does to a clean cloud, drawn per patch: with probability `noise`, Gaussian noise of sigma
    uniform in [0, noise_max] x h on every coordinate (labels stay those of the clean surface point); with
    probability `sparse`, the patch of a cloud thinned to a random fraction in [min_keep, 1] of its points (drawn
    as a random subset of a wider kNN patch, which is the kNN patch of a random thinning of the cloud); with
    probability `scan`, the patch of one scanner view of the cloud (`scan_view`) instead of the whole cloud, its
    noise (when drawn) along the sensor's rays rather than on every coordinate; with probability `uneven`, a thinned
    patch keeps its points with a density that grows across the patch in a random direction (up to e^3 : 1 from one
    side to the other) instead of evenly; with probability `outliers`, up to `outlier_max` of the patch's points
    are moved 1-8 h off the surface in random directions (a scanner's stray returns: they carry no loss, see
    `PatchSampler.sample_weighted`)."""

    def __init__(self, noise=0.0, noise_max=1.0, sparse=0.0, min_keep=0.25, scan=0.0, uneven=0.0, outliers=0.0,
                 outlier_max=0.05):
        self.noise, self.noise_max, self.sparse, self.min_keep = noise, noise_max, sparse, min_keep
        self.scan, self.uneven, self.outliers, self.outlier_max = scan, uneven, outliers, outlier_max

    def scan_view(self, c, h, rng, min_points):
        """One random view of cloud `c` (None when this patch is not a scan, or the view sees too little): the sensor
        at 2-5 bounding radii in a direction uniform on the sphere; of the seen points, each kept with probability
        |cos| of its grazing angle times (nearest depth / its depth)^2 (a scanner's density falls with both), at
        least 0.1; returns (indices into the cloud, unit rays)."""
        if not (self.scan > 0 and rng.random() < self.scan):
            return None
        p = c["points"]
        radius = 0.5 * float(np.linalg.norm(p.max(0) - p.min(0)))
        d = rng.normal(size=3)
        seen, rays, depth = seen_from(p, c["normals"], h, d / np.linalg.norm(d), rng.uniform(2.0, 5.0) * radius)
        idx = np.flatnonzero(seen)
        grazing = np.abs((c["normals"][idx] * rays[idx]).sum(1))
        near = depth[idx].min() if len(idx) else 0.0
        keep = rng.random(len(idx)) < np.maximum(grazing * (near / depth[idx]) ** 2, 0.1)
        return (idx[keep], rays[idx[keep]]) if keep.sum() >= min_points else None

    def keep_fraction(self, rng):
        return float(rng.uniform(self.min_keep, 1.0)) if rng.random() < self.sparse else 1.0

    def sigma_h(self, rng):
        return float(rng.uniform(0.0, self.noise_max)) if rng.random() < self.noise else 0.0

    def add_noise(self, rng, x, h, rays=None):
        """`x` with Gaussian noise of `sigma_h` x h when drawn: along each point's unit ray when `rays` is given (a
        scanner errs along its line of sight), on every coordinate otherwise."""
        sigma = self.sigma_h(rng) * h
        if sigma > 0 and rays is not None:
            return x + rays * rng.normal(scale=sigma, size=(len(x), 1))
        if sigma > 0:
            return x + rng.normal(scale=sigma, size=x.shape)
        return x

    def thin(self, rng, wide_points, P):
        """Which P of a wider kNN patch a thinned patch keeps (indices into `wide_points`): a uniform subset, or,
        with probability `uneven`, one whose density rises exponentially along a random direction."""
        if not (self.uneven > 0 and rng.random() < self.uneven):
            return rng.choice(len(wide_points), P, replace=False)
        d = rng.normal(size=3)
        t = (wide_points - wide_points.mean(0)) @ (d / np.linalg.norm(d))
        t = (t - t.min()) / max(float(np.ptp(t)), 1e-30)
        w = np.exp(rng.uniform(0.0, 3.0) * t)
        return rng.choice(len(wide_points), P, replace=False, p=w / w.sum())

    def stray(self, rng, x, h):
        """Move some of patch `x`'s points off the surface, in place; returns the mask of the moved points."""
        moved = np.zeros(len(x), bool)
        if not (self.outliers > 0 and rng.random() < self.outliers):
            return moved
        m = int(round(rng.uniform(0.0, self.outlier_max) * len(x)))
        at = rng.choice(len(x), m, replace=False)
        push_off_surface(rng, x, at, h)
        moved[at] = True
        return moved


def push_off_surface(rng, x, at, h):
    """Move points `at` of `x`, in place, 1-8 h off the surface in uniformly random directions: a scanner's mixed
    pixels and specks (training's outliers and evaluate.py's `strays` condition draw them alike)."""
    d = rng.normal(size=(len(at), 3))
    x[at] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(1.0, 8.0, size=(len(at), 1)) * h


class PatchSampler:
    """Draws random kNN patches from a list of clouds (dicts with points/normals/sharp and optionally h).

    `band_weight` is the loss weight of a patch's outer band, the points beyond the `cell_fraction * P` nearest to
    its seed: the server predicts each point from the patch whose centre it lies nearest and weighs a vote by its
    depth in the patch (src/geometry/tiling.rs, merge.rs), so a prediction at a patch's border is rarely served."""

    def __init__(self, clouds, P=1024, seed=0, rotate=True, weights=None, corruption=None, band_weight=1.0,
                 cell_fraction=0.78):
        self.clouds = clouds
        self.trees = [cKDTree(c["points"]) for c in clouds]
        self.h = [cloud_spacing(c) for c in clouds]
        self.P, self.rotate = P, rotate
        self.band_weight, self.cell_points = band_weight, int(np.ceil(cell_fraction * P))
        self.corruption = corruption or Corruption()
        self.rng = np.random.default_rng(seed)
        self.w = draw_probabilities(weights, len(clouds))

    def sample(self, B):
        """B patches: points [B,P,3], unit normals [B,P,3], sharp labels [B,P]."""
        return self.sample_weighted(B)[:3]

    def sample_weighted(self, B):
        """B patches and the loss weight of each point [B,P]: 0 for the points moved off the surface (their normal
        and label are the surface point's, which they no longer are), `band_weight` in the outer band, else 1."""
        X = np.empty((B, self.P, 3), np.float32)
        N = np.empty((B, self.P, 3), np.float32)
        S = np.empty((B, self.P), np.float32)
        W = np.empty((B, self.P), np.float32)
        for b in range(B):
            ci = self.rng.choice(len(self.clouds), p=self.w)
            c = self.clouds[ci]
            view = self.corruption.scan_view(c, self.h[ci], self.rng, self.P)
            keep = self.corruption.keep_fraction(self.rng)
            if view is None:
                tree, pts, among, rays = self.trees[ci], c["points"], None, None
            else:
                among, rays = view
                pts = c["points"][among]
                tree = cKDTree(pts)
            wide = min(len(pts), int(round(self.P / keep)))
            seed = self.rng.integers(len(pts))
            at = knn_patch(tree, pts, seed, wide)
            if wide > self.P:
                at = np.sort(at[self.corruption.thin(self.rng, pts[at].astype(np.float64), self.P)])
            idx = at if among is None else among[at]
            x, n = c["points"][idx].astype(np.float64), c["normals"][idx].astype(np.float64)
            depth_rank = np.argsort(np.argsort(((x - pts[seed]) ** 2).sum(1), kind="stable"), kind="stable")
            W[b] = np.where(depth_rank < self.cell_points, 1.0, self.band_weight)
            h_here = self.h[ci] / np.sqrt(len(idx) / wide)
            x = self.corruption.add_noise(self.rng, x, h_here, None if rays is None else rays[at])
            W[b][self.corruption.stray(self.rng, x, h_here)] = 0.0
            if self.rotate:
                R = random_rotation(self.rng)
                x, n = x @ R.T, n @ R.T
            X[b], N[b], S[b] = x, n, c["sharp"][idx]
        return X, N, S, W


def main():
    for mid in TRAIN_IDS + VAL_IDS:
        c = load_cloud(mid)
        print(f"{mid}: {len(c['points'])} pts, h={float(c['h']):.4g}, sharp={c['sharp'].mean()*100:.1f}%",
              flush=True)


if __name__ == "__main__":
    sys.exit(main())
