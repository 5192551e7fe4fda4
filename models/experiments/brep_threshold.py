"""Which dihedral-angle threshold reproduces ABC's own `sharp: true` curve flags? (brep.SHARP_DEG's evidence)

    python3 models/experiments/brep_threshold.py        # reads the 16 meshes of ../shared/data/abc/

For every feature curve of the features yml, the dihedral angle at each of its mesh edges is the angle between the
exact CAD corner normals of the two triangles beside the edge, at the edge's vertices (ABC stores one normal per
triangle corner, so both sides of a feature curve are exact). A curve's angle is the median over its edges. Prints
how many sharp / non-sharp curves fall above each threshold.
"""
from __future__ import annotations

import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.join(os.path.dirname(HERE), "training")
sys.path.insert(0, TRAINING)
import data  # noqa: E402


def curve_angles(mid):
    import yaml
    obj, yml = data.model_paths()[mid]
    v, vn, f, fn = data.parse_obj(obj)
    with open(yml) as fh:
        txt = fh.read()
    cut = txt.find("\nsurfaces:")
    doc = yaml.load(txt[:cut] if cut >= 0 else txt, Loader=yaml.CSafeLoader) or {}
    # edge (a<b) -> list of (triangle, corner of a, corner of b)
    side = {}
    for t, tri in enumerate(f):
        for c in range(3):
            a, b = tri[c], tri[(c + 1) % 3]
            key = (a, b) if a < b else (b, a)
            ca, cb = (c, (c + 1) % 3) if a < b else ((c + 1) % 3, c)
            side.setdefault(key, []).append((t, ca, cb))
    unit = vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
    out = []
    for c in doc.get("curves") or []:
        idx = c.get("vert_indices") or []
        angs = []
        for a, b in zip(idx[:-1], idx[1:]):
            s = side.get((a, b) if a < b else (b, a))
            if not s or len(s) != 2:
                continue
            (t1, a1, b1), (t2, a2, b2) = s
            for k1, k2 in ((a1, a2), (b1, b2)):
                cos = float(np.clip(unit[fn[t1, k1]] @ unit[fn[t2, k2]], -1, 1))
                angs.append(np.degrees(np.arccos(cos)))
        if angs:
            out.append((bool(c.get("sharp")), float(np.median(angs))))
    return out


def main():
    rows = []
    for mid in sorted(data.model_paths()):
        rows += curve_angles(mid)
    sharp = np.array([a for s, a in rows if s])
    smooth = np.array([a for s, a in rows if not s])
    print(f"{len(rows)} curves with two-sided mesh edges: {len(sharp)} sharp, {len(smooth)} not sharp")
    print(f"sharp curves' angle percentiles 1/5/50: {np.percentile(sharp, [1, 5, 50]).round(2)}")
    print(f"non-sharp curves' angle percentiles 50/95/99/max: {np.percentile(smooth, [50, 95, 99, 100]).round(2)}")
    print("threshold  sharp>t  non-sharp>t  balanced accuracy")
    for t in (1, 5, 10, 15, 20, 25, 30, 35, 40, 45, 60):
        tpr, fpr = (sharp > t).mean(), (smooth > t).mean()
        print(f"{t:9d}  {tpr:7.4f}  {fpr:11.4f}  {0.5 * (tpr + 1 - fpr):.4f}")


if __name__ == "__main__":
    sys.exit(main())
