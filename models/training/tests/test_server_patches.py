"""Training patches from the release binary's cover (`geoattn tile`): the server's patches and merge weights."""
import numpy as np
import pytest

import data
import server_patches as sp

if not sp.available():
    pytest.fail(f"{sp.BINARY} is missing: build it first (cargo build --release)", pytrace=False)


def _sphere(n=6000):
    i = np.arange(n) + 0.5
    phi, z = np.pi * (1 + 5 ** 0.5) * i, 1 - 2 * i / n
    p = np.c_[np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z]
    return {"points": p.astype(np.float32), "normals": p.astype(np.float32), "sharp": p[:, 2] > 0.9,
            "h": float(data.spacing(p))}


def test_tiles_cover_the_cloud_centre_first():
    c = _sphere()
    patches = sp.tile(c["points"], P=512)
    assert patches.shape[1] == 512 and len(patches) >= 6000 / 512
    assert np.unique(np.concatenate(patches)).size == 6000
    p = c["points"].astype(np.float64)
    d = np.linalg.norm(p[patches] - p[patches[:, :1]], axis=-1)
    assert (d[:, 0] == 0).all() and (np.diff(d, axis=1) >= -1e-6).all()
    assert all(len(set(row)) == 512 for row in patches)


def test_every_point_is_served_from_one_patch_its_deepest():
    c = _sphere()
    patches = sp.tile(c["points"], P=512)
    best = sp.serving_patch(c["points"], patches)
    assert (best >= 0).all()
    # the chosen patch holds the point, and no patch holding it has the point nearer its centre (relative to radius)
    p = c["points"].astype(np.float64)
    depth = np.full((len(patches), len(p)), np.inf)
    for k, row in enumerate(patches):
        d = np.linalg.norm(p[row] - p[row[0]], axis=1)
        depth[k, row] = d / d.max()
    assert np.isfinite(depth[best, np.arange(len(p))]).all()
    assert (depth[best, np.arange(len(p))] <= depth.min(axis=0) + 1e-9).all()


def test_patches_of_a_corrupted_cloud_with_their_weights():
    c = _sphere(20000)
    corruption = data.Corruption(noise=1.0, sparse=1.0, outliers=1.0, outlier_max=0.05)
    s = sp.ServerPatchSampler([c], P=512, seed=1, corruption=corruption, band_weight=0.25, pool=2, per_cloud=3)
    X, N, S, W = s.sample_weighted(9)  # three clouds' worth: the pool is refilled
    assert X.shape == (9, 512, 3) and W.shape == (9, 512)
    assert np.allclose(np.linalg.norm(N, axis=-1), 1, atol=1e-5)
    assert set(np.unique(W)) <= {0.0, 0.25, 1.0} and (W == 1).any() and (W == 0.25).any()
    # noisy points off the unit sphere, labels and normals of the clean point (rotated with it): the normal stays
    # close to the radial direction except for the stray points, which carry no loss
    radial = np.abs((X * N).sum(-1)) / np.linalg.norm(X, axis=-1)
    assert np.median(radial[W > 0]) > 0.999 and (W == 0).mean() < 0.06
    assert np.abs(np.linalg.norm(X, axis=-1)[W > 0] - 1).max() > 0.1 * c["h"]


def test_clean_patches_are_the_served_patches():
    c = _sphere()
    s = sp.ServerPatchSampler([c], P=512, seed=3, pool=1, per_cloud=100)
    t = s.open[0]
    # a clean cloud in a random pose: its tiling is that of the posed points, and each patch's weight-1 points are
    # the points it serves (every point in exactly one patch)
    served = np.zeros(len(c["points"]), int)
    for pid, row in enumerate(t["patches"]):
        served[row[t["best"][row] == pid]] += 1
    assert (served == 1).all()
    assert np.array_equal(sp.tile(t["x"], P=512), t["patches"])
