"""B-rep ground truth against closed-form geometry, the part generator's determinism, and one real STEP part."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

import brep
import brep_parts as bp
from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut
from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeVertex
from OCP.BRepClass3d import BRepClass3d_SolidClassifier
from OCP.BRepExtrema import BRepExtrema_DistShapeShape
from OCP.BRepFilletAPI import BRepFilletAPI_MakeChamfer, BRepFilletAPI_MakeFillet
from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox, BRepPrimAPI_MakeCylinder
from OCP.TopAbs import TopAbs_EDGE, TopAbs_IN, TopAbs_OUT
from OCP.TopoDS import TopoDS
from OCP.gp import gp_Pnt

L, W, H = 2.0, 1.0, 1.0  # box [0,L] x [0,W] x [0,H]
R_FILLET = 0.25           # on the vertical edge x=L, y=W
D_CHAMFER = 0.2           # on the vertical edge x=0, y=0


def vertical_edge(shape, x, y):
    for e in bp.sub_shapes(shape, TopAbs_EDGE):
        lo, hi = bp.bbox(e)
        if np.allclose(lo[:2], [x, y], atol=1e-6) and np.allclose(hi[:2], [x, y], atol=1e-6):
            return TopoDS.Edge(e)
    raise LookupError((x, y))


def filleted_chamfered_box():
    s = BRepPrimAPI_MakeBox(L, W, H).Shape()
    mk = BRepFilletAPI_MakeFillet(s)
    mk.Add(R_FILLET, vertical_edge(s, L, W))
    s = mk.Shape()
    mk = BRepFilletAPI_MakeChamfer(s)
    mk.Add(D_CHAMFER, vertical_edge(s, 0.0, 0.0))
    return mk.Shape()


def dense_sharp_edges(step=2e-4):
    """The box's sharp edges after the blends, densely sampled: at z=0 and z=H the closed outline
    (d,0)-(L,0)-(L,W-r)-arc-(L-r,W)-(0,W)-(0,d)-(d,0) (every edge of it meets the cap at 90 degrees), and the
    vertical edges at (L,0), (0,W) (90 degrees) and at (d,0), (0,d) (the chamfer's 45-degree edges). The
    fillet's two tangent lines (x=L-r, y=W and x=L, y=W-r) are not sharp."""
    r, d = R_FILLET, D_CHAMFER

    def seg(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = int(np.ceil(np.linalg.norm(b - a) / step)) + 1
        return a + np.linspace(0, 1, n)[:, None] * (b - a)

    out = []
    for z in (0.0, H):
        t = np.linspace(0, np.pi / 2, int(np.ceil(r * np.pi / 2 / step)) + 1)
        arc = np.stack([L - r + r * np.cos(t), W - r + r * np.sin(t), np.full_like(t, z)], 1)
        out += [seg((d, 0, z), (L, 0, z)), seg((L, 0, z), (L, W - r, z)), arc, seg((L - r, W, z), (0, W, z)),
                seg((0, W, z), (0, d, z)), seg((0, d, z), (d, 0, z))]
    for x, y in ((L, 0), (0, W), (d, 0), (0, d)):
        out.append(seg((x, y, 0), (x, y, H)))
    return np.concatenate(out)


def analytic_surfaces(p):
    """Residual of each point to each face of the blended box (inf outside the face's extent) and that face's
    outward normal at the point."""
    r, d = R_FILLET, D_CHAMFER
    x, y, z = p.T
    inf = np.inf
    res, nrm = [], []

    def plane(dist, inside, n):
        res.append(np.where(inside, np.abs(dist), inf))
        nrm.append(np.broadcast_to(np.asarray(n, float), p.shape))

    plane(x, (y > d) & (y < W), (-1, 0, 0))
    plane(x - L, y < W - r, (1, 0, 0))
    plane(y, (x > d) & (x < L), (0, -1, 0))
    plane(y - W, x < L - r, (0, 1, 0))
    plane(z, np.ones(len(p), bool), (0, 0, -1))
    plane(z - H, np.ones(len(p), bool), (0, 0, 1))
    plane((x + y - d) / np.sqrt(2), (x < d) & (y < d), np.array([-1, -1, 0]) / np.sqrt(2))
    cx, cy = x - (L - r), y - (W - r)
    rho = np.hypot(cx, cy)
    res.append(np.where((cx > 0) & (cy > 0), np.abs(rho - r), inf))
    nrm.append(np.stack([cx / np.maximum(rho, 1e-12), cy / np.maximum(rho, 1e-12), np.zeros_like(rho)], 1))
    return np.stack(res, 1), np.stack(nrm, 1)


@pytest.fixture(scope="module")
def blended_box():
    c = brep.sample_shape(filleted_chamfered_box(), 6000, seed=3)
    return {k: (v.astype(np.float64) if k in ("points", "normals") else v) for k, v in c.items()}


def test_blended_box_points_on_surface_and_normals_exact(blended_box):
    p, n = blended_box["points"], blended_box["normals"]
    res, nrm = analytic_surfaces(p)
    k = res.argmin(1)
    assert res[np.arange(len(p)), k].max() < 1e-5  # float32 storage of coordinates ~2 units in size
    assert np.abs(n - nrm[np.arange(len(p)), k]).max() < 1e-5
    # every face of the blended box got samples, in proportion to its area (fillet: r*pi/2*H)
    frac_fillet = (k == 7).mean()
    r, d = R_FILLET, D_CHAMFER
    caps = 2 * (L * W - r * r * (1 - np.pi / 4) - d * d / 2)
    sides = H * ((W - d) + (W - r) + (L - d) + (L - r) + d * np.sqrt(2) + r * np.pi / 2)
    area = caps + sides
    assert set(k) == set(range(8))
    assert abs(frac_fillet - r * np.pi / 2 * H / area) < 0.01


def test_blended_box_sharp_labels_match_closed_form(blended_box):
    p, h = blended_box["points"], float(blended_box["h"])
    dist = cKDTree(dense_sharp_edges()).query(p)[0]
    clear = np.abs(dist - h) > 0.01 * h  # the kernel's polyline of curved edges is within ~1e-4 h of the arc
    assert clear.mean() > 0.95
    assert np.array_equal(blended_box["sharp"][clear], (dist <= h)[clear])
    # the fillet is tangent to both its planes: none of its points, nor the planes' points beside its tangent
    # lines, are sharp, unless they are near the top and bottom outlines
    res, _ = analytic_surfaces(p)
    z = p[:, 2]
    on_fillet = (res.argmin(1) == 7) & (z > 1.5 * h) & (z < H - 1.5 * h)
    near_tangent = (np.minimum(np.hypot(p[:, 0] - (L - R_FILLET), p[:, 1] - W),
                               np.hypot(p[:, 0] - L, p[:, 1] - (W - R_FILLET))) < h) & (dist > 1.5 * h)
    assert on_fillet.sum() > 50 and near_tangent.sum() > 10
    assert not blended_box["sharp"][on_fillet].any()
    assert not blended_box["sharp"][near_tangent].any()
    # the untouched 90-degree edges are sharp along their whole length
    on_far_edge = np.hypot(p[:, 0] - L, p[:, 1]) < 0.9 * h  # vertical edge x=L, y=0
    assert on_far_edge.sum() > 10 and blended_box["sharp"][on_far_edge].all()


def test_outward_normals_per_face_box_and_cylinder(blended_box):
    cyl = brep.sample_shape(BRepPrimAPI_MakeCylinder(0.5, 1.5).Shape(), 4000, seed=1)
    for c in (blended_box, cyl):
        p, n = c["points"].astype(np.float64), c["normals"].astype(np.float64)
        centroid = p.mean(0)
        faces = np.unique(c["face"])
        assert len(faces) == int(c["n_faces"])
        for f in faces:
            m = c["face"] == f
            assert np.mean(np.sum(n[m] * (p[m] - centroid), 1)) > 0, f
    # cylinder: side normals are radial, caps +-z, and only the two rims are sharp
    p, n = cyl["points"].astype(np.float64), cyl["normals"].astype(np.float64)
    side = (p[:, 2] > 1e-6) & (p[:, 2] < 1.5 - 1e-6)
    radial = p[side, :2] / np.linalg.norm(p[side, :2], axis=1, keepdims=True)
    assert np.abs(n[side, :2] - radial).max() < 1e-5 and np.abs(n[side, 2]).max() < 1e-5
    assert np.allclose(n[~side, 2], np.where(p[~side, 2] > 0.75, 1.0, -1.0), atol=1e-6)
    rim = np.hypot(np.hypot(p[:, 0], p[:, 1]) - 0.5, np.minimum(p[:, 2], 1.5 - p[:, 2]))
    h = float(cyl["h"])
    clear = np.abs(rim - h) > 0.01 * h
    assert np.array_equal(cyl["sharp"][clear], (rim <= h)[clear])


def test_hole_normals_point_into_the_hole():
    # the wall of a through hole faces the hole's axis: the material is outside it
    box = BRepPrimAPI_MakeBox(gp_Pnt(-1, -1, 0), 2, 2, 0.5).Shape()
    hole = BRepPrimAPI_MakeCylinder(0.3, 2.0).Shape()
    s = BRepAlgoAPI_Cut(box, bp.translated(hole, (0, 0, -0.5))).Shape()
    c = brep.sample_shape(s, 5000, seed=2)
    p, n = c["points"].astype(np.float64), c["normals"].astype(np.float64)
    wall = np.abs(np.hypot(p[:, 0], p[:, 1]) - 0.3) < 1e-5
    assert wall.sum() > 100
    inward = -p[wall, :2] / np.linalg.norm(p[wall, :2], axis=1, keepdims=True)
    assert np.abs(n[wall, :2] - inward).max() < 1e-5
    # samples are trimmed by the exact face boundary, not the triangulation's chords: none of the plate's top or
    # bottom points lies over the hole
    caps = (np.abs(p[:, 2]) < 1e-6) | (np.abs(p[:, 2] - 0.5) < 1e-6)
    assert caps.sum() > 1000 and np.hypot(p[caps, 0], p[caps, 1]).min() > 0.3 - 1e-6


def outside_inside(shape, p, n, eps):
    """Fraction of points with p + eps n outside the solid and p - eps n inside it."""
    ok = 0
    for q, m in zip(p, n):
        out = BRepClass3d_SolidClassifier(shape, gp_Pnt(*(q + eps * m)), 1e-9).State()
        inn = BRepClass3d_SolidClassifier(shape, gp_Pnt(*(q - eps * m)), 1e-9).State()
        ok += out == TopAbs_OUT and inn == TopAbs_IN
    return ok / len(p)


def test_generator_is_deterministic_and_outward():
    a = bp.make_cloud(7, n=2000)
    b = bp.make_cloud(7, n=2000)
    assert set(a) == set(b)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    other = bp.make_cloud(8, n=2000)
    assert other["points"].shape != a["points"].shape or not np.array_equal(other["points"], a["points"])
    # a generated part is one valid solid whose sampled normals point out of it
    shape, _, _ = bp.make_part(7)
    assert bp.is_good(shape)
    rng = np.random.default_rng(0)
    i = rng.choice(np.flatnonzero(~a["sharp"]), 60, replace=False)
    size = np.linalg.norm(np.ptp(a["points"], 0))
    assert outside_inside(shape, a["points"][i].astype(np.float64), a["normals"][i].astype(np.float64),
                          1e-4 * size) >= 0.95


def test_step_part_points_on_surface_and_outward():
    shape = brep.read_step(brep.step_paths()["00142541"])
    c = brep.sample_shape(shape, 3000, seed=0)
    p, n = c["points"].astype(np.float64), c["normals"].astype(np.float64)
    assert len(p) > 2800 and np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    size = brep.bbox_diagonal(shape)
    for q in p[::100]:
        d = BRepExtrema_DistShapeShape(BRepBuilderAPI_MakeVertex(gp_Pnt(*q)).Vertex(), shape)
        assert d.IsDone() and d.Value() < 1e-6 * size
    i = np.flatnonzero(~c["sharp"])[::50]
    assert outside_inside(shape, p[i], n[i], 1e-4 * size) >= 0.95
    assert 0 < c["sharp"].mean() < 0.5


def test_pool_clouds_feed_the_patch_sampler(tmp_path):
    import brep_pool
    import data
    clouds = brep_pool.load_split("val", seeds=[4, 5, 10], real=False, n=1500, out=str(tmp_path))
    assert len(clouds) == 2  # seed 5 is a test seed
    assert bp.cached_seeds("val", 1500, str(tmp_path)) == [4, 10]
    for c in clouds:
        assert c["points"].dtype == np.float32 and c["normals"].shape == c["points"].shape
        assert c["sharp"].dtype == bool and float(c["h"]) > 0
    X, N, S = data.PatchSampler(clouds, P=512, seed=0).sample(3)
    assert X.shape == (3, 512, 3) and S.shape == (3, 512)
    assert np.allclose(np.linalg.norm(N, axis=-1), 1, atol=1e-5)
    assert brep_pool.real_ids("val") == [] and len(brep_pool.real_ids("test")) == 13


def test_real_step_parts_are_not_the_abc_meshes():
    import data
    ids = set(brep.step_paths())
    assert len(ids) == 81
    assert not ids & set(data.TRAIN_IDS + data.VAL_IDS)
    # copies of one geometry under several ids share a split, so no held-out part is trained on
    for copy, orig in brep.SAME_GEOMETRY.items():
        assert copy in ids and orig in ids and brep.step_split(copy) == brep.step_split(orig)
    assert brep.step_split("00108351") == "test"  # the copy of held-out 00103459


@pytest.mark.parametrize("deg", [12.0, 28.0])
def test_dihedral_threshold(deg):
    # a prism whose top has a crease of `deg` degrees along the vertical line x=1, y=1 (faces y=1 and a plane
    # tilted by deg): its points are sharp iff deg > brep.SHARP_DEG
    t = np.tan(np.radians(deg))
    pts = [(0, 0), (2, 0), (2, 1), (1, 1), (0, 1 + t)]
    wire = bp.wire_from_segments([("line", pts[i], pts[(i + 1) % 5]) for i in range(5)])
    c = brep.sample_shape(bp.prism(wire, 1.0), 4000, seed=5)
    p, h = c["points"].astype(np.float64), float(c["h"])
    crease = (np.hypot(p[:, 0] - 1, p[:, 1] - 1) < 0.8 * h) & (p[:, 2] > 2 * h) & (p[:, 2] < 1 - 2 * h)
    assert crease.sum() > 5
    assert c["sharp"][crease].all() == (deg > brep.SHARP_DEG)
    assert c["sharp"][crease].any() == (deg > brep.SHARP_DEG)


def test_thickened_profile_mitres_the_bend():
    import brep_sheets
    outline, off, nrm = brep_sheets.thickened(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), 0.1)
    # an L turning left: the offset side is the inside, its corner t in from both flanges
    assert np.allclose(off, [[0.0, 0.1], [0.9, 0.1], [0.9, 1.0]])
    assert np.allclose(nrm, [[0.0, 1.0], [-1.0, 0.0]])
    assert len(outline) == 6


def test_sheet_part_is_thin_valid_and_outward():
    import re
    a = bp.make_cloud(0, n=3000, family="sheets")
    b = bp.make_cloud(0, n=3000, family="sheets")
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    shape, log, _ = bp.make_part(0, family="sheets")
    assert bp.is_good(shape) and log[0].startswith("sheet(")
    t = float(re.search(r"t=([0-9.]+)=", log[0]).group(1))
    # across a flat flange, the nearest opposite-facing point lies t away along the normal
    p, n = a["points"].astype(np.float64), a["normals"].astype(np.float64)
    from scipy.spatial import cKDTree
    d, idx = cKDTree(p).query(p, k=40)
    across = []
    for i in np.flatnonzero(~a["sharp"])[::10]:
        opp = idx[i][n[idx[i]] @ n[i] < -0.99]
        if len(opp):
            across.append(np.min(np.abs((p[opp] - p[i]) @ n[i])))
    assert len(across) > 50 and abs(np.median(across) - t) < 0.02 * t
    i = np.random.default_rng(0).choice(np.flatnonzero(~a["sharp"]), 60, replace=False)
    assert outside_inside(shape, p[i], n[i], 0.05 * t) >= 0.95
