"""The evaluation: the scan condition (what one scanner view of a closed part sees), smooth points, thin walls."""
import numpy as np
import pytest

import data
import evaluate
import synth

m3 = pytest.importorskip("manifold3d")


def test_single_view_scan_sees_only_the_faces_towards_the_sensor():
    mesh = synth.to_mesh_dict(m3.Manifold.cube([1, 1, 1], True))
    c = data.make_cloud(mesh, 6000, seed=1)
    s = evaluate.single_view_scan(c, "7", sigma_h=0.0)
    # the sensor is above the horizon: the top face is seen, the bottom face never
    assert (s["normals"][:, 2] > 0.9).sum() > 0.8 * (c["normals"][:, 2] > 0.9).sum()
    assert not (s["normals"][:, 2] < -0.9).any()
    # a convex part: at most three faces of the cube face one viewpoint, so about half the points are missing
    faces = {tuple(np.round(n).astype(int)) for n in s["normals"][np.abs(s["normals"]).max(1) > 0.99]}
    assert 2 <= len(faces) <= 3 and len(s["points"]) < 0.6 * len(c["points"])
    assert len(s["sharp"]) == len(s["points"])


def test_scan_noise_runs_along_the_line_of_sight():
    mesh = synth.to_mesh_dict(m3.Manifold.cube([1, 1, 1], True))
    c = data.make_cloud(mesh, 6000, seed=1)
    clean = evaluate.single_view_scan(c, "7", sigma_h=0.0)
    noisy = evaluate.single_view_scan(c, "7", sigma_h=0.5)
    moved = (noisy["points"] - clean["points"]).astype(np.float64)
    length = np.linalg.norm(moved, axis=1)
    assert abs(np.median(length) / (0.5 * c["h"]) - 0.674) < 0.1  # |N(0, sigma)| has median 0.674 sigma
    # every point moved along its ray; the rays of a sensor 3 radii away are within ~20 degrees of their mean
    direction = moved / length[:, None]
    axis = np.linalg.svd(direction, full_matrices=False)[2][0]
    assert np.abs(direction @ axis).min() > 0.9


def test_smooth_points_lie_beyond_four_spacings_of_every_sharp_point():
    x = np.arange(-10.0, 10.5, 0.5)
    points = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    sharp = np.isin(x, [-6.0, 3.0])
    dist_h = evaluate.sharp_distance_h(points, sharp, h=0.5)
    assert np.allclose(dist_h, np.minimum(np.abs(x + 6.0), np.abs(x - 3.0)) / 0.5)
    assert evaluate.sharp_distance_h(points, np.zeros_like(sharp), h=1.0) is None
    smooth = evaluate.sharp_distance_h(points, sharp, h=1.0) > evaluate.SMOOTH_H
    m = evaluate.normal_metrics(np.tile([0.0, 0.0, 1.0], (len(x), 1)), np.tile([0.0, 1.0, 0.0], (len(x), 1)), sharp,
                                smooth)
    assert m["ang_loss_smooth"] == 1.0 and np.isclose(m["smooth_fraction"], smooth.mean())


def _plane_cloud(n=4000, seed=3):
    rng = np.random.default_rng(seed)
    p = np.concatenate([rng.uniform(-1, 1, (n, 2)), np.zeros((n, 1))], 1).astype(np.float32)
    return {"points": p, "normals": np.tile(np.float32([0, 0, 1]), (n, 1)), "sharp": np.zeros(n, bool),
            "h": np.float64(2 / np.sqrt(n))}


def test_strays_leave_the_surface_by_one_to_eight_spacings_and_are_marked():
    c = _plane_cloud()
    s = evaluate.with_strays(c, "5")
    moved = np.linalg.norm(s["points"] - c["points"], axis=1)
    assert s["stray"].sum() == round(evaluate.STRAY_FRACTION * len(c["points"]))
    assert np.all(moved[~s["stray"]] == 0)
    h = float(c["h"])
    assert np.all((moved[s["stray"]] >= h * (1 - 1e-5)) & (moved[s["stray"]] <= 8 * h * (1 + 1e-5)))
    assert np.array_equal(s["clean_points"], c["points"])


def test_uneven_thinning_keeps_full_density_at_one_end_and_a_twentieth_at_the_other():
    c = _plane_cloud(40000)
    u = evaluate.unevenly_thinned(c, "5")
    assert len(u["normals"]) == len(u["points"]) < len(c["points"]) / 2
    rng = np.random.default_rng(5)  # the direction the thinning drew
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    t_all, t = c["points"].astype(np.float64) @ d, u["points"].astype(np.float64) @ d
    span = np.ptp(t_all)
    dense_end, sparse_end = t_all > t_all.max() - 0.05 * span, t_all < t_all.min() + 0.05 * span
    kept_dense = (t > t_all.max() - 0.05 * span).sum() / dense_end.sum()
    kept_sparse = (t < t_all.min() + 0.05 * span).sum() / sparse_end.sum()
    assert kept_dense > 0.8 and kept_sparse < 0.1


def test_false_positives_are_counted_in_their_distance_band():
    x = np.arange(0.0, 10.0, 0.5)
    points = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    gt = x == 0.0
    dist_h = evaluate.sharp_distance_h(points, gt, h=1.0)
    pred = gt | np.isin(x, [1.0, 6.0, 7.0])  # one false positive at the edge, two on the smooth part
    m = evaluate.sharp_metrics(pred, gt, dist_h)
    assert m["tpr"] == 1.0
    assert np.isclose(m["fpr_edge"], 1 / 4)  # 0.5, 1, 1.5, 2
    assert m["fpr_near"] == 0.0
    assert np.isclose(m["fpr_smooth"], 2 / 11)  # 4.5, 5, ..., 9.5


@pytest.mark.parametrize("gap_h, thin", [(2.0, True), (5.0, False)])
def test_thin_walls_are_two_opposite_sides_within_three_spacings(gap_h, thin):
    # a plate of two parallel grids 1 apart (h = 1), facing away from each other, gap_h apart
    g = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2)
    top = np.c_[g, np.full(len(g), gap_h)]
    bottom = np.c_[g, np.zeros(len(g))]
    points = np.r_[top, bottom]
    normals = np.r_[np.tile([0, 0, 1.0], (len(g), 1)), np.tile([0, 0, -1.0], (len(g), 1))]
    mask = evaluate.thin_wall_mask(points, normals, 1.0)
    assert mask.all() if thin else not mask.any()
    # the thin-wall false-positive rate counts smooth, non-sharp thin points only
    gt = np.zeros(len(points), bool)
    pred = np.zeros(len(points), bool); pred[:40] = True
    m = evaluate.sharp_metrics(pred, gt, np.full(len(points), 10.0), mask)
    assert m.get("fpr_thin") == (pytest.approx(40 / len(points)) if thin else None)


def test_an_evaluation_set_without_clouds_stops_with_the_command_that_builds_them(monkeypatch):
    monkeypatch.setattr(synth, "load_split", lambda split: [])
    with pytest.raises(SystemExit, match="synth.py --n 60"):
        evaluate.evaluation_set("synth-test", "clean", 16384)
