"""Random mechanical parts as OpenCASCADE B-reps, each reproducible from an integer seed, and their cache.

    OMP_NUM_THREADS=1 nice -n 15 python3 models/training/brep_parts.py --seeds 0:1000 [--jobs 2]   # -> cache/brep/parts/
    ... brep_parts.py --family sheets --seeds 0:300      # thin-walled parts (brep_sheets.py) -> cache/brep/sheets/

A part is a base body (an extruded random sketch of lines, arcs and splines; a revolved profile; a loft through
2-3 random sections; or a box/cylinder), then 1-4 features in each of one or two passes (the part turned 90 degrees
between passes, so features also go into side faces): through and blind holes (plain, counterbored, countersunk),
pockets, slots, bosses, ribs, spline pockets, side holes, linear and polar patterns, a boolean with a second random
body; then sometimes a shell (thin walls), and fillets and chamfers of random sizes on random edges.
A feature that raises an OCC exception, or leaves the shape invalid or in several pieces, is skipped; a part that
ends invalid (or too small, or with too many faces to label quickly) is rebuilt from the next derived seed.
Labels: brep.sample_shape (exact face normals, sharp = within h of an edge with a dihedral angle > 20 degrees).
Seeds split 4:1:1 train/val/test by seed % 6, as synth.py.
"""
from __future__ import annotations

import argparse
import glob
import math
import os
import re
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import brep  # noqa: E402
from isolated import finished, start_isolated  # noqa: E402

from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut, BRepAlgoAPI_Fuse  # noqa: E402
from OCP.BRepBndLib import BRepBndLib  # noqa: E402
from OCP.BRepBuilderAPI import (BRepBuilderAPI_MakeEdge, BRepBuilderAPI_MakeFace,  # noqa: E402
                                BRepBuilderAPI_MakeWire, BRepBuilderAPI_Transform)
from OCP.BRepCheck import BRepCheck_Analyzer  # noqa: E402
from OCP.BRepFilletAPI import BRepFilletAPI_MakeChamfer, BRepFilletAPI_MakeFillet  # noqa: E402
from OCP.BRepGProp import BRepGProp  # noqa: E402
from OCP.BRepOffsetAPI import BRepOffsetAPI_MakeThickSolid, BRepOffsetAPI_ThruSections  # noqa: E402
from OCP.BRepPrimAPI import (BRepPrimAPI_MakeBox, BRepPrimAPI_MakeCone, BRepPrimAPI_MakeCylinder,  # noqa: E402
                             BRepPrimAPI_MakePrism, BRepPrimAPI_MakeRevol)
from OCP.Bnd import Bnd_Box  # noqa: E402
from OCP.GC import GC_MakeArcOfCircle, GC_MakeSegment  # noqa: E402
from OCP.GProp import GProp_GProps  # noqa: E402
from OCP.GeomAPI import GeomAPI_Interpolate  # noqa: E402
from OCP.ShapeUpgrade import ShapeUpgrade_UnifySameDomain  # noqa: E402
from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE, TopAbs_SOLID  # noqa: E402
from OCP.TopExp import TopExp  # noqa: E402
from OCP.TopoDS import TopoDS  # noqa: E402
from OCP.collections import HArray1_gp_Pnt, List_TopoDS_Shape  # noqa: E402
from OCP.collections import IndexedMap_TopoDS_Shape_TopTools_ShapeMapHasher  # noqa: E402
from OCP.gp import gp_Ax1, gp_Ax2, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec  # noqa: E402

PARTS_DIR = os.path.join(brep.BREP_DIR, "parts")
# a family of parts: its builder (rng -> (shape, log)), the salt of its seeds' random streams (one per family, so
# that no two families share a part's stream), its cache
FAMILIES = {"parts": ("brep_parts:build_part", 20261215, PARTS_DIR),
            "sheets": ("brep_sheets:build_sheet_part", 20261220, os.path.join(brep.BREP_DIR, "sheets"))}
PARTS_RECIPE = "brepparts-v1"
MAX_FACES = 400
MAX_ATTEMPTS = 10
SPLITS = ("train", "val", "test")
Z = gp_Dir(0, 0, 1)


def split_of(seed):
    r = seed % 6
    return "train" if r < 4 else ("val" if r == 4 else "test")


# ----------------------------------------------------------------------------------------- shape helpers
def sub_shapes(shape, kind):
    m = IndexedMap_TopoDS_Shape_TopTools_ShapeMapHasher()
    TopExp.MapShapes_s(shape, kind, m)
    return [m.FindKey(i) for i in range(1, m.Size() + 1)]


def bbox(shape):
    b = Bnd_Box()
    BRepBndLib.Add_s(shape, b)
    lo, hi = b.CornerMin(), b.CornerMax()
    return np.array(lo.Coord()), np.array(hi.Coord())


def volume(shape):
    g = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, g)
    return g.Mass()


def surface_area(shape):
    g = GProp_GProps()
    BRepGProp.SurfaceProperties_s(shape, g)
    return g.Mass()


def is_good(shape, min_volume=1e-6):
    """One valid solid of positive volume: what every feature must leave behind."""
    return (shape is not None and not shape.IsNull() and BRepCheck_Analyzer(shape).IsValid()
            and len(sub_shapes(shape, TopAbs_SOLID)) == 1 and volume(shape) > min_volume)


def unify(shape):
    # merge the coplanar / co-cylindrical faces that booleans leave, so that edges picked for fillets are real
    u = ShapeUpgrade_UnifySameDomain(shape, True, True, False)
    u.Build()
    return u.Shape()


def fuse(a, b):
    op = BRepAlgoAPI_Fuse(a, b)
    if not op.IsDone():
        raise RuntimeError("fuse failed")
    return unify(op.Shape())


def cut(a, b):
    op = BRepAlgoAPI_Cut(a, b)
    if not op.IsDone():
        raise RuntimeError("cut failed")
    return unify(op.Shape())


def moved(shape, trsf):
    return BRepBuilderAPI_Transform(shape, trsf, True).Shape()


def rotated(shape, axis, deg, centre=(0.0, 0.0, 0.0)):
    t = gp_Trsf()
    t.SetRotation(gp_Ax1(gp_Pnt(*centre), gp_Dir(*axis)), math.radians(deg))
    return moved(shape, t)


def translated(shape, v):
    t = gp_Trsf()
    t.SetTranslation(gp_Vec(*map(float, v)))
    return moved(shape, t)


def cylinder(r, h, x, y, z0):
    return BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(float(x), float(y), float(z0)), Z), float(r), float(h)).Shape()


def box(x0, y0, z0, dx, dy, dz):
    return BRepPrimAPI_MakeBox(gp_Pnt(float(x0), float(y0), float(z0)), float(dx), float(dy), float(dz)).Shape()


def _pnt(p, z=0.0):
    return gp_Pnt(float(p[0]), float(p[1]), float(p[2]) if len(p) > 2 else float(z))


def spline_edge(pts, z=0.0):
    arr = HArray1_gp_Pnt(1, len(pts))
    for i, p in enumerate(pts):
        arr.SetValue(i + 1, _pnt(p, z))
    it = GeomAPI_Interpolate(arr, False, 1e-7)
    it.Perform()
    return BRepBuilderAPI_MakeEdge(it.Curve()).Edge()


def closed_spline_wire(pts, z=0.0):
    arr = HArray1_gp_Pnt(1, len(pts))
    for i, p in enumerate(pts):
        arr.SetValue(i + 1, _pnt(p, z))
    it = GeomAPI_Interpolate(arr, True, 1e-7)
    it.Perform()
    w = BRepBuilderAPI_MakeWire(BRepBuilderAPI_MakeEdge(it.Curve()).Edge())
    return w.Wire()


def wire_from_segments(segs, z=0.0):
    """segs: list of ('line', p, q) | ('arc', p, mid, q) | ('spline', [p, ..., q]) in the plane z."""
    w = BRepBuilderAPI_MakeWire()
    for s in segs:
        if s[0] == "line":
            e = BRepBuilderAPI_MakeEdge(GC_MakeSegment(_pnt(s[1], z), _pnt(s[2], z)).Value()).Edge()
        elif s[0] == "arc":
            e = BRepBuilderAPI_MakeEdge(GC_MakeArcOfCircle(_pnt(s[1], z), _pnt(s[2], z), _pnt(s[3], z)).Value()).Edge()
        else:
            e = spline_edge(s[1], z)
        w.Add(e)
    if not w.IsDone():
        raise RuntimeError("wire failed")
    return w.Wire()


def prism(wire, h, z0=0.0):
    f = BRepBuilderAPI_MakeFace(wire, True).Face()
    s = BRepPrimAPI_MakePrism(f, gp_Vec(0, 0, float(h))).Shape()
    return translated(s, (0, 0, z0)) if z0 else s


# ----------------------------------------------------------------------------------------- random sketches
def polygon_segments(rng, r):
    """A star-shaped polygon (3-8 vertices); some sides become arcs or splines bulging outward."""
    k = int(rng.integers(3, 9))
    ang = np.sort(rng.uniform(0, 2 * np.pi, k)) if rng.random() < 0.5 else np.linspace(0, 2 * np.pi, k, endpoint=False)
    rad = r * rng.uniform(0.6, 1.0, k)
    pts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    if np.min(np.diff(np.r_[ang, ang[0] + 2 * np.pi])) < 0.3:  # near-coincident vertices make slivers
        ang = np.linspace(0, 2 * np.pi, k, endpoint=False)
        pts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    segs = []
    for i in range(k):
        p, q = pts[i], pts[(i + 1) % k]
        m = 0.5 * (p + q)
        out = m / max(np.linalg.norm(m), 1e-9)
        t = rng.random()
        bulge = rng.uniform(0.05, 0.25) * np.linalg.norm(q - p)
        if t < 0.2:
            segs.append(("arc", p, m + out * bulge, q))
        elif t < 0.32:
            d = q - p
            segs.append(("spline", [p, p + 0.33 * d + out * bulge * rng.uniform(-1, 1.5),
                                    p + 0.66 * d + out * bulge * rng.uniform(-1, 1.5), q]))
        else:
            segs.append(("line", p, q))
    return segs


def rounded_rect_segments(rng, a, b):
    r = rng.uniform(0.05, 0.45) * min(a, b)
    x, y = a / 2, b / 2
    c = r * (1 - 1 / math.sqrt(2))
    return [("line", (-x + r, -y), (x - r, -y)), ("arc", (x - r, -y), (x - c, -y + c), (x, -y + r)),
            ("line", (x, -y + r), (x, y - r)), ("arc", (x, y - r), (x - c, y - c), (x - r, y)),
            ("line", (x - r, y), (-x + r, y)), ("arc", (-x + r, y), (-x + c, y - c), (-x, y - r)),
            ("line", (-x, y - r), (-x, -y + r)), ("arc", (-x, -y + r), (-x + c, -y + c), (-x + r, -y))]


def letter_segments(rng, a, b):
    """L, T or U outline (axis-aligned), centred."""
    t = rng.uniform(0.25, 0.45)
    kind = rng.integers(3)
    if kind == 0:
        pts = [(0, 0), (a, 0), (a, t * b), (t * a, t * b), (t * a, b), (0, b)]
    elif kind == 1:
        pts = [(0, b - t * b), (0, b), (a, b), (a, b - t * b), (a / 2 + t * a / 2, b - t * b),
               (a / 2 + t * a / 2, 0), (a / 2 - t * a / 2, 0), (a / 2 - t * a / 2, b - t * b)]
    else:
        w = t * a / 2
        pts = [(0, 0), (a, 0), (a, b), (a - w, b), (a - w, t * b), (w, t * b), (w, b), (0, b)]
    pts = np.asarray(pts, float) - [a / 2, b / 2]
    return [("line", pts[i], pts[(i + 1) % len(pts)]) for i in range(len(pts))]


def random_sketch(rng, size):
    t = rng.random()
    a, b = size * rng.uniform(0.6, 1.0), size * rng.uniform(0.4, 1.0)
    if t < 0.4:
        return polygon_segments(rng, size / 2)
    if t < 0.7:
        return rounded_rect_segments(rng, a, b)
    return letter_segments(rng, a, b)


# ----------------------------------------------------------------------------------------- base bodies
def base_extrude(rng, size):
    h = size * rng.uniform(0.15, 0.8)
    return prism(wire_from_segments(random_sketch(rng, size)), h), f"extrude(h={h:.2f})"


def base_revolve(rng, size):
    """A stepped / curved profile in the XZ half-plane x >= 0 revolved about Z (full turn or a sector)."""
    n = int(rng.integers(2, 5))
    zs = np.sort(rng.uniform(0, size * rng.uniform(0.4, 1.0), n - 1))
    zs = np.r_[0.0, zs, zs[-1] + size * rng.uniform(0.1, 0.4)] if len(zs) else np.array([0.0, size * 0.5])
    zs = np.unique(np.round(zs, 4))
    rs = size / 2 * rng.uniform(0.3, 1.0, len(zs) - 1)
    r_in = size / 2 * rng.uniform(0.05, 0.25) if rng.random() < 0.4 else 0.0
    rs = np.maximum(rs, r_in + 0.1 * size)
    pts = [(r_in, zs[0])]
    for i in range(len(zs) - 1):
        pts += [(rs[i], zs[i]), (rs[i], zs[i + 1])]
    pts += [(r_in, zs[-1])]
    clean = [pts[0]]
    for p in pts[1:]:
        if np.hypot(p[0] - clean[-1][0], p[1] - clean[-1][1]) > 1e-6:
            clean.append(p)
    segs = []
    for i in range(len(clean)):
        p, q = np.array(clean[i]), np.array(clean[(i + 1) % len(clean)])
        if (rng.random() < 0.2 and abs(p[1] - q[1]) > 1e-6 and abs(p[0] - q[0]) < 1e-9 and p[0] > r_in + 1e-9):
            m = 0.5 * (p + q) + [rng.uniform(-0.3, 0.3) * abs(q[1] - p[1]), 0]  # a curved outer wall
            segs.append(("spline", [(p[0], 0, p[1]), (m[0], 0, m[1]), (q[0], 0, q[1])]))
        else:
            segs.append(("line", (p[0], 0, p[1]), (q[0], 0, q[1])))
    w = wire_from_segments(segs)
    f = BRepBuilderAPI_MakeFace(w, True).Face()
    deg = 360.0 if rng.random() < 0.75 else float(rng.uniform(120, 300))
    s = BRepPrimAPI_MakeRevol(f, gp_Ax1(gp_Pnt(0, 0, 0), Z), math.radians(deg)).Shape()
    return s, f"revolve({len(zs)} levels, {deg:.0f} deg)"


def base_loft(rng, size):
    """A solid through 2-3 closed spline sections (freeform B-spline side faces)."""
    k = int(rng.integers(2, 4))
    loft = BRepOffsetAPI_ThruSections(True, False)
    h = size * rng.uniform(0.4, 1.0)
    for i in range(k):
        m = int(rng.integers(4, 8))
        ang = np.linspace(0, 2 * np.pi, m, endpoint=False) + rng.uniform(0, 0.3)
        rad = size / 2 * rng.uniform(0.5, 1.0) * rng.uniform(0.8, 1.0, m)
        pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), np.full(m, h * i / (k - 1))], 1)
        loft.AddWire(closed_spline_wire(pts))
    loft.Build()
    if not loft.IsDone():
        raise RuntimeError("loft failed")
    return loft.Shape(), f"loft({k} sections)"


def base_primitive(rng, size):
    if rng.random() < 0.5:
        a, b, c = size * rng.uniform(0.4, 1.0, 3)
        return box(-a / 2, -b / 2, 0, a, b, c), "box"
    r, h = size / 2 * rng.uniform(0.5, 1.0), size * rng.uniform(0.2, 1.0)
    return cylinder(r, h, 0, 0, 0), "cylinder"


BASES = [(base_extrude, 0.45), (base_revolve, 0.2), (base_loft, 0.12), (base_primitive, 0.23)]


def random_base(rng, size):
    fns, w = zip(*BASES)
    return fns[rng.choice(len(fns), p=np.asarray(w) / sum(w))](rng, size)


# ----------------------------------------------------------------------------------------- features
# Each feature takes (rng, shape, lo, hi, size) with the shape's bounding box (lo, hi) and returns the new shape
# (or (shape, note) for the log); it may raise, and its result is checked by the caller.
def _spot(rng, lo, hi, margin=0.15):
    return lo[:2] + (hi[:2] - lo[:2]) * rng.uniform(margin, 1 - margin, 2)


def f_hole(rng, s, lo, hi, size):
    x, y = _spot(rng, lo, hi)
    r = size * rng.uniform(0.03, 0.12)
    H = hi[2] - lo[2]
    through = rng.random() < 0.6
    depth = H + 2 if through else H * rng.uniform(0.2, 0.7)
    tool = cylinder(r, depth + 1, x, y, hi[2] - depth)
    kind = rng.random()
    if kind < 0.2:  # counterbore
        tool = fuse(tool, cylinder(r * rng.uniform(1.4, 2.0), H * rng.uniform(0.1, 0.3) + 1, x, y, hi[2] - H * 0.2))
    elif kind < 0.35:  # countersink: a 90-degree cone whose top radius is the sink's
        rs = r * rng.uniform(1.4, 2.0)
        cone = BRepPrimAPI_MakeCone(gp_Ax2(gp_Pnt(x, y, hi[2] - (rs - r)), Z), r, rs + 1.0, rs - r + 1.0).Shape()
        tool = fuse(tool, cone)
    return cut(s, tool)


def f_pocket(rng, s, lo, hi, size):
    x, y = _spot(rng, lo, hi, 0.25)
    a, b = (hi[:2] - lo[:2]) * rng.uniform(0.15, 0.45, 2)
    d = (hi[2] - lo[2]) * rng.uniform(0.15, 0.6)
    segs = rounded_rect_segments(rng, a, b) if rng.random() < 0.6 else polygon_segments(rng, min(a, b) / 2)
    tool = translated(prism(wire_from_segments(segs), d + 1), (x, y, hi[2] - d))
    return cut(s, rotated(tool, (0, 0, 1), rng.uniform(0, 180), (x, y, 0)))


def f_slot(rng, s, lo, hi, size):
    x, y = _spot(rng, lo, hi, 0.2)
    w = size * rng.uniform(0.04, 0.12)
    L = size * rng.uniform(0.15, 0.5)
    H = hi[2] - lo[2]
    d = H + 2 if rng.random() < 0.4 else H * rng.uniform(0.15, 0.6)
    r = w / 2
    segs = [("line", (-L / 2, -r), (L / 2, -r)), ("arc", (L / 2, -r), (L / 2 + r, 0), (L / 2, r)),
            ("line", (L / 2, r), (-L / 2, r)), ("arc", (-L / 2, r), (-L / 2 - r, 0), (-L / 2, -r))]
    tool = translated(prism(wire_from_segments(segs), d + 1), (x, y, hi[2] - d))
    return cut(s, rotated(tool, (0, 0, 1), rng.uniform(0, 180), (x, y, 0)))


def f_boss(rng, s, lo, hi, size):
    x, y = _spot(rng, lo, hi, 0.25)
    h = size * rng.uniform(0.08, 0.35)
    base_z = lo[2] + (hi[2] - lo[2]) * 0.5
    if rng.random() < 0.6:
        tool = cylinder(size * rng.uniform(0.05, 0.18), hi[2] - base_z + h, x, y, base_z)
    else:
        segs = polygon_segments(rng, size * rng.uniform(0.06, 0.18))
        tool = translated(prism(wire_from_segments(segs), hi[2] - base_z + h), (x, y, base_z))
    return fuse(s, tool)


def f_rib(rng, s, lo, hi, size):
    """A thin wall standing on the top, running across the part."""
    t = size * rng.uniform(0.02, 0.06)
    h = size * rng.uniform(0.1, 0.4)
    x, y = _spot(rng, lo, hi, 0.3)
    L = np.linalg.norm(hi[:2] - lo[:2]) * rng.uniform(0.3, 0.8)
    base_z = lo[2] + (hi[2] - lo[2]) * 0.5
    tool = box(x - L / 2, y - t / 2, base_z, L, t, hi[2] - base_z + h)
    return fuse(s, rotated(tool, (0, 0, 1), rng.choice([0, 45, 90, rng.uniform(0, 180)]), (x, y, 0)))


def f_spline_pocket(rng, s, lo, hi, size):
    x, y = _spot(rng, lo, hi, 0.3)
    m = int(rng.integers(4, 7))
    ang = np.linspace(0, 2 * np.pi, m, endpoint=False)
    rad = size * rng.uniform(0.06, 0.18) * rng.uniform(0.6, 1.0, m)
    d = (hi[2] - lo[2]) * rng.uniform(0.15, 0.5)
    pts = np.stack([x + rad * np.cos(ang), y + rad * np.sin(ang), np.full(m, hi[2] - d)], 1)
    return cut(s, prism(closed_spline_wire(pts), d + 1))


def f_side_hole(rng, s, lo, hi, size):
    axis = (1, 0, 0) if rng.random() < 0.5 else (0, 1, 0)
    c = 0.5 * (lo + hi)
    z = lo[2] + (hi[2] - lo[2]) * rng.uniform(0.3, 0.7)
    r = min(size * rng.uniform(0.03, 0.1), 0.3 * (hi[2] - lo[2]))
    L = float(np.max(hi - lo)) * 3
    off = rng.uniform(-0.3, 0.3) * (hi[:2] - lo[:2])
    tool = cylinder(r, L, 0, 0, -L / 2)
    tool = rotated(tool, (0, 1, 0) if axis[0] else (1, 0, 0), 90)
    return cut(s, translated(tool, (c[0] + (0 if axis[0] else off[0]), c[1] + (off[1] if axis[0] else 0), z)))


def f_linear_pattern(rng, s, lo, hi, size):
    n = int(rng.integers(2, 6))
    r = size * rng.uniform(0.02, 0.07)
    p0 = _spot(rng, lo, hi, 0.2)
    p1 = _spot(rng, lo, hi, 0.2)
    H = hi[2] - lo[2]
    boss = rng.random() < 0.3
    for t in np.linspace(0, 1, n):
        x, y = p0 + t * (p1 - p0)
        if boss:
            s = fuse(s, cylinder(r, H * 0.5 + size * 0.1, x, y, lo[2] + H * 0.5))
        else:
            s = cut(s, cylinder(r, H + 2, x, y, lo[2] - 1))
    return s


def f_polar_pattern(rng, s, lo, hi, size):
    n = int(rng.integers(3, 9))
    c = 0.5 * (lo + hi)
    R = 0.5 * float(np.min(hi[:2] - lo[:2])) * rng.uniform(0.3, 0.75)
    r = min(size * rng.uniform(0.02, 0.07), 0.8 * R * math.sin(math.pi / n))
    H = hi[2] - lo[2]
    depth = H + 2 if rng.random() < 0.6 else H * rng.uniform(0.2, 0.6)
    a0 = rng.uniform(0, 2 * np.pi)
    for k in range(n):
        a = a0 + 2 * np.pi * k / n
        s = cut(s, cylinder(r, depth + 1, c[0] + R * math.cos(a), c[1] + R * math.sin(a), hi[2] - depth))
    return s


def top_faces(s, hi):
    """The faces of s lying in its top plane z = hi[2]; raises if there is none."""
    top = []
    for f in (TopoDS.Face(f) for f in sub_shapes(s, TopAbs_FACE)):
        flo, fhi = bbox(f)
        if fhi[2] > hi[2] - 1e-6 and flo[2] > hi[2] - 1e-6:
            top.append(f)
    if not top:
        raise RuntimeError("no top face")
    return top


def thickened_shell(s, open_faces, t):
    """s hollowed to walls of thickness t, the open_faces removed (the open side shows both walls)."""
    lst = List_TopoDS_Shape()
    for f in open_faces:
        lst.Append(f)
    mk = BRepOffsetAPI_MakeThickSolid()
    mk.MakeThickSolidByJoin(s, lst, -t, 1e-4)
    mk.Build()
    if not mk.IsDone():
        raise RuntimeError("shell failed")
    return mk.Shape()


def hollow(s, hi, t):
    """s hollowed to walls of thickness t, open at the top."""
    return thickened_shell(s, top_faces(s, hi), t)


def f_shell(rng, s, lo, hi, size):
    """Hollow the part, removing its top face(s) (the open side shows both walls of the shell)."""
    top = top_faces(s, hi)  # before the draw of t: a part without a top face consumes no random number here
    t = min(size * rng.uniform(0.03, 0.08), 0.2 * float(np.min(hi - lo)))
    return thickened_shell(s, top, t)


def f_second_body(rng, s, lo, hi, size):
    """A boolean with a second random body: joined onto a side or the top, or cut out of the part."""
    other, _ = random_base(rng, size * rng.uniform(0.3, 0.7))
    olo, ohi = bbox(other)
    p = _spot(rng, lo, hi, 0.0)
    z = lo[2] + (hi[2] - lo[2]) * rng.uniform(0.2, 0.9)
    other = translated(other, (p[0] - 0.5 * (olo[0] + ohi[0]), p[1] - 0.5 * (olo[1] + ohi[1]), z - olo[2]))
    if rng.random() < 0.3:
        other = rotated(other, (1, 0, 0) if rng.random() < 0.5 else (0, 1, 0), 90, (p[0], p[1], z))
    return fuse(s, other) if rng.random() < 0.7 else cut(s, other)


FEATURES = [(f_hole, 3.0), (f_pocket, 2.0), (f_slot, 1.5), (f_boss, 1.5), (f_rib, 1.0), (f_spline_pocket, 0.8),
            (f_side_hole, 1.2), (f_linear_pattern, 1.0), (f_polar_pattern, 0.8), (f_second_body, 1.2)]


def _pick_edges(rng, s, kmax):
    edges = [TopoDS.Edge(e) for e in sub_shapes(s, TopAbs_EDGE)]
    k = int(rng.integers(1, kmax + 1))
    return [edges[i] for i in rng.choice(len(edges), size=min(k, len(edges)), replace=False)]


def _log_uniform(rng, lo, hi):
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _blend_edges(rng, s, maker, max_edges, largest, size):
    """Blend up to `max_edges` random edges one by one, each of its own log-uniform size in [0.005, `largest`] x
    `size`; an edge the kernel cannot blend is dropped. Returns the shape and the sizes that took."""
    edges = _pick_edges(rng, s, max_edges)
    sizes = []
    for e in edges:
        r = size * _log_uniform(rng, 0.005, largest)
        mk = maker(s)
        mk.Add(r, e)
        try:
            mk.Build()
            if mk.IsDone() and is_good(mk.Shape()):
                s = mk.Shape()
                sizes.append(r)
        except Exception:  # OCC raises Standard_Failure subclasses on blends it cannot build
            pass
    return s, edges, sizes


def f_fillet(rng, s, lo, hi, size):
    """Fillets on random edges, each of its own random radius."""
    s, edges, radii = _blend_edges(rng, s, BRepFilletAPI_MakeFillet, 12, 0.12, size)
    return s, f"{len(radii)}/{len(edges)} edges r={','.join(f'{r:.3f}' for r in radii)}"


def f_chamfer(rng, s, lo, hi, size):
    """Chamfers on random edges, each of its own random distance."""
    s, edges, dists = _blend_edges(rng, s, BRepFilletAPI_MakeChamfer, 6, 0.08, size)
    return s, f"{len(dists)}/{len(edges)} edges d={','.join(f'{d:.3f}' for d in dists)}"


def apply_feature(fn, rng, s, size, log):
    lo, hi = bbox(s)
    name = fn.__name__[2:]
    try:
        out = fn(rng, s, lo, hi, size)
    except Exception:
        log.append(f"{name}:failed")
        return s
    if isinstance(out, tuple):
        out, note = out
        name = f"{name}({note})"
    if out is None or not is_good(out) or len(sub_shapes(out, TopAbs_FACE)) > MAX_FACES:
        log.append(f"{name}:rejected")
        return s
    log.append(name)
    return out


# ----------------------------------------------------------------------------------------- parts
def build_part(rng):
    size = float(rng.uniform(1.0, 3.0))
    s, desc = random_base(rng, size)
    log = [desc]
    if not is_good(s):
        raise RuntimeError("invalid base")
    if rng.random() < 0.2:  # hollowed early, as a designer would: later features then cut through thin walls
        s = apply_feature(f_shell, rng, s, size, log)
    fns, w = zip(*FEATURES)
    p = np.asarray(w) / sum(w)
    passes = 1 if rng.random() < 0.5 else 2
    for ps in range(passes):
        if ps:  # turn the part so that the next features go into what was a side face
            s = rotated(s, (1, 0, 0) if rng.random() < 0.5 else (0, 1, 0), 90)
        for _ in range(int(rng.integers(1, 5))):
            s = apply_feature(fns[rng.choice(len(fns), p=p)], rng, s, size, log)
    if rng.random() < 0.8:
        s = apply_feature(f_fillet, rng, s, size, log)
    if rng.random() < 0.5:
        s = apply_feature(f_chamfer, rng, s, size, log)
    return s, log


def family_builder(family):
    import importlib
    module, name = FAMILIES[family][0].split(":")
    return getattr(importlib.import_module(module), name)


def family_dir(family):
    return FAMILIES[family][2]


def make_part(seed, family="parts"):
    """The part of a seed: the first attempt (seeds [salt, seed, attempt]) whose result is one valid solid."""
    build, salt = family_builder(family), FAMILIES[family][1]
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([salt, seed, attempt])
        try:
            s, log = build(rng)
        except Exception:
            continue
        if is_good(s) and len(sub_shapes(s, TopAbs_FACE)) <= MAX_FACES:
            return s, log, attempt
    raise RuntimeError(f"seed {seed}: no valid part in {MAX_ATTEMPTS} attempts")


def part_path(seed, n=brep.N_POINTS, out=None, family="parts"):
    return os.path.join(out or family_dir(family), f"{split_of(seed)}_{seed:06d}_{n}.npz")


def make_cloud(seed, n=brep.N_POINTS, family="parts"):
    """Labelled cloud of the part of `seed` (data.py's cloud dict plus extras); deterministic in (family, seed, n)."""
    s, log, attempt = make_part(seed, family)
    c = brep.sample_shape(s, n, seed)
    c.update(seed=np.int64(seed), attempt=np.int32(attempt), ops=np.array(";".join(log)), family=np.array(family))
    return c


def load_cloud(seed, n=brep.N_POINTS, out=None, family="parts"):
    """Cached cloud of a family's seed, built (and cached, in `out` or the family's directory) on demand."""
    path = part_path(seed, n, out, family)
    if os.path.exists(path):
        return brep.load_npz(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    c = make_cloud(seed, n, family)
    brep.save_cloud(path, c)
    return c


def cached_seeds(split=None, n=brep.N_POINTS, out=None, family="parts"):
    pat = f"{split or '*'}_*_{n}.npz"
    return sorted(int(os.path.basename(p).split("_")[1])
                  for p in glob.glob(os.path.join(out or family_dir(family), pat)))


def summarize(n=brep.N_POINTS, out=PARTS_DIR):
    """What the cache holds: parts per split, their size and labels, and how often each feature took."""
    clouds = [brep.load_npz(p) for p in sorted(glob.glob(os.path.join(out, f"*_*_{n}.npz")))]
    if not clouds:
        print("no cached parts")
        return
    seeds = [int(c["seed"]) for c in clouds]
    per_split = ", ".join(f"{s} {sum(split_of(x) == s for x in seeds)}" for s in SPLITS)
    faces = [int(c["n_faces"]) for c in clouds]
    print(f"{len(clouds)} cached parts of {n} points ({per_split}); "
          f"faces median {np.median(faces):.0f} (max {max(faces)}); "
          f"sharp points median {np.median([c['sharp'].mean() for c in clouds])*100:.1f}%; "
          f"rebuilt from a derived seed: {sum(int(c['attempt']) > 0 for c in clouds)}; "
          f"placement deflection / h median {np.median([brep.deflection_over_h(c) for c in clouds]):.3f}")
    took, other = {}, {}
    for c in clouds:
        for op in str(c["ops"]).split(";")[1:]:
            name = re.match(r"[A-Za-z_ ]*", op).group(0).strip()  # "bends rolled 1/3" counts as "bends rolled"
            d = took if ":" not in op and not op.startswith(("fillet(0/", "chamfer(0/")) else other
            d[name] = d.get(name, 0) + 1
    print("features applied (skipped: failed, rejected or no edge blended): " + ", ".join(
        f"{k} {took.get(k, 0)} ({other.get(k, 0)})" for k in sorted(set(took) | set(other))))
    # the thin-walled family logs each part's wall thickness t: against the spacing its cloud has
    walls = [float(m.group(1)) / float(c["h"]) for c in clouds
             for m in [re.search(r"\bt=([0-9.]+)=", str(c["ops"]))] if m]
    if walls:
        print(f"wall thickness / h of the cloud: {min(walls):.2f}-{max(walls):.2f}, median {np.median(walls):.2f} "
              f"({len(walls)} parts)")


def parse_seeds(spec):
    a, _, b = spec.partition(":")
    return range(int(a), int(b)) if b else [int(a)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0:1000", help="a:b (half-open range) or one seed")
    ap.add_argument("--points", type=int, default=brep.N_POINTS)
    ap.add_argument("--family", default="parts", choices=sorted(FAMILIES),
                    help="parts: the main family; sheets: thin-walled parts (brep_sheets.py)")
    ap.add_argument("--out", default=None, help="cache directory (default: the family's)")
    ap.add_argument("--max-minutes", type=float, default=1e9)
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per part before it is given up")
    ap.add_argument("--jobs", type=int, default=1, help="parts built at once, each in its own child process")
    ap.add_argument("--summary", action="store_true", help="only summarise what the cache holds")
    a = ap.parse_args(argv)
    a.out = a.out or family_dir(a.family)
    if a.summary:
        return summarize(a.points, a.out)
    t0 = time.time()
    done = made = 0
    todo = []
    for seed in parse_seeds(a.seeds):
        if os.path.exists(part_path(seed, a.points, a.out)):
            done += 1
        else:
            todo.append(seed)
    running = {}  # seed -> (child, start time)
    while todo or running:
        while todo and len(running) < max(1, a.jobs) and (time.time() - t0) / 60 <= a.max_minutes:
            seed = todo.pop(0)
            running[seed] = (start_isolated(load_cloud, seed, a.points, a.out, a.family), time.time())
        if not running:
            break
        time.sleep(0.05)
        for seed, (child, t) in list(running.items()):
            status = finished(child, t, a.timeout, time.time())
            if status is None:
                continue
            del running[seed]
            if status != "ok":  # a seed that crashes, hangs or yields nothing is reported and skipped
                print(f"seed {seed}: FAILED ({status})", flush=True)
                continue
            c = brep.load_npz(part_path(seed, a.points, a.out))
            made += 1
            print(f"seed {seed} ({split_of(seed)}): {int(c['n_faces'])} faces, {len(c['points'])} pts, "
                  f"sharp {c['sharp'].mean()*100:.1f}%, attempt {int(c['attempt'])}, {time.time()-t:.1f}s: {c['ops']}",
                  flush=True)
    el = time.time() - t0
    print(f"built {made} parts in {el/60:.1f} min ({made/max(el/60, 1e-9):.2f} parts/min); {done} already cached",
          flush=True)


if __name__ == "__main__":
    sys.exit(main())
