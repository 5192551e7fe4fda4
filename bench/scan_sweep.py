#!/usr/bin/env python3
"""Scanner-mode cost over a scan: a line scanner's sweep through gRPC PredictStream, frame by frame.

    python3 bench/scan_sweep.py [--model pca] [--points 100000] [--frames 40] [--binary target/release/geoattn]
                                [--out bench/results/scan_sweep.md]

The cloud (points on the surface of a box with a bumpy lid, so that it has flat faces, curved ones and sharp
edges) is sorted along x and cut into `--frames` consecutive frames, as a line scanner sweeping across it would
send them. Frames go out one at a time, each once the previous one is answered (a scanner slower than the
server), so each frame's latency is its own: from sending it to reading its answer. Then the client
half-closes and the server sends the scan's final message (the whole scan).

Reported: per-frame latency of the first and the last frames (median of 5 each) and their ratio, the server's
own pipeline time for them (`timings.total`: the rest is the client, gRPC and gathering the frame's context), the sum of
the frame latencies, the final message's latency, and a one-shot unary `Predict` of the whole cloud; and how
far the final message is from the one-shot answer (1 - |cos| of the normals, |difference| of the sharp
probabilities). Only 127.0.0.1 is contacted; the server is started by this script and stopped after.
"""
from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import queue
import shlex
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import numpy as np
from geoattn_client._proto.geoattn.v1 import pointcloud_pb2 as pb
from geoattn_client._proto.geoattn.v1 import pointcloud_pb2_grpc as pb_grpc

REPO = Path(__file__).resolve().parent.parent
ORT_LIB = REPO / ".ort" / "lib" / "libonnxruntime.so"
EDGE = 5  # frames at each end of the sweep whose latencies are compared


def cloud(n: int, seed: int = 0) -> np.ndarray:
    """`n` points on a 2 x 1 x 0.5 box whose lid has bumps, in random order."""
    rng = np.random.default_rng(seed)
    size = np.array([2.0, 1.0, 0.5])
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat(2)
    face = rng.choice(6, size=n, p=areas / areas.sum())
    pts = rng.random((n, 3)) * size
    axis, side = face // 2, face % 2
    pts[np.arange(n), axis] = side * size[axis]
    lid = (axis == 2) & (side == 1)
    pts[lid, 2] += 0.05 * np.sin(6 * pts[lid, 0]) * np.cos(5 * pts[lid, 1])
    return pts.astype(np.float32)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def request(points: np.ndarray, model: str) -> pb.PredictRequest:
    return pb.PredictRequest(points_f32le=np.ascontiguousarray(points, np.float32).tobytes(), model=model,
                             outputs=["normals", "sharp"])


def start_server(binary: Path, port: int, points: int) -> subprocess.Popen:
    args = [str(binary), "serve", "--http-addr", "127.0.0.1:0", "--grpc-addr", f"127.0.0.1:{port}",
            "--models-dir", str(REPO / "models"), "--request-timeout-s", "900",
            "--grpc-stream-concurrency", "1", "--grpc-max-stream-points", str(points)]
    env = dict(os.environ, RUST_LOG="warn")
    if ORT_LIB.exists() and "ORT_DYLIB_PATH" not in os.environ:
        env["ORT_DYLIB_PATH"] = str(ORT_LIB)
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=REPO)


def wait_ready(stub: pb_grpc.PointCloudServiceStub, model: str, proc: subprocess.Popen) -> None:
    tiny = request(cloud(2000, seed=1), model)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            sys.exit(f"the server exited with {proc.returncode}")
        try:
            stub.Predict(tiny, timeout=60)
            return
        except grpc.RpcError:
            time.sleep(0.5)
    sys.exit("the server was not ready within 180 s")


def sweep(stub: pb_grpc.PointCloudServiceStub, frames: list[np.ndarray], model: str):
    """Per-frame latencies (s), the server's own time per frame (its pipeline's `timings.total`, s), and the
    final message's latency and answer."""
    answered: queue.Queue = queue.Queue()
    sent: list[float] = []

    def outbound():
        for i, f in enumerate(frames):
            if i:
                answered.get()  # the scanner's next frame comes once the last one is answered
            sent.append(time.perf_counter())
            yield pb.Frame(id=i + 1, request=request(f, model), scan_id="sweep", accumulate=True)
        answered.get()
        sent.append(time.perf_counter())  # half-close: the final message is timed from here

    latencies, server, final = [], [], None
    for result in stub.PredictStream(outbound(), timeout=3600):
        now = time.perf_counter()
        if result.error.code:
            sys.exit(f"frame {result.id}: {result.error.code} {result.error.message}")
        if result.final:
            final = (now - sent[-1], result.result)
        else:
            latencies.append(now - sent[len(latencies)])
            server.append(result.result.timings.total / 1e3)
            answered.put(None)
    return latencies, server, final


def unit(normals) -> np.ndarray:
    return np.asarray(normals, np.float32).reshape(-1, 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="pca")
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--binary", type=Path, default=REPO / "target" / "release" / "geoattn")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "scan_sweep.md")
    args = ap.parse_args()

    pts = cloud(args.points)
    pts = pts[np.argsort(pts[:, 0], kind="stable")]
    frames = np.array_split(pts, args.frames)
    port = free_port()
    proc = start_server(args.binary, port, args.points)
    try:
        channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=[("grpc.max_receive_message_length", 1 << 30),
                                                                      ("grpc.max_send_message_length", 1 << 30)])
        stub = pb_grpc.PointCloudServiceStub(channel)
        wait_ready(stub, args.model, proc)
        t = time.perf_counter()
        one_shot = stub.Predict(request(pts, args.model), timeout=3600)
        one_shot_s = time.perf_counter() - t
        latencies, server, (final_s, final) = sweep(stub, frames, args.model)
    finally:
        proc.terminate()
        proc.wait(timeout=30)

    first, last = statistics.median(latencies[:EDGE]), statistics.median(latencies[-EDGE:])
    cos = np.abs(np.sum(unit(final.normals) * unit(one_shot.normals), axis=1))
    dp = np.abs(np.asarray(final.sharp_probability) - np.asarray(one_shot.sharp_probability))
    command = "nice -n 5 python3 bench/scan_sweep.py " + shlex.join(sys.argv[1:])
    ms = lambda s: f"{s * 1e3:.1f}"  # noqa: E731
    rows = [
        f"## Scanner sweep: {args.frames} frames of a {args.points}-point cloud, model `{args.model}`",
        "",
        f"`{command.strip()}` on {platform.node()} ({os.cpu_count()} cores, shared), "
        f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, binary `{args.binary.relative_to(REPO) if args.binary.is_relative_to(REPO) else args.binary}`.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| frame latency, first {EDGE} frames (median) | {ms(first)} ms |",
        f"| frame latency, last {EDGE} frames (median) | {ms(last)} ms |",
        f"| last / first | {last / first:.2f}x |",
        f"| server pipeline time per frame, first / last {EDGE} (median) | "
        f"{ms(statistics.median(server[:EDGE]))} / {ms(statistics.median(server[-EDGE:]))} ms |",
        f"| slowest frame | {ms(max(latencies))} ms (frame {latencies.index(max(latencies)) + 1}) |",
        f"| all frames, summed | {ms(sum(latencies))} ms |",
        f"| final message (whole scan) | {ms(final_s)} ms |",
        f"| one-shot `Predict` of the whole cloud | {ms(one_shot_s)} ms |",
        f"| final vs one-shot: max 1 - \\|cos\\| of normals | {float(1 - cos.min()):.2e} |",
        f"| final vs one-shot: max \\|Δ sharp probability\\| | {float(dp.max()):.2e} |",
        "",
        "Per-frame latencies (ms): " + ", ".join(ms(s) for s in latencies),
        "",
    ]
    text = "\n".join(rows)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "a") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()
