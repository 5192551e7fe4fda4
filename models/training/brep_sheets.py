"""Thin-walled random parts, whose walls are a few sampling distances thick at 32k points: the `sheets` family.

    OMP_NUM_THREADS=1 nice -n 15 python3 models/training/brep_parts.py --family sheets --seeds 0:300 --jobs 2

Where two sides of a wall lie within a few h of each other, a kNN patch mixes points of opposite normals: a plate
looks like an edge. The main family's walls are rarely that thin (ribs and shells are 2-8% of the part's size, a few
h at 32k points), and the nets call such walls sharp. Two kinds, both sized as 0.8-4 times an estimate of the
sampling distance the part will have (`expected_spacing`), so every part is thin where it matters (`brep_parts.py
--family sheets --summary` prints the thickness against each cloud's measured spacing h):

- bent sheet metal: an open polyline of 2-5 flanges (bends of 30-150 degrees, half of them 90), thickened to t and
  extruded; each bend kept sharp or rolled with an inner radius of 0.5-3 t (outer radius + t, tangent: not sharp);
  holes through the flanges and notches at their free edges;
- hollowed bodies: a random base body of brep_parts shelled to walls of t, open at the top.

Labels as the main family (brep.sample_shape). Seeds split 4:1:1 by seed % 6 (brep_parts.split_of).
"""
from __future__ import annotations

import math

import numpy as np

import brep
import brep_parts as bp
from OCP.BRepAdaptor import BRepAdaptor_Curve
from OCP.BRepFilletAPI import BRepFilletAPI_MakeFillet
from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder
from OCP.TopAbs import TopAbs_EDGE
from OCP.TopoDS import TopoDS
from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt

THICKNESS_H = (0.8, 4.0)  # wall thickness in units of expected_spacing


def expected_spacing(surface_area, n=brep.N_POINTS):
    """An estimate of the mean nearest-neighbour distance of n evenly spread points on that area; the clouds built
    have a smaller one (`brep_parts.py --family sheets --summary` prints the walls against it)."""
    return 0.93 * math.sqrt(surface_area / n)


# ----------------------------------------------------------------------------------------- bent sheet metal
def flange_polyline(rng, size):
    """Vertices [m+1, 2] of an open polyline of m = 2-5 flanges that turns by 30-150 degrees at each bend and
    does not fold back onto itself (total turn within 200 degrees)."""
    m = int(rng.integers(2, 6))
    heading, pts, turned = 0.0, [np.zeros(2)], 0.0
    for i in range(m):
        if i:
            turn = math.radians(90.0 if rng.random() < 0.5 else rng.uniform(30.0, 150.0))
            sign = 1.0 if rng.random() < 0.5 else -1.0
            if abs(turned + sign * turn) > math.radians(200.0):
                sign = -sign
            turned += sign * turn
            heading += sign * turn
        length = size * rng.uniform(0.2, 0.7)
        pts.append(pts[-1] + length * np.array([math.cos(heading), math.sin(heading)]))
    return np.array(pts)


def thickened(pts, t):
    """The closed outline of the polyline thickened by t to its left (mitred bends), and the offset vertices."""
    d = np.diff(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    nrm = np.stack([-d[:, 1], d[:, 0]], 1)
    off = [pts[0] + t * nrm[0]]
    for j in range(1, len(pts) - 1):
        n1, n2 = nrm[j - 1], nrm[j]
        off.append(pts[j] + t * (n1 + n2) / (1.0 + n1 @ n2))
    off.append(pts[-1] + t * nrm[-1])
    outline = list(pts) + list(off[::-1])
    return outline, np.array(off), nrm


def edges_along_z_at(shape, xy, tol):
    """The edges of the shape parallel to Z whose midpoint lies at (x, y) within tol."""
    found = []
    for e in bp.sub_shapes(shape, TopAbs_EDGE):
        c = BRepAdaptor_Curve(TopoDS.Edge(e))
        a, b = c.Value(c.FirstParameter()), c.Value(c.LastParameter())
        m = c.Value(0.5 * (c.FirstParameter() + c.LastParameter()))
        if (abs(a.X() - b.X()) < tol and abs(a.Y() - b.Y()) < tol and abs(a.Z() - b.Z()) > tol
                and math.hypot(m.X() - xy[0], m.Y() - xy[1]) < tol):
            found.append(TopoDS.Edge(e))
    return found


def through_hole(axis_point, direction, r, length):
    d = gp_Dir(*map(float, direction))
    start = gp_Pnt(*map(float, np.asarray(axis_point) - 0.5 * length * np.asarray(direction)))
    return BRepPrimAPI_MakeCylinder(gp_Ax2(start, d), float(r), float(length)).Shape()


def sheet_metal(rng, size):
    pts = flange_polyline(rng, size)
    width = size * rng.uniform(0.3, 0.9)
    mid_area = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) * width
    h = expected_spacing(2.0 * mid_area)
    t = h * rng.uniform(*THICKNESS_H)
    outline, off, nrm = thickened(pts, t)
    segs = [("line", outline[i], outline[(i + 1) % len(outline)]) for i in range(len(outline))]
    s = bp.prism(bp.wire_from_segments(segs), width)
    log = [f"sheet({len(pts) - 1} flanges, t={t:.5f}={t / h:.2f}h)"]
    # bends: rolled (inner radius r, outer r + t: concentric, tangent to the flanges) or left sharp
    fillet = BRepFilletAPI_MakeFillet(s)
    rolled = 0
    for j in range(1, len(pts) - 1):
        if rng.random() < 0.6:
            r = t * rng.uniform(0.5, 3.0)
            (ax, ay), (bx, by) = pts[j] - pts[j - 1], pts[j + 1] - pts[j]
            left_turn = ax * by - ay * bx > 0
            inner, outer = (off[j], pts[j]) if left_turn else (pts[j], off[j])
            ei, eo = edges_along_z_at(s, inner, 1e-6 * size), edges_along_z_at(s, outer, 1e-6 * size)
            if len(ei) == 1 and len(eo) == 1:
                fillet.Add(float(r), ei[0]); fillet.Add(float(r + t), eo[0]); rolled += 1
    if rolled:
        fillet.Build()
        if fillet.IsDone() and bp.is_good(fillet.Shape()):
            s = fillet.Shape()
            log.append(f"bends rolled {rolled}/{len(pts) - 2}")
    # holes through the flanges, away from the bends
    for _ in range(int(rng.integers(0, 5))):
        i = int(rng.integers(len(pts) - 1))
        seg = np.linalg.norm(pts[i + 1] - pts[i])
        r = min(t * rng.uniform(1.5, 6.0), 0.2 * seg, 0.2 * width)
        at = pts[i] + rng.uniform(0.3, 0.7) * (pts[i + 1] - pts[i]) + 0.5 * t * nrm[i]
        z = width * rng.uniform(0.25, 0.75)
        try:
            out = bp.cut(s, through_hole((at[0], at[1], z), (nrm[i][0], nrm[i][1], 0.0), r, 6 * t))
            if bp.is_good(out):
                s = out; log.append(f"hole(r={r / t:.1f}t)")
        except Exception:  # OCC raises Standard_Failure on booleans it cannot finish
            log.append("hole:failed")
    # a notch at a free edge (z = 0 or z = width) of a flange
    if rng.random() < 0.5:
        i = int(rng.integers(len(pts) - 1))
        seg = np.linalg.norm(pts[i + 1] - pts[i])
        d = (pts[i + 1] - pts[i]) / seg
        a, depth = seg * rng.uniform(0.1, 0.3), width * rng.uniform(0.1, 0.3)
        c = pts[i] + rng.uniform(0.35, 0.65) * (pts[i + 1] - pts[i]) + 0.5 * t * nrm[i]
        z0 = -1.0 if rng.random() < 0.5 else width - depth
        tool = bp.box(-a / 2, -3 * t, z0, a, 6 * t, depth + 1.0)
        tool = bp.translated(bp.rotated(tool, (0, 0, 1), math.degrees(math.atan2(d[1], d[0]))), (c[0], c[1], 0))
        try:
            out = bp.cut(s, tool)
            if bp.is_good(out):
                s = out; log.append("notch")
        except Exception:
            log.append("notch:failed")
    return s, log


# ----------------------------------------------------------------------------------------- hollowed bodies
def hollowed_body(rng, size):
    s, desc = bp.random_base(rng, size)
    if not bp.is_good(s):
        raise RuntimeError("invalid base")
    lo, hi = bp.bbox(s)
    h = expected_spacing(2.0 * bp.surface_area(s))
    t = h * rng.uniform(*THICKNESS_H)
    s = bp.hollow(s, hi, t)
    return s, [desc, f"shell(t={t:.5f}={t / h:.2f}h)"]


def build_sheet_part(rng):
    size = float(rng.uniform(1.0, 3.0))
    return sheet_metal(rng, size) if rng.random() < 0.6 else hollowed_body(rng, size)
