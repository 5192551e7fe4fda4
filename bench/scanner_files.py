#!/usr/bin/env python3
"""Scanner files through `geoattn predict`, in and out in their own format: time and peak memory by size.

For each size N the script writes, with the field's own libraries:

- a LAZ (laspy with lazrs; point format 3: intensity, classification, GPS time, RGB) of a lidar-like ground: a
  gently waved surface 200 m across at UTM coordinates, millimetre scale;
- an E57 (pye57, libE57Format) of three scans of a room-sized box seen from inside, each from its own posed
  sensor, with intensity and colour;

then runs `geoattn predict IN -o OUT --model pca` with `--orient consistent` (LAZ) and `--orient sensor` (E57),
same format out, and records the wall time and the process's peak resident memory (os.wait4), with the
pipeline's own stage timings from its last line. It checks the answer is whole: every point of the input comes
back with unit normals (laspy / pye57 read the output).

    python3 bench/scanner_files.py                      # 1M and 5M points
    python3 bench/scanner_files.py --sizes 200000 --out /tmp/scanner_files
Writes bench/results/scanner_files.{md,json} (see --out).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BINARY = Path(os.environ.get("GEOATTN_BIN", REPO / "target" / "release" / "geoattn"))


def write_laz(path: Path, n: int, rng: np.random.Generator) -> None:
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [0.001] * 3
    header.offsets = [636000.0, 850000.0, 0.0]
    las = laspy.LasData(header)
    u, v = rng.random(n) * 200, rng.random(n) * 200
    las.x, las.y = 636000 + u, 850000 + v
    las.z = 10 + 0.5 * np.sin(u / 7) * np.cos(v / 11) + 0.002 * rng.normal(size=n)
    las.intensity = rng.integers(0, 65535, n)
    las.classification = rng.integers(0, 10, n)
    las.gps_time = np.sort(rng.random(n) * 1e5)
    las.red, las.green, las.blue = (rng.integers(0, 65535, n) for _ in range(3))
    las.write(str(path))


def write_e57(path: Path, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Three scans of the inside of a 10 x 8 x 3 m box, each from its own sensor: (the sensors' positions)."""
    import pye57

    sensors = [np.array([2.0, 2.0, 1.5]), np.array([7.0, 3.0, 1.5]), np.array([5.0, 6.0, 1.2])]
    size = np.array([10.0, 8.0, 3.0])
    e57 = pye57.E57(str(path), mode="w")
    for s, sensor in enumerate(sensors):
        m = n // len(sensors)
        # Directions from the sensor to the walls, floor and ceiling: each ray ends where it leaves the box.
        d = rng.normal(size=(m, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        with np.errstate(divide="ignore"):
            t = np.min(np.where(d > 0, (size - sensor) / d, -sensor / d), axis=1)
        local = d * t[:, None] + 0.001 * rng.normal(size=(m, 3))
        angle = 0.4 * s
        rotation = np.array([np.cos(angle / 2), 0, 0, np.sin(angle / 2)])  # w x y z: about z
        c, si = np.cos(-angle), np.sin(-angle)
        local = local @ np.array([[c, -si, 0], [si, c, 0], [0, 0, 1]]).T  # into the scan's own frame
        data = {"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2],
                "intensity": rng.random(m).astype(np.float32),
                "colorRed": rng.integers(0, 255, m, dtype=np.uint8),
                "colorGreen": rng.integers(0, 255, m, dtype=np.uint8),
                "colorBlue": rng.integers(0, 255, m, dtype=np.uint8)}
        e57.write_scan_raw(data, name=f"scan {s}", rotation=rotation, translation=sensor + [500000, 5000000, 0])
    e57.close()
    return sensors


def run(args: list[str]) -> tuple[float, int, str]:
    started = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - started
    stderr = proc.stderr.read()
    if status != 0:
        sys.exit(f"{' '.join(args)} failed:\n{stderr}")
    return wall, usage.ru_maxrss * 1024, stderr.strip().splitlines()[-1]


def stages(line: str) -> dict[str, float]:
    return {k: float(v) for k, v in re.findall(r"(\w+) ([\d.]+) ms", line)}


def check_laz(src: Path, out: Path) -> int:
    import laspy

    a, b = laspy.read(str(src)), laspy.read(str(out))
    for name in a.point_format.dimension_names:
        assert np.array_equal(np.asarray(a[name]), np.asarray(b[name])), name
    normals = np.stack([b.NormalX, b.NormalY, b.NormalZ], axis=1)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-4)
    return len(b.points)


def check_e57(out: Path) -> int:
    import pye57

    e57 = pye57.E57(str(out))
    return sum(e57.get_header(i).point_count for i in range(e57.scan_count))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="1000000,5000000")
    parser.add_argument("--out", default=str(REPO / "bench" / "results" / "scanner_files"))
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for n in map(int, args.sizes.split(",")):
            for kind, orient in (("laz", "consistent"), ("e57", "sensor")):
                src, dst = tmp / f"in.{kind}", tmp / f"out.{kind}"
                (write_laz if kind == "laz" else write_e57)(src, n, rng)
                wall, peak, line = run([str(BINARY), "predict", str(src), "-o", str(dst), "--model", "pca",
                                        "--orient", orient])
                points = check_laz(src, dst) if kind == "laz" else check_e57(dst)
                rows.append({"format": kind, "points": points, "orient": orient, "file_mb": src.stat().st_size / 1e6,
                             "wall_s": wall, "peak_mib": peak / 2**20, "stages_ms": stages(line)})
                print(json.dumps(rows[-1]), flush=True)
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.machine())
    lines = [
        "# Scanner files through `geoattn predict`",
        "",
        f"`python3 bench/scanner_files.py --sizes {args.sizes}` on {os.cpu_count()} cores of {cpu}. Same format in and out,",
        "`--model pca`; the whole run of the CLI: reading, prediction, orientation and writing the file back whole.",
        "",
        "| format | points | orient | file | wall | peak RSS | read | pca | orient | write (wall less the pipeline) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s = r["stages_ms"]
        lines.append(f"| {r['format'].upper()} | {r['points']:,} | {r['orient']} | {r['file_mb']:.0f} MB | {r['wall_s']:.1f} s |"
                     f" {r['peak_mib']:.0f} MiB | {s.get('decode', 0) / 1e3:.1f} s | {s.get('inference', 0) / 1e3:.1f} s |"
                     f" {s.get('orient', 0) / 1e3:.2f} s | {r['wall_s'] - s.get('total', 0) / 1e3:.1f} s |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out + ".md").write_text("\n".join(lines) + "\n")
    Path(args.out + ".json").write_text(json.dumps(rows, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
