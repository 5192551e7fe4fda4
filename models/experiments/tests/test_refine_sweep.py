"""refine_sweep.py's filter is the one the binary serves (src/geometry/refine.rs), so its sweep measured the server."""
import os
import tempfile

import numpy as np
import pytest

import evaluate
import refine_sweep
import server_patches

if not server_patches.available():
    pytest.fail(f"{server_patches.BINARY} is missing: build it first (cargo build --release)", pytrace=False)

FANDISK = os.path.join(evaluate.REPO, "tests", "data", "fandisk-4k.xyz")


def test_the_sweeps_filter_is_the_served_one():
    points = np.loadtxt(FANDISK, dtype=np.float32)[:, :3]
    with tempfile.TemporaryDirectory() as work:
        served = lambda **kw: evaluate.predict_with_binary(server_patches.BINARY, evaluate.MODELS_DIR, "ga", points, 2,
                                                           work, **kw)[0]
        raw, filtered = served(refine_passes=0), served()
    copy = refine_sweep.refined(points.astype(np.float64), raw, *refine_sweep.GRID[0])
    agree = np.abs(np.sum(copy * filtered, 1))
    assert np.mean(agree > 1 - 1e-5) > 0.999, np.sort(agree)[:10]
    # and the filter did something: the served normals are not the networks' own
    assert np.mean(np.abs(np.sum(raw * filtered, 1)) < 1 - 1e-4) > 0.5


def test_exact_normals_at_an_edge_stay_exact():
    # a floor and a wall meeting at a right angle, each point with its face's normal
    u, v = np.meshgrid(np.linspace(0, 1, 30), np.linspace(0, 1, 30))
    floor = np.c_[u.ravel(), v.ravel(), np.zeros(u.size)]
    wall = np.c_[np.zeros(u.size), v.ravel(), u.ravel() + 1 / 30]
    points = np.r_[floor, wall]
    normals = np.r_[np.tile([0.0, 0.0, 1.0], (u.size, 1)), np.tile([-1.0, 0.0, 0.0], (u.size, 1))]
    out = refine_sweep.refined(points, normals, 32, 0.05, 2)
    np.testing.assert_allclose(out, normals, atol=1e-6)
