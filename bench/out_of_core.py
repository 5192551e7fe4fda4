#!/usr/bin/env python3
"""Clouds larger than memory: `geoattn predict --memory-limit` against the same run in memory, and how time and peak
memory grow with the cloud.

Each cloud is a floor of real ABC parts (../shared/data/abc, read through models/training/data.py): K copies of the
16 meshes, each scaled into a unit cube and set on a square grid 1.4 units apart, sampled uniformly over its area
with max(16, points / 1M) copies, written as a binary PLY (x y z float) a copy at a time, so that a 100M-point file
is made in bounded memory. Its CAD normals (outward) are kept beside it for clouds up to --truth-max points.

    python3 bench/out_of_core.py --compare 4000000 --model pca --limit 600M      # chunked against in memory
    python3 bench/out_of_core.py --compare 4000000 --model ga --limit 1G
    python3 bench/out_of_core.py --compare 4000000 --model pca --limit 600M --part 00000830   # one part, cut
    python3 bench/out_of_core.py --scale 1000000,10000000,30000000,100000000 --model pca   # default limit
    python3 bench/out_of_core.py --compare 4000000 --limit 600M --format laz              # a LAZ of the floor
    python3 bench/out_of_core.py --compare 4000000 --limit 600M --format e57 --orient sensor   # two posed scans
    python3 bench/out_of_core.py --scale 20000000 --format laz                            # default limit
    python3 bench/out_of_core.py --scale 20000000 --format laz --answer same              # a LAZ answer
Peak memory is the process's peak resident size (GNU time's %M). Writes bench/results/out_of_core.{md,json}
(merged with what an earlier run wrote for other cases).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "models" / "training"))
import data  # noqa: E402

IDS = sorted(data.model_paths())
PER_COPY = 1_000_000


def mesh_area(mesh: dict) -> np.ndarray:
    tri = mesh["v"][mesh["f"]]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def write_floor(path: Path, n: int, truth: Path | None, seed: int = 0, part: str | None = None) -> None:
    """n points over a floor of ABC parts to `path` (binary PLY), their outward CAD normals to `truth` (npy); with
    `part`, n points over that one ABC part instead (every chunk cuts through it)."""
    copies = 1 if part else max(16, -(-n // PER_COPY))
    side = int(np.ceil(np.sqrt(copies)))
    counts = [n // copies + (1 if i < n % copies else 0) for i in range(copies)]
    meshes = {}
    rng = np.random.default_rng(seed)
    with open(path, "wb") as f:
        f.write(f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
                f"property float z\nend_header\n".encode())
        normals = np.lib.format.open_memmap(truth, mode="w+", dtype=np.float32, shape=(n, 3)) if truth else None
        at = 0
        for i, m in enumerate(counts):
            mid = part or IDS[i % len(IDS)]
            if mid not in meshes:
                mesh = data.load_mesh(mid)
                lo, hi = mesh["v"].min(0), mesh["v"].max(0)
                meshes[mid] = (mesh, (lo + hi) / 2, (hi - lo).max())
            mesh, centre, extent = meshes[mid]
            fid, bary, _ = data._area_sample(mesh["v"][mesh["f"]], m, rng)
            pts, nrm = data.surface_points(mesh, fid, bary)
            offset = np.array([1.4 * (i % side), 1.4 * (i // side), 0.0])
            pts = ((pts - centre) / extent + offset).astype(np.float32)
            f.write(pts.tobytes())
            if normals is not None:
                normals[at:at + m] = nrm
            at += m
        if normals is not None:
            normals.flush()


def convert(ply: Path, fmt: str) -> tuple[Path, np.ndarray | None]:
    """The floor at `ply` as a scanner file beside it: a LAZ (point format 0, 10 µm scale, written a million points at
    a time), or an E57 (libE57Format through pye57) of two scans, the halves x < and >= the middle, each seen from a
    sensor 2 units above its half and stored in its own frame (a pose of that translation). Returns the file and the
    order its points come back in (the E57's scans reorder the floor; None where the order is the PLY's)."""
    out = ply.with_suffix("." + fmt)
    points = read_ply(ply)
    xyz = np.stack([points["x"], points["y"], points["z"]], 1)
    if fmt == "laz":
        import laspy
        header = laspy.LasHeader(point_format=0, version="1.2")
        header.scales = [1e-5] * 3
        header.offsets = xyz.min(0).astype(np.float64)
        with laspy.open(str(out), mode="w", header=header, do_compress=True) as w:
            for at in range(0, len(xyz), PER_COPY):
                block = xyz[at:at + PER_COPY].astype(np.float64)
                record = laspy.ScaleAwarePointRecord.zeros(len(block), header=header)
                record.x, record.y, record.z = block[:, 0], block[:, 1], block[:, 2]
                w.write_points(record)
        return out, None
    import pye57
    middle = 0.5 * (xyz[:, 0].min() + xyz[:, 0].max())
    halves = [np.flatnonzero(xyz[:, 0] < middle), np.flatnonzero(xyz[:, 0] >= middle)]
    e57 = pye57.E57(str(out), mode="w")
    for s, index in enumerate(halves):
        half = xyz[index].astype(np.float64)
        sensor = np.array([half[:, 0].mean(), half[:, 1].mean(), half[:, 2].max() + 2.0])
        local = half - sensor
        data = {"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2]}
        e57.write_scan_raw(data, name=f"scan {s}", rotation=np.array([1.0, 0.0, 0.0, 0.0]), translation=sensor)
    e57.close()
    return out, np.concatenate(halves)


def read_ply(path: Path) -> np.ndarray:
    """The vertex records of a binary PLY that `geoattn predict` wrote, as a structured array (memory-mapped)."""
    with open(path, "rb") as f:
        head = f.read(4096)
    end = head.index(b"end_header\n") + len(b"end_header\n")
    lines = head[:end].decode().splitlines()
    n = int(next(l for l in lines if l.startswith("element vertex")).split()[2])
    kinds = {"float": "<f4", "double": "<f8", "uchar": "u1", "uint": "<u4"}
    fields = [(l.split()[2], kinds[l.split()[1]]) for l in lines if l.startswith("property")]
    return np.memmap(path, dtype=np.dtype(fields), mode="r", offset=end, shape=(n,))


def run(cmd: list[str]) -> tuple[float, int, str]:
    """Runs cmd; its wall seconds, its peak resident memory in bytes, and its stderr's last line. The peak is GNU
    time's (%M): a child forked from this Python process would count the parent's pages it held before exec."""
    with tempfile.NamedTemporaryFile("r", suffix=".rss") as rss:
        t = time.perf_counter()
        p = subprocess.run(["/usr/bin/time", "-o", rss.name, "-f", "%M", *cmd], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True)
        wall = time.perf_counter() - t
        if p.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr}")
        peak = int(open(rss.name).read().split()[-1]) * 1024
    err = p.stderr.strip()
    return wall, peak, err.splitlines()[-1] if err else ""


def predict(binary: str, cloud: Path, out: Path, model: str, limit: str | None, scratch: Path,
            orient: str = "consistent") -> tuple[float, int, str]:
    cmd = [binary, "predict", str(cloud), "-o", str(out), "--model", model, "--orient", orient,
           "--models-dir", str(REPO / "models"), "--scratch-dir", str(scratch)]
    if limit:
        cmd += ["--memory-limit", limit]
    return run(cmd)


def compare(a, binary: str, work: Path, results: dict) -> None:
    n = a.compare
    name = f"part_{a.part}_{n}" if a.part else f"floor_{n}"
    cloud, truth = work / f"{name}.ply", work / f"{name}_truth.npy"
    if not cloud.exists():
        write_floor(cloud, n, truth, part=a.part)
    t = np.load(truth)
    if a.format != "ply":
        cloud, order = convert(cloud, a.format)
        t = t if order is None else t[order]
    whole, part = work / "whole.ply", work / "chunked.ply"
    t_whole, rss_whole, line_whole = predict(binary, cloud, whole, a.model, "64Gi", work, a.orient)
    t_part, rss_part, line_part = predict(binary, cloud, part, a.model, a.limit, work, a.orient)
    w, p = read_ply(whole), read_ply(part)
    nw = np.stack([w["nx"], w["ny"], w["nz"]], 1)
    np_ = np.stack([p["nx"], p["ny"], p["nz"]], 1)
    cos = np.clip(np.abs((nw * np_).sum(1)), 0, 1)
    row = {
        "points": n, "model": a.model, "limit": a.limit, "cloud": a.part or "floor", "format": a.format,
        "orient": a.orient,
        "whole": {"seconds": round(t_whole, 1), "peak_rss": rss_whole, "outward": float(((nw * t).sum(1) > 0).mean()), "log": line_whole},
        "chunked": {"seconds": round(t_part, 1), "peak_rss": rss_part, "outward": float(((np_ * t).sum(1) > 0).mean()), "log": line_part},
        "sign_agreement": float((((nw * np_).sum(1)) > 0).mean()),
        "within_5deg": float((cos >= np.cos(np.radians(5))).mean()),
        "median_angle_deg": float(np.degrees(np.median(np.arccos(cos)))),
        "sharp_agreement": float((w["sharp"] == p["sharp"]).mean()),
    }
    row["build"] = results["build"]
    key = f"{a.part or 'floor'}/{a.model}/{n}/{a.limit}" + ("" if a.format == "ply" else f"/{a.format}/{a.orient}")
    results.setdefault("compare", {})[key] = row
    print(json.dumps(row, indent=1))


def scale(a, binary: str, work: Path, results: dict) -> None:
    for n in [int(float(s)) for s in a.scale.split(",")]:
        ply = work / f"floor_{n}.ply"
        if not ply.exists():
            write_floor(ply, n, None)
        cloud = ply if a.format == "ply" else convert(ply, a.format)[0]
        answer = "ply" if a.answer == "ply" else a.format
        out = work / f"scaled.{answer}"
        seconds, rss, line = predict(binary, cloud, out, a.model, a.limit, work, a.orient)
        row = {"points": n, "model": a.model, "limit": a.limit or "default", "seconds": round(seconds, 1),
               "peak_rss": rss, "file_bytes": cloud.stat().st_size, "log": line, "format": a.format,
               "answer": answer, "orient": a.orient, "build": results["build"]}
        suffix = "" if a.format == "ply" else f"/{a.format}/{a.orient}" + ("" if answer == "ply" else f"/{answer}")
        results.setdefault("scale", {})[f"{a.model}/{n}/{a.limit or 'default'}{suffix}"] = row
        print(json.dumps(row))
        out.unlink()
        if cloud != ply:
            cloud.unlink()
        if n > a.keep_max:
            ply.unlink()


def markdown(results: dict) -> str:
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    L = ["# Out of core: `geoattn predict --memory-limit`", "",
         f"Machine: {os.cpu_count()} cores, {cpu}; each row's build in its report line. Command: `python3 bench/out_of_core.py`",
         "(see its docstring); clouds",
         "are floors of the 16 ABC parts or one part (binary PLY, or a LAZ or a two-scan E57 made from it); peak memory is",
         "the process's peak resident size.", ""]
    if results.get("compare"):
        L += ["## Chunked against the same run in memory", "",
              "| cloud | file | `--orient` | model | points | limit | in memory: s / peak MiB / outward | chunked: s / peak MiB / outward | signs agree | within 5° | sharp agree |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in results["compare"].values():
            w, c = r["whole"], r["chunked"]
            L.append(f"| {r.get('cloud', 'floor')} | {r.get('format', 'ply')} | {r.get('orient', 'consistent')} | {r['model']} | {r['points']:,} | {r['limit']} | {w['seconds']} / {w['peak_rss'] >> 20} / {w['outward']:.4f} "
                     f"| {c['seconds']} / {c['peak_rss'] >> 20} / {c['outward']:.4f} | {r['sign_agreement']:.5f} "
                     f"| {r['within_5deg']:.5f} | {r['sharp_agreement']:.5f} |")
        L += ["", "The chunked runs' report lines:", ""] + [f"- {r['model']} {r['points']:,} ({r.get('format', 'ply')}, build {r.get('build', '?')}): `{r['chunked']['log']}`" for r in results["compare"].values()]
        L.append("")
    if results.get("scale"):
        L += ["## Growth with the cloud", "", "| model | file → answer | `--orient` | points | limit | seconds | peak MiB | points/s |", "|---|---|---|---|---|---|---|---|"]
        for r in sorted(results["scale"].values(), key=lambda r: (r["model"], r.get("format", "ply"), r.get("answer", "ply"), r["points"])):
            L.append(f"| {r['model']} | {r.get('format', 'ply')} → {r.get('answer', 'ply')} | {r.get('orient', 'consistent')} | {r['points']:,} | {r['limit']} | {r['seconds']} | {r['peak_rss'] >> 20} | {r['points'] / r['seconds']:,.0f} |")
        L += ["", "Report lines:", ""] + [f"- {r['model']} {r['points']:,} ({r.get('format', 'ply')}, build {r.get('build', '?')}): `{r['log']}`" for r in results["scale"].values()]
    return "\n".join(L) + "\n"


def plot(results: dict, path: Path) -> bool:
    """Time and peak memory against points, per model (log-log), to `path`; False without matplotlib."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    rows = [r for r in results.get("scale", {}).values() if r.get("format", "ply") == "ply"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for model in sorted({r["model"] for r in rows}):
        mine = sorted((r for r in rows if r["model"] == model), key=lambda r: r["points"])
        n = [r["points"] for r in mine]
        left.plot(n, [r["seconds"] for r in mine], "o-", label=model)
        right.plot(n, [r["peak_rss"] / 2**30 for r in mine], "o-", label=model)
    for ax, what in ((left, "seconds"), (right, "peak resident memory, GiB")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("points")
        ax.set_ylabel(what)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle("geoattn predict --orient consistent, default memory limit")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--compare", type=lambda s: int(float(s)), help="points of the cloud run both ways")
    ap.add_argument("--scale", help="comma-separated cloud sizes, each run once with --limit (or the default)")
    ap.add_argument("--model", default="pca")
    ap.add_argument("--part", help="one ABC part (an id) sampled with all the points instead of the floor")
    ap.add_argument("--limit", help="--memory-limit of the chunked runs")
    ap.add_argument("--format", choices=["ply", "laz", "e57"], default="ply",
                    help="the file the cloud is given in (a LAZ or a two-scan E57 made from the PLY)")
    ap.add_argument("--orient", default="consistent", help="--orient of the runs (sensor: an E57's scans)")
    ap.add_argument("--answer", choices=["ply", "same"], default="ply",
                    help="the --scale runs' answer: a PLY, or the input's own format written again")
    ap.add_argument("--binary", default=str(REPO / "target" / "release" / "geoattn"))
    ap.add_argument("--work", type=Path, help="where clouds and outputs go (default: a temporary directory)")
    ap.add_argument("--keep-max", type=int, default=10_000_000, help="keep generated clouds up to this size")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "out_of_core")
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="geoattn-ooc-"))
    work.mkdir(parents=True, exist_ok=True)
    results = json.loads(a.out.with_suffix(".json").read_text()) if a.out.with_suffix(".json").exists() else {}
    if a.compare or a.scale:
        build = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        results["build"] = build.stdout.strip() or "?"
    if a.compare:
        compare(a, a.binary, work, results)
    if a.scale:
        scale(a, a.binary, work, results)
    a.out.with_suffix(".json").write_text(json.dumps(results, indent=1) + "\n")
    text = markdown(results)
    if results.get("scale") and plot(results, a.out.with_suffix(".png")):
        text += f"\n![time and peak memory against points]({a.out.with_suffix('.png').name})\n"
    a.out.with_suffix(".md").write_text(text)
    print(f"wrote {a.out}.md")


if __name__ == "__main__":
    main()
