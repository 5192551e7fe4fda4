#!/usr/bin/env python3
"""Thread, session and batch layouts of the server for one large request, by measurement.

    python3 bench/threads.py [--points 100000] [--reps 2] [--model ga]   # bench/results/THREADS.md (+ .json)

The real server (`target/release/geoattn serve`) answers the same cloud (normals + sharp, raw f32 body, JSON answer)
under each layout: `--threads` intra-op threads per ONNX Runtime session, `--sessions` sessions per model (batches
that run at once) and `--max-batch` patches per run. Layouts alternate within each repetition, one server at a
time, a warm-up request first; the figures are medians of wall time (request sent to last byte) and of the server
process's CPU seconds. Many small concurrent requests are `bench/run.py --sections sweep`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))
import run as bench  # noqa: E402


def layouts(cores: int) -> list[tuple[str, int, int, int]]:
    """(label, threads, sessions, max_batch); the first row is the server's default on this machine."""
    return [
        (f"default: {cores} sessions x 1 thread, batch 1", 1, cores, 1),
        (f"1 session x {cores} threads, batch 1", cores, 1, 1),
        ("1 session x 1 thread, batch 1", 1, 1, 1),
        (f"{cores} sessions x 1 thread, batch 2", 1, cores, 2),
        (f"{cores} sessions x 1 thread, batch 4", 1, cores, 4),
        (f"{cores} sessions x {cores} threads, batch 1", cores, cores, 1),
    ]


def measure(binary: Path, pts, model: str, threads: int, sessions: int, max_batch: int, log_name: str) -> dict:
    srv = bench.Server(binary, REPO / "models", threads, max_batch=max_batch, delay_ms=0,
                       log_path=REPO / "bench/out/logs" / log_name, extra_args=("--sessions", str(sessions)))
    try:
        query = f"model={model}&outputs=normals,sharp"
        srv.predict(bench.cloud(5000, seed=99), query)
        c0 = srv.cpu_seconds()
        status, body, wall = srv.predict(pts, query)
        cpu = srv.cpu_seconds() - c0
        if status != 200:
            raise RuntimeError(f"{log_name}: HTTP {status}: {body[:200]!r}")
        return {"wall_s": wall, "cpu_s": cpu, "patches": json.loads(body)["patches"]}
    finally:
        srv.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--model", default="ga")
    ap.add_argument("--binary", type=Path, default=REPO / "target/release/geoattn")
    ap.add_argument("--out", type=Path, default=REPO / "bench/results")
    a = ap.parse_args()
    (REPO / "bench/out/logs").mkdir(parents=True, exist_ok=True)
    cores = os.cpu_count() or 1
    mach = bench.machine()
    started = time.time()
    pts = bench.cloud(a.points)
    table = layouts(cores)
    rows = []
    for rep in range(a.reps):
        for label, threads, sessions, max_batch in table:
            r = measure(a.binary, pts, a.model, threads, sessions, max_batch, f"server-threads-{threads}x{sessions}-b{max_batch}.log")
            rows.append({"layout": label, "threads": threads, "sessions": sessions, "max_batch": max_batch, "rep": rep, **r})
            bench.log(f"[threads] {label}: {r['wall_s']:.2f} s wall, {r['cpu_s']:.2f} s CPU, {r['patches']} patches")
    base = bench.med([r["wall_s"] for r in rows if r["layout"] == table[0][0]])
    L = ["# Server layouts for one large request\n",
         f"`python3 bench/threads.py --points {a.points} --reps {a.reps} --model {a.model}` on "
         f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(started))} ({(time.time() - started) / 60:.1f} min), "
         f"{mach['cpu_model']}, {cores} cores; other load at the start: {'; '.join(mach['background']) or 'none'}.\n",
         f"One {a.points:,}-point cloud (`bench/run.py`'s test cloud), `{a.model}` normals + sharp through `POST /v1/predict`, "
         f"{rows[0]['patches']} patches; median of {a.reps} alternated runs, a fresh server per run. Ratio = wall / the default's.\n",
         "| layout | `--threads` | `--sessions` | `--max-batch` | wall s | server CPU s | wall / default |",
         "|---|---:|---:|---:|---:|---:|---:|"]
    for label, threads, sessions, max_batch in table:
        rs = [r for r in rows if r["layout"] == label]
        w, c = bench.med([r["wall_s"] for r in rs]), bench.med([r["cpu_s"] for r in rs])
        L.append(f"| {label} | {threads} | {sessions} | {max_batch} | {w:.2f} | {c:.2f} | {w / base:.2f} |")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "THREADS.md").write_text("\n".join(L) + "\n")
    (a.out / "threads.json").write_text(json.dumps({"machine": mach, "rows": rows}, indent=1))
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
