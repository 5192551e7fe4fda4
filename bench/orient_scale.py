#!/usr/bin/env python3
"""Normal orientation at scale: 100k to 10M points from real ABC parts, against the outward CAD normals.

Each cloud is drawn uniformly at random over the area of an ABC mesh (../shared/data/abc, read through the
training pipeline's models/training/data.py), with the CAD normal of every point as ground truth. For each:

- `geoattn bench --input cloud.npy --models pca --orient consistent` — the orientation stage alone, timed by
  the server's own pipeline (`orient_ms`, mean of the --repeat runs but the first, a warm-up), and pca for reference;
- `geoattn predict cloud.npy --model pca --orient consistent` once, for the answer: outward agreement with the
  CAD normals, and the peak resident memory of that whole process (os.wait4);
- up to --scores-max points, the two fairer scores of bench/orient_abc.py as well: agreement where the unoriented
  normal is within 45° of the CAD normal ("where defined"), and the same off coincident CAD shells with opposite
  normals (the contact faces of an assembly's touching bodies, where no orientation agrees with both), with the
  sampling distance h = sqrt(mesh area / points);
- with --server-max N: the same request through a running `geoattn serve` for clouds up to N points (raw f32 in,
  `?model=pca&outputs=normals&orient=consistent`, binary PLY out): its wall time, the server's peak resident
  memory (VmHWM, model sessions included), and whether its normals are the ones `predict` gave, bit for bit;
- with --open3d-max N: Open3D's orient_normals_consistent_tangent_plane(10) on the same cloud with Open3D's own
  estimate_normals(KNN 16), for clouds up to N points, in a subprocess killed after --open3d-timeout seconds.

    python3 bench/orient_scale.py                                   # 00000830 at 100k, 1M, 10M
    python3 bench/orient_scale.py --ids 00000830,00009724 --sizes 1000000 --open3d-max 1000000
Writes bench/results/orient_scale.{md,json} (see --out).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

from pathlib import Path

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "models", "training"))
import data  # noqa: E402
import orient_abc  # noqa: E402  (the fairer scores, shared with the 16-model table)

OPEN3D_CHILD = r"""
import sys, time, numpy as np, open3d as o3d
pts = np.load(sys.argv[1]).astype(np.float64)
pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=16))
t = time.perf_counter()
pcd.orient_normals_consistent_tangent_plane(10)
wall = time.perf_counter() - t
np.save(sys.argv[2], np.asarray(pcd.normals, dtype=np.float32))
print(f"OPEN3D_ORIENT_S {wall}")
"""


def mesh_area(mesh: dict) -> float:
    tri = mesh["v"][mesh["f"]]
    return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())


def fair_scores(points: np.ndarray, normals: np.ndarray, truth: np.ndarray, h: float) -> tuple[float, float]:
    """(outward where defined, outward where defined and off coincident shells), as bench/orient_abc.py scores."""
    dist, nb = orient_abc.nearest(points)
    shells = orient_abc.coincident_opposite(points, truth, h, dist, nb)
    where_defined, _, off_shells = orient_abc.defined_scores(normals, truth, shells)
    return where_defined, off_shells


def sample(mesh: dict, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n points uniformly over the area of `mesh` (data.load_mesh), and their (interpolated) outward CAD normals."""
    fid, bary, _ = data._area_sample(mesh["v"][mesh["f"]], n, np.random.default_rng(seed))
    pts, nrm = data.surface_points(mesh, fid, bary)
    return pts.astype(np.float32), nrm.astype(np.float32)


def predict_peak(cmd: list[str]) -> tuple[float, int]:
    """Runs cmd; returns its wall seconds and the peak resident memory of that process, in bytes."""
    t = time.perf_counter()
    pid = os.spawnv(os.P_NOWAIT, cmd[0], cmd)
    _, status, usage = os.wait4(pid, 0)
    wall = time.perf_counter() - t
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with {os.waitstatus_to_exitcode(status)}")
    return wall, usage.ru_maxrss * 1024  # Linux reports KiB


def geoattn_bench(binary: str, models: str, cloud: str, points: int, repeat: int) -> dict[str, float]:
    out = subprocess.run(
        [binary, "bench", "--input", cloud, "--models", "pca", "--orient", "consistent", "--tiling-patch-points", "",
         "--repeat", str(repeat), "--models-dir", models, "--max-points", str(max(points, 1))],
        check=True, capture_output=True, text=True,
    ).stdout
    header = next(line for line in out.splitlines() if line.startswith("model"))
    row = next(line for line in out.splitlines() if line.startswith("pca "))
    cols = dict(zip(header.split(), row.split()))
    return {"pca_ms": float(cols["infer_ms"]), "orient_ms": float(cols["orient_ms"]), "total_ms": float(cols["total_ms"])}


def read_ply_normals(body: bytes) -> np.ndarray:
    """The nx, ny, nz of a binary little-endian PLY whose vertex properties are all floats (the server's answer)."""
    end = body.index(b"end_header\n") + len(b"end_header\n")
    names = [line.split()[2] for line in body[:end].decode().splitlines() if line.startswith("property float ")]
    rows = np.frombuffer(body, dtype=np.dtype([(n, "<f4") for n in names]), offset=end)
    return np.stack([rows["nx"], rows["ny"], rows["nz"]], axis=1)


def server_orient(binary: str, models: str, pts: np.ndarray, work: str) -> dict:
    """One orient=consistent request for `pts` to a fresh `geoattn serve`, sized for it; returns the normals, wall
    seconds of the request and the server's peak RSS before and after it."""
    import run  # bench/run.py's Server

    n = len(pts)
    srv = run.Server(binary, models, 1, log_path=Path(work) / "server.log",
                     extra_args=("--max-points", str(n), "--max-body-bytes", str(n * 12 + (1 << 20))))
    try:
        before = srv.proc_status()["VmHWM"]
        status, answer, wall = srv.predict(pts, "model=pca&outputs=normals&orient=consistent", accept="application/x-ply")
        assert status == 200, answer[:300]
        return {"normals": read_ply_normals(answer), "wall_s": wall, "hwm_before": before,
                "hwm_after": srv.proc_status()["VmHWM"]}
    finally:
        srv.stop()


def open3d_orient(cloud: str, work: str, timeout: float) -> tuple[np.ndarray | None, float | None]:
    dst = os.path.join(work, "o3d.npy")
    try:
        out = subprocess.run([sys.executable, "-c", OPEN3D_CHILD, cloud, dst], capture_output=True, text=True,
                             timeout=timeout, check=True).stdout
    except subprocess.TimeoutExpired:
        return None, None
    wall = float(re.search(r"OPEN3D_ORIENT_S (\S+)", out).group(1))
    return np.load(dst), wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ids", default="00000830", help="comma-separated ABC model ids")
    ap.add_argument("--sizes", default="100000,1000000,10000000")
    ap.add_argument("--repeat", type=int, default=3, help="runs per cloud; the first is a warm-up and not counted")
    ap.add_argument("--open3d-max", type=int, default=0, help="run Open3D on clouds up to this many points")
    ap.add_argument("--open3d-timeout", type=float, default=1800.0)
    ap.add_argument("--server-max", type=int, default=0, help="also send clouds up to this many points to `geoattn serve`")
    ap.add_argument("--scores-max", type=int, default=2_000_000,
                    help="score 'where defined' and 'off coincident shells' on clouds up to this many points (a k-d tree in Python)")
    ap.add_argument("--binary", default=os.path.join(REPO, "target", "release", "geoattn"))
    ap.add_argument("--models-dir", default=os.path.join(REPO, "models"))
    ap.add_argument("--out", default=os.path.join(REPO, "bench", "results", "orient_scale"),
                    help="writes <out>.md and <out>.json")
    args = ap.parse_args()

    rows = []
    with tempfile.TemporaryDirectory() as work:
        for mid in args.ids.split(","):
            mesh = data.load_mesh(mid)
            area = mesh_area(mesh)
            for n in (int(s) for s in args.sizes.split(",")):
                pts, truth = sample(mesh, n)
                src, dst = os.path.join(work, "in.npy"), os.path.join(work, "out.npy")
                np.save(src, pts)
                timing = geoattn_bench(args.binary, args.models_dir, src, n, args.repeat)
                wall, peak = predict_peak([args.binary, "predict", src, "-o", dst, "--model", "pca", "--orient", "consistent",
                                           "--max-points", str(max(n, 1)), "--models-dir", args.models_dir])
                normals = np.load(dst)[:, 3:6]
                agree = float(((normals * truth).sum(1) > 0).mean())
                row = {"id": mid, "points": n, **timing, "predict_wall_s": wall, "predict_peak_rss_bytes": peak,
                       "outward": agree, "where_defined": None, "off_shells": None,
                       "open3d_orient_s": None, "open3d_outward": None,
                       "server_wall_s": None, "server_peak_rss_bytes": None, "server_idle_peak_rss_bytes": None, "server_same": None}
                if n <= args.server_max:
                    served = server_orient(args.binary, args.models_dir, pts, work)
                    row["server_wall_s"], row["server_peak_rss_bytes"] = served["wall_s"], served["hwm_after"]
                    row["server_idle_peak_rss_bytes"] = served["hwm_before"]
                    row["server_same"] = bool(np.array_equal(served["normals"], normals))
                if n <= args.scores_max:
                    row["where_defined"], row["off_shells"] = fair_scores(pts, normals, truth, np.sqrt(area / n))
                if n <= args.open3d_max:
                    o3d_normals, o3d_wall = open3d_orient(src, work, args.open3d_timeout)
                    row["open3d_orient_s"] = o3d_wall if o3d_wall is not None else f"> {args.open3d_timeout:.0f}"
                    if o3d_normals is not None:
                        row["open3d_outward"] = float(((o3d_normals * truth).sum(1) > 0).mean())
                rows.append(row)
                print(json.dumps(row), flush=True)

    def o3d_cell(r):
        s = r["open3d_orient_s"]
        if s is None:
            return "—", "—"
        if isinstance(s, str):
            return f"{s} s (killed)", "—"
        return f"{s:.1f} s ({r['points'] / s / 1e3:.1f} k/s)", f"{100 * r['open3d_outward']:.2f}"

    def pct(x):
        return "—" if x is None else f"{100 * x:.3f}"

    lines = [
        "| ABC model | points | orient s | orient points/s | outward agreement % | where defined % | … and off coincident shells % | pca s | peak RSS, whole `predict` | Open3D orient | Open3D outward % |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    served = any(r["server_wall_s"] is not None for r in rows)
    if served:
        lines[0] += " server request s | server peak RSS (idle) | server = predict |"
        lines[1] += "---:|---:|---|"
    for r in rows:
        o3d_t, o3d_a = o3d_cell(r)
        line = (
            f"| {r['id']} | {r['points']:,} | {r['orient_ms'] / 1e3:.3f} | {r['points'] / (r['orient_ms'] / 1e3) / 1e6:.2f} M | "
            f"{100 * r['outward']:.3f} | {pct(r['where_defined'])} | {pct(r['off_shells'])} | {r['pca_ms'] / 1e3:.3f} | {r['predict_peak_rss_bytes'] / 2**20:,.0f} MiB | {o3d_t} | {o3d_a} |"
        )
        if served:
            if r["server_wall_s"] is None:
                line += " — | — | — |"
            else:
                line += (f" {r['server_wall_s']:.2f} | {r['server_peak_rss_bytes'] / 2**20:,.0f} MiB "
                         f"({r['server_idle_peak_rss_bytes'] / 2**20:,.0f} MiB) | {'yes' if r['server_same'] else 'NO'} |")
        lines.append(line)
    cmd = "python3 bench/orient_scale.py " + " ".join(sys.argv[1:])
    text = (
        f"Command: `{cmd.strip()}` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} cores)\n\n"
        "Clouds drawn uniformly at random over the ABC mesh area (not the even sampling of the training pipeline), "
        "pca normals (k=16). orient s = the pipeline's `orient_ms` for `orient=consistent` (mean of the "
        "`geoattn bench` runs after its warm-up); outward agreement = share of points whose oriented normal has a positive dot "
        "product with the CAD normal, no flip forgiven; where defined / off coincident shells: the same among the points whose "
        "unoriented normal is within 45° of the CAD normal, and of those the ones off coincident CAD shells with opposite "
        "normals (bench/orient_abc.py's scores; — above --scores-max); peak RSS = the whole `geoattn predict` process (read, "
        "pca, orientation, write). Open3D: `orient_normals_consistent_tangent_plane(10)` after its own "
        "`estimate_normals(KNN 16)`, only the orientation timed. Server columns (--server-max): one request to a fresh "
        "`geoattn serve --max-points N` (raw f32 in, binary PLY out, normals only), its wall time from send to last byte, the "
        "server's peak RSS after it (before it, idle, in brackets), and whether its normals equal `predict`'s bit for bit.\n\n"
        + "\n".join(lines) + "\n"
    )
    print("\n" + text)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out + ".md", "w") as f:
        f.write(text)
    with open(args.out + ".json", "w") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
