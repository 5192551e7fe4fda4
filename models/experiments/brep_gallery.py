"""Gallery of B-rep training clouds for the model card: sharp points red, the rest grey shaded by their normal.

    OMP_NUM_THREADS=1 nice -n 15 python3 models/experiments/brep_gallery.py    # -> models/brep_gallery.png

Each panel is an orthographic view drawn far-to-near (painter's order) so that near surfaces hide far ones;
points whose normal faces away from the viewer are not drawn, which also shows that normals point outward.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
TRAINING = os.path.join(os.path.dirname(HERE), "training")
sys.path.insert(0, TRAINING)
import brep  # noqa: E402
import brep_parts  # noqa: E402


def view_matrix(azim_deg, elev_deg):
    a, e = np.radians(azim_deg), np.radians(elev_deg)
    fwd = -np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])  # camera looks along fwd
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return np.stack([right, up, -fwd])  # rows: screen x, screen y, toward the viewer


def draw(ax, cloud, title, azim=-55, elev=28, max_points=40000, seed=0):
    p, n, s = cloud["points"].astype(np.float64), cloud["normals"].astype(np.float64), cloud["sharp"]
    rng = np.random.default_rng(seed)
    if len(p) > max_points:
        i = rng.choice(len(p), max_points, replace=False)
        p, n, s = p[i], n[i], s[i]
    M = view_matrix(azim, elev)
    q, m = (p - p.mean(0)) @ M.T, n @ M.T
    front = m[:, 2] > 0
    q, m, s = q[front], m[front], s[front]
    light = np.array([-0.4, 0.5, 0.77])
    shade = 0.35 + 0.6 * np.clip(m @ light, 0, 1)
    col = np.repeat(shade[:, None], 3, 1)
    col[s] = [0.85, 0.1, 0.1]
    o = np.argsort(q[:, 2])
    ax.scatter(q[o, 0], q[o, 1], c=col[o], s=2.5, linewidths=0, rasterized=True)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(title, fontsize=7)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="3,25,14,42,67,10", help="generated parts (brep_parts seeds)")
    ap.add_argument("--sheets", default="0,5", help="thin-walled parts (brep_sheets seeds)")
    ap.add_argument("--step", default="00000036,00000060", help="real STEP parts (ABC ids)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(HERE), "brep_gallery.png"))
    a = ap.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    items = [(brep_parts.load_cloud(int(s)), f"generated seed {s}") for s in a.seeds.split(",") if s]
    items += [(brep_parts.load_cloud(int(s), family="sheets"), f"thin-walled seed {s}")
              for s in a.sheets.split(",") if s]
    items += [(brep.load_step_cloud(m), f"real ABC {m} (STEP)") for m in a.step.split(",") if m]
    cols = 5
    rows = (len(items) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), dpi=100)
    for ax in np.ravel(axes):
        ax.set_axis_off()
    for ax, (c, t) in zip(np.ravel(axes), items):
        draw(ax, c, f"{t}\n{len(c['points'])} pts, {c['sharp'].mean()*100:.1f}% sharp")
    fig.tight_layout(pad=0.8)
    # a palette PNG: the figure is grey shades and one red, so 64 colours keep it under the repository's size limit
    import io
    from PIL import Image
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    Image.open(buf).convert("RGB").quantize(64).save(a.out, optimize=True)
    print(f"wrote {a.out} ({os.path.getsize(a.out)/1024:.0f} KB)")


if __name__ == "__main__":
    sys.exit(main())
