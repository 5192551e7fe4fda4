#!/usr/bin/env python3
"""Why the server spends more than raw ONNX Runtime: its two heads (normals and sharp) run at the same time,
each session with --threads intra-op threads, so on 2 cores 2 x 2 threads compete (and ORT's worker threads
spin while they wait). This re-creates that in Python on the same patches and compares thread layouts, then
times the real server with --threads 1 and 2 on the same cloud.

    python3 bench/threads.py [--points 10000] [--reps 2]      # writes bench/results/THREADS.md (+ .json)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))
import run as bench  # noqa: E402


def sessions(model: str, threads: int, spin: bool):
    import onnxruntime as ort

    out = []
    for task in ("normals", "sharp"):
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
        out.append(ort.InferenceSession(str(REPO / "models" / f"{model}-{task}.onnx"), so, providers=["CPUExecutionProvider"]))
    return out


def run_head(sess, points, patches, batch):
    name = sess.get_inputs()[0].name
    for i in range(0, len(patches), batch):
        sess.run(None, {name: points[patches[i : i + batch]]})


def layout(points, patches, model, threads, spin, concurrent, batch=4):
    ss = sessions(model, threads, spin)
    run_head(ss[0], points, patches[:1], 1)  # warm
    run_head(ss[1], points, patches[:1], 1)
    c0 = time.process_time()
    t = time.perf_counter()
    if concurrent:
        ths = [threading.Thread(target=run_head, args=(s, points, patches, batch)) for s in ss]
        for th in ths:
            th.start()
        for th in ths:
            th.join()
    else:
        for s in ss:
            run_head(s, points, patches, batch)
    return time.perf_counter() - t, time.process_time() - c0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=10_000)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--model", default="ga")
    ap.add_argument("--binary", type=Path, default=REPO / "target/release/geoattn")
    ap.add_argument("--out", type=Path, default=REPO / "bench/results")
    a = ap.parse_args()
    cores = os.cpu_count()
    pts = bench.cloud(a.points)
    patches, _, _ = bench.tile_ckdtree(pts, 1024, 512)
    layouts = [
        ("raw: heads one after the other", cores, True, False),
        ("raw: heads at once, 2 x threads", cores, True, True),
        ("raw: heads at once, 2 x threads, no spinning", cores, False, True),
        ("raw: heads at once, 1 thread each", 1, True, True),
    ]
    rows = []
    for rep in range(a.reps):
        for label, threads, spin, conc in layouts:
            wall, cpu = layout(pts, patches, a.model, threads, spin, conc)
            rows.append({"what": label, "threads": threads, "spin": spin, "concurrent": conc, "rep": rep, "wall_s": wall, "cpu_s": cpu})
            bench.log(f"[threads] {label}: {wall:.2f} s wall, {cpu:.2f} s CPU")
        for threads in (cores, 1):
            srv = bench.Server(a.binary, REPO / "models", threads, log_path=REPO / f"bench/out/logs/server-threads-{threads}.log")
            try:
                q = f"model={a.model}&outputs=normals,sharp"
                srv.predict(bench.cloud(2000, seed=99), q)
                c0 = srv.cpu_seconds()
                status, body, wall = srv.predict(pts, q)
                cpu = srv.cpu_seconds() - c0
                assert status == 200, body[:200]
                rows.append({"what": f"server --threads {threads}", "threads": threads, "spin": True, "concurrent": True, "rep": rep, "wall_s": wall, "cpu_s": cpu,
                             "patches": json.loads(body)["patches"]})
                bench.log(f"[threads] server --threads {threads}: {wall:.2f} s wall, {cpu:.2f} s CPU")
            finally:
                srv.stop()
    names = list(dict.fromkeys(r["what"] for r in rows))
    base = bench.med([r["wall_s"] for r in rows if r["what"] == names[0]])
    mach = bench.machine()
    L = ["# Thread layout experiment\n",
         f"`python3 bench/threads.py --points {a.points} --reps {a.reps}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
         f"{mach['cpu_model']}, {cores} cores, shared with: {'; '.join(mach['background']) or 'nothing else'}.\n",
         f"Same {len(patches)} patches of a {a.points:,}-point cloud (the server's tiling), `{a.model}` normals + sharp, batch 4. "
         "Median wall and CPU seconds over the repetitions (raw and server rows interleaved); ratio = wall / first row.\n",
         "| layout | intra-op threads per session | spinning | wall s | CPU s | wall / sequential raw |", "|---|---:|---|---:|---:|---:|"]
    for n in names:
        rs = [r for r in rows if r["what"] == n]
        w, c = bench.med([r["wall_s"] for r in rs]), bench.med([r["cpu_s"] for r in rs])
        L.append(f"| {n} | {rs[0]['threads']} | {'on' if rs[0]['spin'] else 'off'} | {w:.2f} | {c:.2f} | {w / base:.3f} |")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "THREADS.md").write_text("\n".join(L) + "\n")
    (a.out / "threads.json").write_text(json.dumps(rows, indent=1))
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
