"""B-rep ground truth: even samples on the exact faces of an OpenCASCADE shape, exact normals, sharp labels.

Kernel: OpenCASCADE through the OCP bindings (`cadquery-ocp-novtk` on PyPI, pinned in requirements.txt).

Recipe (id in BREP_RECIPE):
- Placement: each face is triangulated (BRepMesh, linear deflection 1e-3 x the bounding-box diagonal) only to
  *place* samples: 4 x n area-weighted samples on the triangles, each sample's (u, v) the barycentric
  interpolation of its triangle's UV nodes. Samples in triangles on a face's border are kept only if (u, v) is
  inside the trimmed face's UV boundary (its edges' pcurves traced at <= h/4). Point and normal are evaluated on
  the exact surface at (u, v), and greedy Poisson-disk elimination on those exact points (data.py's, radius tuned
  to ~n points) makes the cloud even.
- Normal: D1U x D1V of the surface at (u, v), flipped when the face is REVERSED, so it points out of a solid.
- Sharp: an edge sample is sharp when the angle between the normals of its two faces there exceeds SHARP_DEG
  (20 degrees: on the 16 ABC meshes, whose `sharp: true` flags data.py uses, every threshold from 10 to 25 degrees
  reproduces ABC's per-curve flags best, see ../experiments/brep_threshold.py; synth.py uses 30). Tangent (G1)
  fillet edges, seams (an edge with one face on both sides) and degenerated edges are never sharp, and neither are free
  edges of an open shell (one face only: no dihedral angle). A point is sharp when its distance to the polyline
  through the sharp edge samples (spacing <= h/4) is <= h, h = mean nearest-neighbour spacing of the cloud
  (data.py's rule).
"""
from __future__ import annotations

import glob
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import data  # noqa: E402

from OCP.BRep import BRep_Tool  # noqa: E402
from OCP.BRepAdaptor import BRepAdaptor_Curve, BRepAdaptor_Curve2d, BRepAdaptor_Surface  # noqa: E402
from OCP.BRepBndLib import BRepBndLib  # noqa: E402
from OCP.BRepMesh import BRepMesh_IncrementalMesh  # noqa: E402
from OCP.Bnd import Bnd_Box  # noqa: E402
from OCP.BRepTools import BRepTools  # noqa: E402
from OCP.GCPnts import GCPnts_AbscissaPoint, GCPnts_QuasiUniformAbscissa  # noqa: E402
from OCP.IFSelect import IFSelect_RetDone  # noqa: E402
from OCP.STEPControl import STEPControl_Reader  # noqa: E402
from OCP.ShapeAnalysis import ShapeAnalysis_Surface  # noqa: E402
from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE, TopAbs_REVERSED  # noqa: E402
from OCP.TopExp import TopExp, TopExp_Explorer  # noqa: E402
from OCP.TopLoc import TopLoc_Location  # noqa: E402
from OCP.TopoDS import TopoDS  # noqa: E402
from OCP.collections import IndexedDataMap_TopoDS_Shape_List_TopoDS_Shape_TopTools_ShapeMapHasher as _EdgeFaces  # noqa
from OCP.collections import IndexedMap_TopoDS_Shape_TopTools_ShapeMapHasher as _ShapeMap  # noqa: E402
from OCP.gp import gp_Pnt, gp_Pnt2d, gp_Vec  # noqa: E402

SHARP_DEG = 20.0
N_POINTS = 32768
OVERSAMPLE = 4
MESH_DEFLECTION = 1e-3
COARSE_DEFLECTION = 1e-2  # x bounding-box diagonal: fine enough that area weights and UV interpolation are close
BREP_RECIPE = "brep-even-uvexact-h1nn-sharp20-v1"
BREP_DIR = os.path.join(data.CACHE_DIR, "brep")
STEP_DIR = os.path.join(data.SHARED_DATA, "abc_step")


# ----------------------------------------------------------------------------------------- reading
def read_step(path):
    """The whole STEP file as one shape (a compound when it holds several bodies)."""
    r = STEPControl_Reader()
    if r.ReadFile(path) != IFSelect_RetDone:
        raise IOError(f"cannot read STEP file {path}")
    r.TransferRoots()
    shape = r.OneShape()
    if shape.IsNull():
        raise IOError(f"no shape in STEP file {path}")
    return shape


def faces_of(shape):
    m = _ShapeMap()
    TopExp.MapShapes_s(shape, TopAbs_FACE, m)
    return [TopoDS.Face(m.FindKey(i)) for i in range(1, m.Size() + 1)]


def bbox_diagonal(shape):
    b = Bnd_Box()
    BRepBndLib.Add_s(shape, b)
    return float(np.sqrt(b.SquareExtent()))


# ----------------------------------------------------------------------------------------- placement mesh
def _border_triangles(t):
    """Triangles with an edge that no other triangle of the face shares (the face's boundary, or a seam)."""
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, inv, cnt = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    return (cnt[inv.ravel()] == 1).reshape(3, -1).any(0)


def placement_mesh(shape, faces, deflection):
    """Triangle soup of all faces: 3D nodes [V,3], UV nodes [V,2], triangles [F,3], face index per triangle [F],
    border flag per triangle [F]."""
    BRepTools.Clean_s(shape)
    BRepMesh_IncrementalMesh(shape, deflection, False, 0.25, False)
    V, UV, T, FI, B = [], [], [], [], []
    base = 0
    for fi, face in enumerate(faces):
        loc = TopLoc_Location()
        tri = BRep_Tool.Triangulation_s(face, loc)
        if tri is None or tri.NbTriangles() == 0 or not tri.HasUVNodes():
            continue
        n = tri.NbNodes()
        uv = np.array([tri.UVNode(i).Coord() for i in range(1, n + 1)], np.float64)
        trsf = loc.Transformation()
        v = np.array([tri.Node(i).Transformed(trsf).Coord() for i in range(1, n + 1)], np.float64)
        t = np.array([tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)], np.int64) - 1
        V.append(v); UV.append(uv); T.append(t + base); FI.append(np.full(len(t), fi)); B.append(_border_triangles(t))
        base += n
    if not T:
        raise ValueError("shape has no triangulated face")
    return np.concatenate(V), np.concatenate(UV), np.concatenate(T), np.concatenate(FI), np.concatenate(B)


def face_uv_boundary(face, step):
    """The face's boundary in its UV domain as segments [K,2,2]: every edge of its wires (seams twice, once per
    side) through its pcurve, at <= step in 3D; None when an edge has no pcurve."""
    segs = []
    ex = TopExp_Explorer(face, TopAbs_EDGE)
    while ex.More():
        e = TopoDS.Edge(ex.Current())
        ex.Next()
        if BRep_Tool.CurveOnSurface_s(e, face, 0.0, 0.0) is None:
            return None
        c2 = BRepAdaptor_Curve2d(e, face)
        if BRep_Tool.Degenerated_s(e):
            k = 8
        else:
            k = int(min(5000, max(8, np.ceil(GCPnts_AbscissaPoint.Length_s(BRepAdaptor_Curve(e)) / step) + 1)))
        ts = np.linspace(c2.FirstParameter(), c2.LastParameter(), k)
        q = np.array([c2.Value(t).Coord() for t in ts])
        segs.append(np.stack([q[:-1], q[1:]], 1))
    return np.concatenate(segs) if segs else None


def _odd_crossings(uv, segs, chunk=2048):
    (x0, y0), (x1, y1) = segs[:, 0].T, segs[:, 1].T
    out = np.empty(len(uv), bool)
    for a in range(0, len(uv), chunk):
        px, py = uv[a:a + chunk, 0:1], uv[a:a + chunk, 1:2]
        straddle = (y0 > py) != (y1 > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
        out[a:a + chunk] = (straddle & (px < xc)).sum(1) % 2 == 1
    return out


def inside_polygon(uv, segs, bands=64):
    """Even-odd rule: a horizontal ray from each point crosses the boundary segments an odd number of times.
    Points and segments are binned in horizontal bands, since only segments spanning a point's v can cross."""
    ylo, yhi = np.minimum(segs[:, 0, 1], segs[:, 1, 1]), np.maximum(segs[:, 0, 1], segs[:, 1, 1])
    edges = np.linspace(min(ylo.min(), uv[:, 1].min()), max(yhi.max(), uv[:, 1].max()), bands + 1)
    band = lambda y: np.clip(np.searchsorted(edges, y, "right") - 1, 0, bands - 1)  # noqa: E731
    pb, s0, s1 = band(uv[:, 1]), band(ylo), band(yhi)
    out = np.zeros(len(uv), bool)
    for b in np.unique(pb):
        m = pb == b
        sb = segs[(s0 <= b) & (s1 >= b)]
        if len(sb):
            out[m] = _odd_crossings(uv[m], sb)
    return out


def inside_faces(faces, face_idx, uv, step):
    """Whether each (u, v) lies in its trimmed face. A face whose boundary cannot be traced, or that would lose
    more than 5% of its samples (a UV domain the trace does not close), keeps all: the triangulation already
    lies within a deflection of the face."""
    out = np.ones(len(uv), bool)
    for fi in np.unique(face_idx):
        segs = face_uv_boundary(faces[fi], step)
        if segs is None:
            continue
        i = np.flatnonzero(face_idx == fi)
        inside = inside_polygon(uv[i], segs)
        if inside.mean() > 0.95:
            out[i] = inside
    return out


def even_subset(points, area, n_target, rng):
    """Indices of a Poisson-disk subset of ~n_target points (data.sample_even's elimination, on exact points)."""
    r = np.sqrt(0.7 * area / n_target)
    for _ in range(4):
        keep = data._poisson_eliminate(points, r, rng)
        ratio = len(keep) / n_target
        if 0.97 < ratio < 1.03:
            break
        r *= np.sqrt(ratio)
    return keep


def _face_normal(surf, reversed_, u, v, p, du, dv):
    surf.D1(u, v, p, du, dv)
    n = du.Crossed(dv)
    m = n.Magnitude()
    if m < 1e-14:
        return None
    s = -1.0 / m if reversed_ else 1.0 / m
    return (n.X() * s, n.Y() * s, n.Z() * s)


def evaluate_on_faces(faces, face_idx, uv, uv_fallback):
    """Exact points and outward unit normals at (u, v) on faces[face_idx]. Where the surface is singular
    (a cone apex, a sphere pole) the normal is taken a little toward uv_fallback (the triangle's centroid)."""
    pts = np.empty((len(uv), 3))
    nrm = np.empty((len(uv), 3))
    p, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
    for fi in np.unique(face_idx):
        face = faces[fi]
        surf = BRepAdaptor_Surface(face)
        rev = face.Orientation() == TopAbs_REVERSED
        for i in np.flatnonzero(face_idx == fi):
            u, v = uv[i]
            n = _face_normal(surf, rev, u, v, p, du, dv)
            pts[i] = p.Coord()
            for w in (0.01, 0.1, 0.5):
                if n is not None:
                    break
                q = (1 - w) * uv[i] + w * uv_fallback[i]
                n = _face_normal(surf, rev, q[0], q[1], gp_Pnt(), du, dv)
            nrm[i] = n if n is not None else (np.nan, np.nan, np.nan)
    return pts, nrm


# ----------------------------------------------------------------------------------------- sharp edges
def edge_face_map(shape):
    m = _EdgeFaces()
    TopExp.MapShapesAndUniqueAncestors_s(shape, TopAbs_EDGE, TopAbs_FACE, m)
    return [(TopoDS.Edge(m.FindKey(i)), [TopoDS.Face(f) for f in m.FindFromIndex(i)])
            for i in range(1, m.Size() + 1)]


def _face_uv(edge, face, same_parameter):
    """(t, xyz) -> (u, v) of an edge point on one of its faces: the edge's pcurve where it has one with the 3D
    curve's parameter, else the projection of the point onto the face's surface (some STEP edges lack pcurves,
    and an adaptor on a missing pcurve crashes the kernel)."""
    if same_parameter and BRep_Tool.CurveOnSurface_s(edge, face, 0.0, 0.0) is not None:
        c2 = BRepAdaptor_Curve2d(edge, face)
        q = gp_Pnt2d()

        def by_pcurve(t, xyz):
            c2.D0(t, q)
            return q.X(), q.Y()
        return by_pcurve
    sas = ShapeAnalysis_Surface(BRep_Tool.Surface_s(face))
    tol = BRep_Tool.Tolerance_s(edge)

    def by_projection(t, xyz):
        q = sas.ValueOfUV(gp_Pnt(*xyz), tol)
        return q.X(), q.Y()
    return by_projection


def edge_samples(shape, step, sharp_deg=SHARP_DEG):
    """Polyline samples of every edge that has two faces: points [S,3], sharp flag per sample [S], segments [G,2]
    (consecutive samples of one edge), and counts of the edges skipped by kind."""
    cos_t = np.cos(np.radians(sharp_deg))
    P, SH, SEG = [], [], []
    stats = dict(edges=0, degenerated=0, seam=0, free=0, sharp_edges=0)
    p, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
    base = 0
    for edge, faces in edge_face_map(shape):
        stats["edges"] += 1
        if BRep_Tool.Degenerated_s(edge):
            stats["degenerated"] += 1
            continue
        if len(faces) < 2:
            if faces and BRep_Tool.IsClosed_s(edge, faces[0]):
                stats["seam"] += 1
            else:
                stats["free"] += 1
            continue
        try:
            c3 = BRepAdaptor_Curve(edge)
            t0, t1 = c3.FirstParameter(), c3.LastParameter()
            length = GCPnts_AbscissaPoint.Length_s(c3)
            n = int(min(max(2, np.ceil(length / step) + 1), 200000))
            qa = GCPnts_QuasiUniformAbscissa(c3, n)
            ts = [qa.Parameter(i) for i in range(1, qa.NbPoints() + 1)] if qa.IsDone() else list(np.linspace(t0, t1, n))
            same = BRep_Tool.SameParameter_s(edge)
            pcs = [(_face_uv(edge, f, same), BRepAdaptor_Surface(f), f.Orientation() == TopAbs_REVERSED)
                   for f in faces]
        except Exception:  # an edge without a usable curve carries no label
            stats["free"] += 1
            continue
        pts = np.array([c3.Value(t).Coord() for t in ts])
        sharp = np.zeros(len(ts), bool)
        for k, t in enumerate(ts):
            ns = []
            for uv_at, surf, rev in pcs:
                u, v = uv_at(t, pts[k])
                nn = _face_normal(surf, rev, u, v, p, du, dv)
                if nn is not None:
                    ns.append(nn)
            ns = np.asarray(ns)
            if len(ns) >= 2:
                sharp[k] = (ns @ ns.T).min() < cos_t
        P.append(pts); SH.append(sharp)
        SEG.append(base + np.stack([np.arange(len(ts) - 1), np.arange(1, len(ts))], 1))
        base += len(ts)
        stats["sharp_edges"] += int(sharp.mean() > 0.5)
    if not P:
        return np.zeros((0, 3)), np.zeros(0, bool), np.zeros((0, 2), np.int64), stats
    return np.concatenate(P), np.concatenate(SH), np.concatenate(SEG), stats


# ----------------------------------------------------------------------------------------- clouds
def sample_shape(shape, n=N_POINTS, seed=0, sharp_deg=SHARP_DEG, mesh_deflection=MESH_DEFLECTION):
    """Evenly sampled, labelled cloud of a shape (dict in data.py's cloud structure, plus extras)."""
    rng = np.random.default_rng(seed)
    faces = faces_of(shape)
    V, UV, T, FI, border = placement_mesh(shape, faces, mesh_deflection * bbox_diagonal(shape))
    fid, bary, area = data._area_sample(V[T], OVERSAMPLE * n, rng)
    tri_uv = UV[T[fid]]
    uv = np.einsum("nk,nkd->nd", bary, tri_uv)
    face = FI[fid]
    # only triangles on a face's border can reach past its trim (their UV chords cut the boundary curve)
    ok = np.ones(len(uv), bool)
    b = border[fid]
    ok[b] = inside_faces(faces, face[b], uv[b], np.sqrt(area / n) / 4)
    pts, nrm = evaluate_on_faces(faces, face[ok], uv[ok], tri_uv[ok].mean(1))
    ok2 = np.isfinite(nrm).all(1)
    pts, nrm, face = pts[ok2], nrm[ok2], face[ok][ok2]
    keep = even_subset(pts, area, n, rng)
    pts, nrm, face = pts[keep], nrm[keep], face[keep]
    h = data.spacing(pts)
    ep, esharp, eseg, stats = edge_samples(shape, h / 4, sharp_deg)
    seg = eseg[esharp[eseg[:, 0]] & esharp[eseg[:, 1]]]
    dist = data.distance_to_edges(pts, ep, seg, h)
    return dict(points=pts.astype(np.float32), normals=nrm.astype(np.float32), sharp=dist <= h,
                h=np.float64(h), face=face.astype(np.int32), n_faces=np.int32(len(faces)),
                sharp_edges=np.int32(stats["sharp_edges"]), free_edges=np.int32(stats["free"]),
                mesh_deflection=np.float64(mesh_deflection))


def deflection_over_h(cloud):
    """Placement-mesh deflection in units of the cloud's spacing h: the widest strip along a convex trim that the
    triangles (chords inside the boundary) leave unsampled."""
    diag = np.linalg.norm(np.ptp(cloud["points"].astype(np.float64), 0))
    return float(cloud["mesh_deflection"]) * diag / float(cloud["h"])


def save_cloud(path, cloud):
    """Atomic write, so that an interrupted run never leaves a truncated file in the cache."""
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **cloud)
    os.replace(tmp, path)


def load_npz(path):
    d = np.load(path)
    return {k: d[k] for k in d.files}


# ----------------------------------------------------------------------------------------- real STEP parts
def step_paths():
    return {os.path.basename(p).split("_")[0].split(".")[0]: p
            for p in sorted(glob.glob(os.path.join(STEP_DIR, "*.step")))}


# Ids of abc_step/ parts with the same geometry as an earlier id (ABC holds copies under several ids), as found by
# `python3 models/training/brep.py` (the "same geometry" line: equal face count and extents): a copy takes its
# original's split, so that no held-out part is also a training part.
SAME_GEOMETRY = {"00100732": "00100343", "00108351": "00103459", "00108353": "00103461", "00106953": "00106950"}


def step_split(mid):
    """Real STEP parts held out of training: every 7th id in sorted order (12 parts, and a copy of one of them), so
    that the real-part figures of a model trained on the pool still have parts it never saw. The 16 meshes of abc/
    share no id with abc_step/."""
    ids = sorted(step_paths())
    return "test" if ids.index(SAME_GEOMETRY.get(mid, mid)) % 7 == 3 else "train"


def same_geometry_groups(clouds):
    """Groups of ids whose labelled clouds have the same face count and bounding-box extents (to 1e-3)."""
    groups = {}
    for mid, c in clouds.items():
        key = (int(c["n_faces"]), tuple(np.round(np.sort(np.ptp(c["points"], 0)).astype(np.float64), 3)))
        groups.setdefault(key, []).append(mid)
    return [sorted(g) for g in groups.values() if len(g) > 1]


def step_cache_path(mid, n=N_POINTS, seed=data.SEED):
    """Where the labelled cloud of STEP part `mid` is cached."""
    return os.path.join(BREP_DIR, f"step_{mid}_{n}_{seed}.npz")


def load_step_cloud(mid, n=N_POINTS, seed=data.SEED, mesh_deflection=MESH_DEFLECTION):
    os.makedirs(BREP_DIR, exist_ok=True)
    cp = step_cache_path(mid, n, seed)
    if os.path.exists(cp):
        return load_npz(cp)
    c = sample_shape(read_step(step_paths()[mid]), n, seed, mesh_deflection=mesh_deflection)
    save_cloud(cp, c)
    return c


def main(argv=None):
    """Label the real STEP parts into the cache (resumable: cached parts are skipped) and summarise.

    python3 models/training/brep.py [--points 100000] [--split test]   # e.g. the held-out parts at the dense size
    """
    import argparse
    import time
    from isolated import run_isolated
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=N_POINTS, help="points per part")
    ap.add_argument("--split", choices=["all", "train", "test"], default="all")
    a = ap.parse_args(argv)
    ok, failed = {}, []
    for mid in step_paths():
        if a.split != "all" and step_split(mid) != a.split:
            continue
        t = time.time()
        status = run_isolated(load_step_cloud, mid, a.points, timeout_s=120)
        if status == "timeout":
            # BRepMesh can take many minutes on dense B-spline faces at the fine deflection; a coarser placement
            # mesh still gives exact points and normals (the trim test keeps samples on the faces)
            status = run_isolated(load_step_cloud, mid, a.points, data.SEED, COARSE_DEFLECTION, timeout_s=600)
        if status != "ok":  # a part the kernel cannot sample (or crashes on) is reported and left out
            print(f"{mid}: FAILED ({status})", flush=True)
            failed.append(mid)
            continue
        c = load_step_cloud(mid, a.points)
        ok[mid] = c
        print(f"{mid} ({step_split(mid)}): {len(c['points'])} pts, {int(c['n_faces'])} faces, h={float(c['h']):.4g}, "
              f"sharp={c['sharp'].mean()*100:.1f}%, sharp edges {int(c['sharp_edges'])}, "
              f"free edges {int(c['free_edges'])}, {time.time()-t:.1f}s", flush=True)
    sharp = np.array([c["sharp"].mean() for c in ok.values()])
    print(f"labelled {len(ok)} of {len(ok) + len(failed)} STEP parts (failed: {', '.join(failed) or 'none'}); "
          f"{sum(int(c['n_faces']) for c in ok.values())} faces, {sum(len(c['points']) for c in ok.values())} points; "
          f"sharp fraction median {np.median(sharp)*100:.1f}% (range {sharp.min()*100:.1f}-{sharp.max()*100:.1f}%); "
          f"{sum(int(c['free_edges']) > 0 for c in ok.values())} parts with free (open-shell) edges; "
          f"{sum(float(c['mesh_deflection']) > MESH_DEFLECTION for c in ok.values())} on the coarse placement mesh; "
          f"{sum(step_split(m) == 'test' for m in ok)} held out as test", flush=True)
    dh = [deflection_over_h(c) for c in ok.values()]
    print(f"placement deflection / h: median {np.median(dh):.3f}, max {max(dh):.2f}", flush=True)
    for g in same_geometry_groups(ok):
        print(f"same geometry: {' '.join(f'{m} ({step_split(m)})' for m in g)}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
