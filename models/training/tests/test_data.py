"""Labels, normals and patches on tiny synthetic meshes (no ABC files needed)."""
import numpy as np
import pytest

import data
import synth

m3 = pytest.importorskip("manifold3d")


def cube_edges_distance(p, half=0.5):
    # distance to the nearest of the 12 edges of the axis-aligned cube [-half, half]^3
    a = np.abs(p)
    d = []
    for i in range(3):
        j, k = [x for x in range(3) if x != i]
        d.append(np.hypot(a[:, j] - half, a[:, k] - half))
    return np.min(d, axis=0)


@pytest.fixture(scope="module")
def cube_cloud():
    mesh = synth.to_mesh_dict(m3.Manifold.cube([1, 1, 1], True))
    return mesh, data.make_cloud(mesh, 6000, seed=1)


def test_cube_sharp_edges_are_the_12_edges(cube_cloud):
    mesh, _ = cube_cloud
    v, e = mesh["v"], mesh["sharp_edges"]
    assert len(e) == 12
    # every sharp edge lies on two cube faces
    mid = 0.5 * (v[e[:, 0]] + v[e[:, 1]])
    assert np.all((np.isclose(np.abs(mid), 0.5)).sum(1) == 2)


def test_cube_labels_only_near_edges(cube_cloud):
    _, c = cube_cloud
    d = cube_edges_distance(c["points"].astype(np.float64))
    h = float(c["h"])
    assert c["sharp"].any() and not c["sharp"].all()
    assert np.all(d[c["sharp"]] <= h + 1e-6)
    assert np.all(d[~c["sharp"]] > h - 1e-6)


def test_cube_normals_equal_face_normals(cube_cloud):
    _, c = cube_cloud
    p, n = c["points"], c["normals"]
    ax = np.abs(n).argmax(1)
    assert np.allclose(np.abs(n).max(1), 1, atol=1e-5)
    on_face = np.abs(p[np.arange(len(p)), ax])
    assert np.allclose(on_face, 0.5, atol=1e-5)
    assert np.all(np.sign(n[np.arange(len(p)), ax]) == np.sign(p[np.arange(len(p)), ax]))


def test_abc_style_sharp_edges_from_curves():
    # unit cube with triangulated faces; the 12 edges are sharp curves of 2 vertices each
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    import trimesh
    f = trimesh.convex.convex_hull(v).faces
    curves = [np.array([a, b]) for a in range(8) for b in range(a + 1, 8)
              if np.abs(v[a] - v[b]).sum() == 1]
    e = data.sharp_edges_from_curves(f, curves, len(v))
    assert len(curves) == 12 and len(e) == 12  # face diagonals are excluded


def test_cylinder_normals():
    mesh = synth.to_mesh_dict(m3.Manifold.cylinder(1.0, 0.5, 0.5, 64, True))
    c = data.make_cloud(mesh, 6000, seed=2)
    p, n = c["points"].astype(np.float64), c["normals"].astype(np.float64)
    side = np.abs(p[:, 2]) < 0.5 - 1e-6
    cap = ~side
    radial = p[side].copy(); radial[:, 2] = 0
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip((n[side] * radial).sum(1), -1, 1))).max() < 3.0
    assert np.allclose(n[cap, 2], np.sign(p[cap, 2]), atol=1e-5)
    # sharp points only near the two rims
    rim_d = np.hypot(np.hypot(p[:, 0], p[:, 1]) - 0.5, np.abs(p[:, 2]) - 0.5)
    assert np.all(rim_d[c["sharp"]] <= float(c["h"]) * 1.1)


def test_patch_size_exactly_P(cube_cloud):
    _, c = cube_cloud
    s = data.PatchSampler([c], P=1024, seed=0)
    X, N, S = s.sample(3)
    assert X.shape == (3, 1024, 3) and N.shape == (3, 1024, 3) and S.shape == (3, 1024)
    from scipy.spatial import cKDTree
    idx = data.knn_patch(cKDTree(c["points"]), c["points"], 10, 1024)
    assert len(idx) == 1024 and len(np.unique(idx)) == 1024
    assert np.allclose(np.linalg.norm(N, axis=-1), 1, atol=1e-5)  # rotation keeps unit normals


def test_noise_is_sigma_times_h_off_the_clean_surface():
    # A flat square sampled on a grid: every clean point has z = 0, so z of a noisy patch is the noise itself.
    g = np.stack(np.meshgrid(np.arange(100.0), np.arange(100.0)), -1).reshape(-1, 2) * 0.01
    c = {"points": np.c_[g, np.zeros(len(g))].astype(np.float32), "normals": np.tile([0, 0, 1.0], (len(g), 1)),
         "sharp": np.zeros(len(g), bool), "h": 0.01}
    s = data.PatchSampler([c], P=1024, seed=0, rotate=False, corruption=data.Corruption(noise=1.0, noise_max=0.8))
    s.corruption.sigma_h = lambda rng: 0.5
    X, N, _ = s.sample(4)
    assert abs(X[..., 2].std() / 0.005 - 1) < 0.05
    assert np.allclose(N, [0, 0, 1])  # labels stay those of the clean surface


def test_thinned_patch_spans_a_wider_area_with_the_same_size(cube_cloud):
    _, c = cube_cloud
    full = data.PatchSampler([c], P=512, seed=0, rotate=False)
    thin = data.PatchSampler([c], P=512, seed=0, rotate=False, corruption=data.Corruption(sparse=1.0, min_keep=0.25))
    spread = lambda X: np.linalg.norm(X - X.mean(1, keepdims=True), axis=-1).max(-1).mean()  # noqa: E731
    Xf, Xt = full.sample(8)[0], thin.sample(8)[0]
    assert Xt.shape == Xf.shape and len(np.unique(Xt[0], axis=0)) == 512
    assert spread(Xt) > 1.1 * spread(Xf)


def _sphere(n=20000):
    i = np.arange(n) + 0.5
    phi, z = np.pi * (1 + 5 ** 0.5) * i, 1 - 2 * i / n
    p = np.c_[np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z]
    return {"points": p.astype(np.float32), "normals": p.copy(), "sharp": np.zeros(n, bool),
            "h": float(data.spacing(p))}


def test_a_view_sees_the_near_side_and_nothing_behind_it():
    c = _sphere()
    seen, rays, depth = data.seen_from(c["points"], c["normals"], c["h"], np.array([0.0, 0.0, 1.0]), 3.0)
    z = c["points"][:, 2]
    assert (z[seen] > 0).all(), "a point on the far side was seen"
    assert seen[z > 0.5].mean() > 0.95, "the cap facing the sensor is seen"
    assert np.allclose(np.linalg.norm(rays, axis=1), 1) and (depth > 1.9).all()
    # Two stacked sheets facing the sensor: the lower one is hidden where the upper one covers it.
    g = np.stack(np.meshgrid(np.arange(60.0), np.arange(60.0)), -1).reshape(-1, 2) * 0.01
    top, low = np.c_[g, np.full(len(g), 0.1)], np.c_[g + [0.3, 0.0], np.zeros(len(g))]
    p = np.r_[top, low]
    seen, _, _ = data.seen_from(p, np.tile([0, 0, 1.0], (len(p), 1)), 0.01, np.array([0.0, 0.0, 1.0]), 10.0)
    covered = (low[:, 0] >= 0.05) & (low[:, 0] <= 0.55)
    assert seen[: len(top)].all() and not seen[len(top):][covered].any() and seen[len(top):][low[:, 0] > 0.65].all()


def test_scan_patches_come_from_one_side_with_noise_along_the_rays():
    c = _sphere()
    s = data.PatchSampler([c], P=512, seed=0, rotate=False, corruption=data.Corruption(scan=1.0))
    X, N, _ = s.sample(6)
    for x, n in zip(X, N):
        # a patch of one view: no point faces away from the patch's mean normal (the sphere's far side is unseen)
        assert len(np.unique(x, axis=0)) == 512 and (n @ n.mean(0) > 0).all()
    # The same first patch with and without noise (sigma fixed, so no other draw changes): the displacements lie
    # along the sensor's rays, nearly parallel over a patch, where isotropic noise points every way.
    patches = []
    for sigma_h in (0.0, 0.5):
        s = data.PatchSampler([c], P=512, seed=3, rotate=False, corruption=data.Corruption(scan=1.0, noise=1.0))
        s.corruption.sigma_h = lambda rng, v=sigma_h: v
        patches.append(s.sample(1)[0][0])
    shift = (patches[1] - patches[0]).astype(np.float64)
    assert 0.3 * c["h"] < np.linalg.norm(shift, axis=1).mean() < 0.5 * c["h"]
    along = np.linalg.svd(shift, full_matrices=False)[2][0]
    cos = np.abs(shift @ along) / np.linalg.norm(shift, axis=1)
    assert np.median(cos) > 0.95, f"noise not along the rays: median |cos| {np.median(cos):.2f}"


def _square(n=100, h=0.01):
    g = np.stack(np.meshgrid(np.arange(float(n)), np.arange(float(n))), -1).reshape(-1, 2) * h
    return {"points": np.c_[g, np.zeros(len(g))].astype(np.float32), "normals": np.tile([0, 0, 1.0], (len(g), 1)),
            "sharp": np.zeros(len(g), bool), "h": h}


def test_outliers_are_moved_off_the_surface_and_carry_no_loss():
    c = _square()
    clean = data.PatchSampler([c], P=1024, seed=4, rotate=False).sample_weighted(1)
    stray = data.PatchSampler([c], P=1024, seed=4, rotate=False,
                              corruption=data.Corruption(outliers=1.0, outlier_max=0.05)).sample_weighted(1)
    moved = np.linalg.norm(stray[0][0] - clean[0][0], axis=1)
    out = moved > 0
    assert 0 < out.sum() <= 0.05 * 1024 + 1
    assert (moved[out] >= 0.01 - 1e-6).all() and (moved[out] <= 0.08 + 1e-6).all()  # 1-8 h
    assert (stray[3][0][out] == 0).all() and (stray[3][0][~out] == 1).all()
    assert (clean[3] == 1).all()


def test_the_band_beyond_the_cell_is_the_patch_points_farthest_from_its_seed():
    c = _square()
    X, _, _, W = data.PatchSampler([c], P=512, seed=2, rotate=False, band_weight=0.25).sample_weighted(3)
    cell = int(np.ceil(0.78 * 512))
    for x, w in zip(X.astype(np.float64), W):
        assert (w == 1).sum() == cell and (w == 0.25).sum() == 512 - cell
        # the seed is a patch point; its `cell` nearest patch points are exactly the weight-1 points
        d = ((x[:, None] - x[None]) ** 2).sum(-1)
        inner = w == 1
        assert any(set(np.argsort(row, kind="stable")[:cell]) == set(np.flatnonzero(inner)) for row in d)


def test_uneven_thinning_varies_the_density_across_a_patch():
    from scipy.spatial import cKDTree
    c = _square(200)

    def density_change_across(uneven):
        """Median over patches of how much the log local spacing changes across a patch's width (linear fit)."""
        s = data.PatchSampler([c], P=512, seed=0, rotate=False,
                              corruption=data.Corruption(sparse=1.0, uneven=uneven))
        s.corruption.keep_fraction = lambda rng: 0.3
        change = []
        for x in s.sample(8)[0].astype(np.float64):
            log_spacing = np.log(cKDTree(x).query(x, k=9)[0][:, -1])
            xy = x[:, :2] - x[:, :2].mean(0)
            inner = np.linalg.norm(xy, axis=1) < 0.7 * np.linalg.norm(xy, axis=1).max()
            A = np.c_[xy[inner], np.ones(inner.sum())]
            slope = np.linalg.lstsq(A, log_spacing[inner], rcond=None)[0][:2]
            change.append(np.linalg.norm(slope) * 2 * np.linalg.norm(xy, axis=1).max())
        return np.median(change)

    even, uneven = density_change_across(0.0), density_change_across(1.0)
    assert uneven > 0.5 and uneven > 2.5 * even, (even, uneven)
