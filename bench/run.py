#!/usr/bin/env python3
"""geoattn benchmark suite: the real release binary on loopback against raw ONNX Runtime and Open3D.

    python3 bench/run.py            # full suite; writes bench/results/RESULTS.md and results.json
    python3 bench/run.py --quick    # smoke run (< 2 minutes); writes bench/out/quick/ unless --out is given

Sections (each table says what was timed and how often):
  e2e      points/s through POST /v1/predict (raw f32 body, ?model=ga&outputs=normals,sharp) vs the sum of raw
           onnxruntime session runs (same ONNX files, same intra-op threads) on the same patches, which this
           script re-creates with the server's greedy kNN tiling (src/geometry/tiling.rs) and checks
           against the response's "patches"; overhead = server wall / raw sum
  sweep    1..32 concurrent clients, one-patch clouds: throughput, p50/p99, batcher off and on
  knn      tiling (server: kiddo, from its own stage metric) vs SciPy cKDTree and Open3D KDTreeFlann
  pca      ?model=pca vs Open3D estimate_normals(KNN 16)
  orient   orient=consistent vs Open3D orient_normals_consistent_tangent_plane(16)
  memory   peak RSS (VmHWM) of the server process for the largest request
  flops    dense FLOPs per patch from the ONNX graph, achieved rate vs the CPU's FP32 peak
Every loop is bounded in count and wall time; only 127.0.0.1 is contacted.
"""

from __future__ import annotations

import argparse
import datetime as dt
import http.client
import json
import os
import platform
import re
import select
import shlex
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO / "models" / "training"))
import flops as flopcount  # noqa: E402

ORT_LIB = REPO / ".ort/onnxruntime/capi/libonnxruntime.so.1.31.1"


def log(*a):
    print(*a, file=sys.stderr, flush=True)


# --- the machine ----------------------------------------------------------------------------------------
def machine() -> dict:
    info = {"python": platform.python_version(), "kernel": platform.release()}
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.TimeoutExpired):
        lscpu = ""
    kv = dict(re.findall(r"^([^:\n]+):\s*(.*)$", lscpu, re.M))
    info["cpu_model"] = kv.get("Model name", platform.processor())
    info["cpus"] = os.cpu_count()
    info["cores_per_socket"] = kv.get("Core(s) per socket")
    info["threads_per_core"] = kv.get("Thread(s) per core")
    info["hypervisor"] = kv.get("Hypervisor vendor")
    flags = kv.get("Flags", "").split()
    info["avx512f"] = "avx512f" in flags
    info["amx"] = "amx_tile" in flags
    mhz = kv.get("CPU max MHz") or kv.get("CPU MHz")
    if mhz:
        info["ghz"], info["ghz_source"] = float(mhz) / 1e3, "lscpu MHz"
    elif kv.get("BogoMIPS"):
        info["ghz"], info["ghz_source"] = float(kv["BogoMIPS"]) / 2e3, "BogoMIPS / 2 (= TSC rate; lscpu reports no MHz on this VM)"
    else:
        info["ghz"], info["ghz_source"] = float("nan"), "unknown"
    info["mem_gib"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    info["background"] = background_jobs()
    try:
        info["git"] = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=10).stdout.strip()
        info["git_dirty"] = bool(dirty)
    except (OSError, subprocess.TimeoutExpired):
        info["git"] = "?"
    return info


def background_jobs() -> list[str]:
    """Other CPU consumers right now (e.g. the training job at nice 19): pid, nice, %cpu, command. ps's %cpu is
    the process's average over its life, so a stopped process (state T, e.g. a training paused with SIGSTOP for
    the benchmark) is left out: it takes no CPU while stopped."""
    out = subprocess.run(["ps", "-eo", "pid,ni,stat,pcpu,args", "--sort=-pcpu"], capture_output=True, text=True, timeout=10).stdout.splitlines()[1:]
    me = os.getpid()
    jobs = []
    for line in out:
        parts = line.split(None, 4)
        if len(parts) < 5 or int(parts[0]) == me or parts[2].startswith("T"):
            continue
        if float(parts[3]) >= 5.0:
            jobs.append(f"pid {parts[0]} nice {parts[1]} {parts[3]}% cpu: {parts[4][:110]}")
    return jobs[:6]


# --- clouds ---------------------------------------------------------------------------------------------
def cloud(n: int, seed: int = 0) -> np.ndarray:
    """A CAD-like test cloud: half on a unit cube's surface (flat faces, sharp edges), half on a sphere of
    radius 0.35 sitting on its top face (curvature). Deterministic for (n, seed); float32 [n, 3]."""
    rng = np.random.default_rng(seed + n)
    a = n // 2
    cube = rng.random((a, 3), dtype=np.float32)
    face = rng.integers(0, 6, a)
    cube[np.arange(a), face // 2] = (face % 2).astype(np.float32)
    b = n - a
    s = rng.normal(size=(b, 3)).astype(np.float32)
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    s = s * 0.35 + np.array([0.5, 0.5, 1.3], np.float32)
    pts = np.concatenate([cube, s])
    rng.shuffle(pts)
    return np.ascontiguousarray(pts, dtype=np.float32)


# --- the server -----------------------------------------------------------------------------------------
class Server:
    request_timeout_s = 900.0

    def __init__(self, binary: Path, models: Path, threads: int, max_batch=None, delay_ms=None, log_path: Path | None = None,
                 extra_args: tuple[str, ...] = ()):
        self.args = [str(binary), "serve", "--http-addr", "127.0.0.1:0", "--models-dir", str(models), "--threads", str(threads),
                     "--request-timeout-s", str(Server.request_timeout_s), *extra_args]
        if max_batch is not None:
            self.args += ["--max-batch", str(max_batch)]
        if delay_ms is not None:
            self.args += ["--max-queue-delay-ms", str(delay_ms)]
        env = dict(os.environ, RUST_LOG=os.environ.get("BENCH_RUST_LOG", "warn"))
        if ORT_LIB.exists() and "ORT_DYLIB_PATH" not in os.environ:
            env["ORT_DYLIB_PATH"] = str(ORT_LIB)
        self.log = open(log_path or os.devnull, "ab")
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=self.log, env=env, cwd=REPO)
        self.addr = self._read_addr(deadline=time.monotonic() + 60)
        self.host, port = self.addr.rsplit(":", 1)
        assert self.host == "127.0.0.1", self.addr
        self.port = int(port)
        self._wait_ready(deadline=time.monotonic() + 120)

    def _read_addr(self, deadline: float) -> str:
        buf = b""
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"geoattn serve exited with {self.proc.returncode} before listening ({' '.join(self.args)})")
            r, _, _ = select.select([self.proc.stdout], [], [], 0.5)
            if r:
                chunk = os.read(self.proc.stdout.fileno(), 4096)
                buf += chunk
                m = re.search(rb"listening on http://([0-9.]+:[0-9]+)", buf)
                if m:
                    return m.group(1).decode()
        raise RuntimeError("geoattn serve did not print its address within 60 s")

    def _wait_ready(self, deadline: float):
        while time.monotonic() < deadline:
            try:
                status, _, _ = self.get("/ready", timeout=5)
                if status == 200:
                    return
            except OSError:
                pass
            if self.proc.poll() is not None:
                raise RuntimeError(f"geoattn serve exited with {self.proc.returncode} while loading")
            time.sleep(0.2)
        raise RuntimeError("geoattn serve not ready within 120 s")

    def conn(self, timeout=600.0) -> http.client.HTTPConnection:
        return http.client.HTTPConnection(self.host, self.port, timeout=timeout)

    def get(self, path: str, timeout=30.0):
        c = self.conn(timeout)
        try:
            c.request("GET", path)
            r = c.getresponse()
            return r.status, r.read(), dict(r.getheaders())
        finally:
            c.close()

    def predict(self, pts: np.ndarray, query: str, conn=None, timeout=900.0, accept: str | None = None):
        """POST a raw f32 cloud; returns (status, body bytes, wall seconds from send to last byte)."""
        body = pts.astype("<f4", copy=False).tobytes()
        headers = {"Content-Type": "application/octet-stream"} | ({"Accept": accept} if accept else {})
        own = conn is None
        c = conn or self.conn(timeout)
        try:
            t = time.perf_counter()
            c.request("POST", f"/v1/predict?{query}", body=body, headers=headers)
            r = c.getresponse()
            data = r.read()
            return r.status, data, time.perf_counter() - t
        finally:
            if own:
                c.close()

    def metrics(self) -> dict[str, float]:
        _, body, _ = self.get("/metrics")
        out = {}
        for line in body.decode().splitlines():
            if line and not line.startswith("#"):
                k, _, v = line.rpartition(" ")
                try:
                    out[k] = float(v)
                except ValueError:
                    pass
        return out

    def proc_status(self) -> dict[str, int]:
        d = {}
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                d[k] = int(v.split()[0]) * 1024
        return d

    def cpu_seconds(self) -> float:
        f = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=15)
        self.log.close()


def metric_sum(m: dict, name: str, **labels) -> float:
    total = 0.0
    for k, v in m.items():
        if k.startswith(name + "{") or k == name:
            if all(f'{lk}="{lv}"' in k for lk, lv in labels.items()):
                total += v
    return total


# --- the server's tiling, re-created --------------------------------------------------------------------
def morton_order(points: np.ndarray) -> np.ndarray:
    """Point indices along the Z-order curve, as src/geometry/mod.rs::morton_order computes them (f32)."""
    p = points.astype(np.float32)
    lo, hi = p.min(0), p.max(0)
    spread = np.float32(max(float((hi - lo).max()), np.finfo(np.float32).tiny))
    q = (((p - lo) / spread) * np.float32(2_097_151.0)).astype(np.uint64)

    def spread3(x):
        x = x & np.uint64(0x1F_FFFF)
        for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                            (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
            x = (x | (x << np.uint64(shift))) & np.uint64(mask)
        return x

    key = spread3(q[:, 0]) | (spread3(q[:, 1]) << np.uint64(1)) | (spread3(q[:, 2]) << np.uint64(2))
    return np.argsort(key, kind="stable")


def tile(points: np.ndarray, knn, patch_points: int, interior: int):
    """Greedy cover as src/geometry/tiling.rs: walk the points in Morton order; each uncovered point seeds a
    patch, centred on the point nearest to the centroid of the uncovered part of its neighbourhood when that
    patch still holds the seed among its nearest `interior` (else on the seed itself); the patch is the
    centre's `patch_points` nearest neighbours (centre first) and its nearest `interior` become covered.
    `knn(q, k)` returns the indices of the k points nearest to the coordinates q, nearest first. Returns
    (patches [P, n] int array, seconds spent inside knn queries)."""
    m = len(points)
    if m <= patch_points:
        d = np.linalg.norm(points - points.mean(0), axis=1)
        c = int(np.argmin(d))
        order = np.argsort(np.linalg.norm(points - points[c], axis=1), kind="stable")
        return np.array([[order[j % m] for j in range(patch_points)]]), 0.0
    covered = np.zeros(m, bool)
    patches = []
    q = 0.0

    def query(x, k):
        nonlocal q
        t = time.perf_counter()
        nb = np.atleast_1d(np.asarray(knn(x, k)))
        q += time.perf_counter() - t
        return nb

    for first in morton_order(points).tolist():
        if covered[first]:
            continue
        around = query(points[first], patch_points)
        centre, nb = first, around
        free = around[~covered[around]]
        if len(free):
            c = int(query(points[free].astype(np.float64).mean(0).astype(np.float32), 1)[0])
            if c != first:
                shifted = query(points[c], patch_points)
                if (shifted[:interior] == first).any():
                    centre, nb = c, shifted
        nb = nb.copy()
        hit = np.flatnonzero(nb == centre)
        if len(hit) == 0:
            nb = np.concatenate([[centre], nb[:-1]])
        elif hit[0] != 0:
            nb[hit[0]], nb[0] = nb[0], nb[hit[0]]
        covered[nb[:interior]] = True
        patches.append(nb)
    return np.stack(patches), q


def tile_ckdtree(points, patch_points, interior, workers=1):
    from scipy.spatial import cKDTree

    t = time.perf_counter()
    tree = cKDTree(points)
    build = time.perf_counter() - t
    patches, q = tile(points, lambda x, k: tree.query(x, k=k, workers=workers)[1], patch_points, interior)
    return patches, build, q


def tile_open3d(points, patch_points, interior):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    t = time.perf_counter()
    tree = o3d.geometry.KDTreeFlann(pcd)
    build = time.perf_counter() - t
    patches, q = tile(points, lambda x, k: tree.search_knn_vector_3d(np.asarray(x, np.float64), k)[1], patch_points, interior)
    return patches, build, q


def knn_patches(points: np.ndarray, patch_points: int, count: int, seed: int = 0) -> np.ndarray:
    """`count` patches of the `patch_points` nearest neighbours of random seed points: as many network runs as
    the server made, on patches of the same size and kind (a run's cost does not depend on which points)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    seeds = rng.choice(len(points), size=count, replace=count > len(points))
    k = min(patch_points, len(points))
    idx = cKDTree(points).query(points[seeds], k=k)[1].reshape(count, k)
    if k < patch_points:
        idx = idx[:, np.arange(patch_points) % k]
    return idx


def model_files_of(models: Path, name: str) -> list[Path]:
    """The model's ONNX files: one two-head graph (`ga.onnx`), or the older one file per head."""
    one = models / f"{name}.onnx"
    return [one] if one.exists() else [models / f"{name}-normals.onnx", models / f"{name}-sharp.onnx"]


# --- another build, side by side ------------------------------------------------------------------------
def baseline_build(rev: str) -> tuple[Path, Path]:
    """(binary, models dir) of git revision `rev`, checked out under bench/out/ and built there once."""
    sha = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", rev], capture_output=True, text=True,
                         check=True).stdout.strip()
    tree = REPO / "bench/out" / f"baseline-{sha}"
    if not tree.exists():
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), sha], check=True)
    binary = tree / "target/release/geoattn"
    if not binary.exists():
        log(f"[baseline] building {sha} in {tree} (cargo build --release)")
        subprocess.run(["cargo", "build", "--release", "--locked"], cwd=tree, check=True)
    return binary, tree / "models"


def section_baseline(cfg, res):
    """The same clouds through this build's server and the baseline build's, one server at a time, runs
    alternated; each build with its own bundled models and its default threading."""
    binary, models = baseline_build(cfg.baseline)
    rows = []
    for model in cfg.baseline_models:
        for n, reps in cfg.baseline_sizes:
            pts = cloud(n)
            r = {"model": model, "points": n, "reps": reps, "this_s": [], "baseline_s": [], "patches": {}}
            for rep in range(reps):
                for which, (b, m) in (("baseline", (binary, models)), ("this", (cfg.binary, cfg.models))):
                    srv = Server(b, m, 0, log_path=cfg.logdir / f"baseline-{which}.log")
                    try:
                        query = f"model={model}&outputs=normals,sharp"
                        srv.predict(cloud(2000, seed=99), query)  # warm-up
                        status, body, wall = srv.predict(pts, query, timeout=cfg.request_timeout)
                        if status != 200:
                            raise RuntimeError(f"{which} server answered {status}: {body[:300]!r}")
                        r[f"{which}_s"].append(wall)
                        r["patches"][which] = json.loads(body)["patches"]
                        log(f"[baseline] {model} {n}: {which} {wall:.2f} s ({r['patches'][which]} patches)")
                    finally:
                        srv.stop()
            r["speedup"] = med(r["baseline_s"]) / med(r["this_s"])
            rows.append(r)
    res["baseline"] = {"rev": cfg.baseline, "binary": str(binary.relative_to(REPO)), "rows": rows}


# --- raw ONNX Runtime -----------------------------------------------------------------------------------
class RawOrt:
    def __init__(self, files: list[Path], threads: int):
        import onnxruntime as ort

        self.sessions = []
        for f in files:
            so = ort.SessionOptions()
            so.intra_op_num_threads = threads
            so.inter_op_num_threads = 1
            providers = os.environ.get("BENCH_ORT_PROVIDERS", "CPUExecutionProvider").split(",")
            self.sessions.append(ort.InferenceSession(str(f), so, providers=providers))
        self.providers = self.sessions[0].get_providers() if self.sessions else []
        self.version = ort.__version__

    def run(self, points: np.ndarray, patches: np.ndarray, batch: int, deadline: float) -> dict:
        """Every session on every patch, `batch` patches per run; sum of session.run wall times. A graph that
        takes the patches' xyz kNN or input features (`neighbours`, `features`) gets them from SciPy and
        PyTorch outside the timed run: the server's own kNN and features count as its overhead."""
        from export import feeds

        total, runs, done = 0.0, 0, 0
        cpu0 = time.process_time()
        for s in self.sessions:
            for i in range(0, len(patches), batch):
                chunk = points[patches[i : i + batch]]  # [b, n, 3]
                inputs = feeds(s, chunk)
                t = time.perf_counter()
                s.run(None, inputs)
                total += time.perf_counter() - t
                runs += 1
                done += len(chunk)
                if time.monotonic() > deadline:
                    raise TimeoutError("raw ORT run over its time budget")
        return {"seconds": total, "runs": runs, "patch_runs": done, "cpu_seconds": time.process_time() - cpu0}


# --- sections -------------------------------------------------------------------------------------------
def med(xs):
    return statistics.median(xs) if xs else float("nan")


def section_e2e(srv: Server, cfg, res):
    model_files = model_files_of(cfg.models, cfg.model)
    raw = RawOrt(model_files, cfg.threads)
    extra_raw = {t: RawOrt(model_files, t) for t in cfg.raw_threads if t != cfg.threads}
    card = json.loads(srv.get("/v1/models")[1])
    info = next(m for m in card["models"] if m["name"] == cfg.model)
    p = info["patch_points"]
    res["e2e_config"] = {"model": cfg.model, "patch_points": p, "files": [f.name for f in model_files], "server_max_batch": card.get("max_batch"),
                         "server_max_queue_delay_ms": card.get("max_queue_delay_ms"), "provider": card.get("provider"), "ort_python": raw.version,
                         "raw_providers": raw.providers}
    query = f"model={cfg.model}&outputs=normals,sharp"
    # Warm-up: sessions, allocator arenas, the connection path.
    srv.predict(cloud(2000, seed=99), query)
    rows = []
    for n, reps in cfg.e2e_sizes:
        pts = cloud(n)
        py_patches = None
        r = {"points": n, "reps": reps, "server_s": [], "server_cpu_s": [], "raw_b1_s": [], "raw_b4_s": [], "timings": [], "server_patches": None}
        for rep in range(reps):
            m0 = srv.metrics()
            c0 = srv.cpu_seconds()
            status, body, wall = srv.predict(pts, query, timeout=cfg.request_timeout)
            c1 = srv.cpu_seconds()
            if status != 200:
                raise RuntimeError(f"server answered {status}: {body[:300]!r}")
            ans = json.loads(body)
            assert ans["points"] == n and len(ans["normals"]) == n and len(ans["sharp"]) == n
            r["server_s"].append(wall)
            r["server_cpu_s"].append(c1 - c0)
            r["timings"].append(ans["timings_ms"])
            r["server_patches"] = ans["patches"]
            m1 = srv.metrics()
            bs = metric_sum(m1, "geoattn_batch_size_sum") - metric_sum(m0, "geoattn_batch_size_sum")
            bc = metric_sum(m1, "geoattn_batch_size_count") - metric_sum(m0, "geoattn_batch_size_count")
            r.setdefault("mean_batch", []).append(bs / bc if bc else float("nan"))
            log(f"[e2e] {n}: server {wall:.2f} s ({ans['patches']} patches, timings {ans['timings_ms']})")
            if py_patches is None:
                py_patches = knn_patches(pts, p, ans["patches"])
            deadline = time.monotonic() + cfg.request_timeout
            rb = raw.run(pts, py_patches, 1, deadline)
            r["raw_b1_s"].append(rb["seconds"])
            r.setdefault("raw_cpu_s", []).append(rb["cpu_seconds"])
            log(f"[e2e] {n}: raw ORT batch 1: {rb['seconds']:.2f} s ({rb['runs']} runs)")
            for t, rx in extra_raw.items():
                rbx = rx.run(pts, py_patches, 1, deadline)
                r.setdefault("raw_other_threads_s", {}).setdefault(str(t), []).append(rbx["seconds"])
                log(f"[e2e] {n}: raw ORT batch 1, {t} threads: {rbx['seconds']:.2f} s")
            if n <= cfg.raw_b4_max_points and (rep == 0 or cfg.gpu):
                rb4 = raw.run(pts, py_patches, 4, deadline)
                r["raw_b4_s"].append(rb4["seconds"])
                log(f"[e2e] {n}: raw ORT batch 4: {rb4['seconds']:.2f} s")
        r["python_patches"] = len(py_patches)
        s = med(r["server_s"])
        raw_best = min(med(r["raw_b1_s"]), med(r["raw_b4_s"]) if r["raw_b4_s"] else float("inf"))
        # Against raw ORT at other thread counts too (--raw-threads): the best raw layout found.
        others = {t: med(v) for t, v in r.get("raw_other_threads_s", {}).items()}
        r["raw_other_threads_median_s"] = others
        if others:
            r["overhead_vs_best_raw_any_threads"] = s / (min([raw_best] + list(others.values())) * r["server_patches"] / len(py_patches))
        # The raw runs are over as many kNN patches of the cloud as the server ran (scale is 1).
        scale = r["server_patches"] / r["python_patches"]
        r["raw_best_s"] = raw_best * scale
        r["raw_scaled"] = scale != 1.0
        r["server_median_s"] = s
        r["server_points_per_s"] = n / s
        r["raw_points_per_s"] = n / r["raw_best_s"]
        r["overhead"] = s / r["raw_best_s"]
        # CPU-time view (less sensitive to how much of the shared machine each side got): server process
        # CPU seconds per request vs the Python process's CPU seconds during the batch-1 raw runs.
        r["cpu_overhead"] = med(r["server_cpu_s"]) / (med(r["raw_cpu_s"]) * scale)
        r["tiling_ms_median"] = med([t["tiling"] for t in r["timings"]])
        r["inference_ms_median"] = med([t["inference"] for t in r["timings"]])
        r["merge_ms_median"] = med([t["merge"] for t in r["timings"]])
        r["decode_ms_median"] = med([t["decode"] for t in r["timings"]])
        r["total_ms_median"] = med([t["total"] for t in r["timings"]])
        rows.append(r)
    res["e2e"] = rows
    st = srv.proc_status()
    res["e2e_server_hwm"] = {"model": cfg.model, "largest_points": max(n for n, _ in cfg.e2e_sizes), "hwm": st["VmHWM"], "rss": st["VmRSS"]}


def section_memory(cfg, res, cases):
    """VmHWM of a fresh server before and after its largest request (VmHWM = the process's peak RSS).
    A learned-model case is also an end-to-end run at that size (wall time, points/s)."""
    out = res.setdefault("memory", [])
    for model, n in cases:
        s = Server(cfg.binary, cfg.models, cfg.threads, log_path=cfg.logdir / f"server-memory-{model}-{n}.log")
        try:
            query = f"model={model}&outputs=normals,sharp"
            s.predict(cloud(2000, seed=98), query)  # warm
            before = s.proc_status()
            peak_sampled = [before["VmRSS"]]
            stop = threading.Event()

            def sample():
                while not stop.is_set():
                    try:
                        peak_sampled.append(s.proc_status()["VmRSS"])
                    except (OSError, KeyError):
                        pass
                    stop.wait(0.02)

            th = threading.Thread(target=sample, daemon=True)
            th.start()
            status, body, wall = s.predict(cloud(n), query, timeout=cfg.request_timeout)
            stop.set()
            th.join(5)
            after = s.proc_status()
            assert status == 200, body[:200]
            ans = json.loads(body)
            out.append({"model": model, "points": n, "rss_before": before["VmRSS"], "hwm_before": before["VmHWM"],
                        "hwm_after": after["VmHWM"], "rss_after": after["VmRSS"], "rss_sampled_max": max(peak_sampled),
                        "request_bytes": n * 12, "response_bytes": len(body), "wall_s": wall, "patches": ans["patches"],
                        "timings_ms": ans["timings_ms"]})
            log(f"[memory] {model} {n}: peak RSS {after['VmHWM'] / 2**20:.0f} MiB (before {before['VmRSS'] / 2**20:.0f} MiB)")
        finally:
            s.stop()


def section_sweep(cfg, res):
    rows = []
    for label, threads, mb, delay, *extra in cfg.sweep_configs:
        srv = Server(cfg.binary, cfg.models, threads, mb, delay, log_path=cfg.logdir / f"server-sweep-{label}.log",
                     extra_args=tuple(extra))
        try:
            query = f"model={cfg.model}&outputs=normals,sharp"
            srv.predict(cloud(cfg.sweep_points, seed=97), query)
            for clients in cfg.sweep_clients:
                m0 = srv.metrics()
                lat, errors = [], []
                lock = threading.Lock()
                start = time.perf_counter()
                deadline = start + cfg.sweep_seconds

                def client(k):
                    c = srv.conn(timeout=cfg.request_timeout)
                    pts = cloud(cfg.sweep_points, seed=1000 + k)
                    sent = 0
                    try:
                        while time.perf_counter() < deadline and sent < cfg.sweep_max_requests:
                            sent += 1
                            try:
                                status, body, wall = srv.predict(pts, query, conn=c)
                            except (OSError, http.client.HTTPException) as e:
                                with lock:
                                    errors.append(repr(e))
                                c.close()
                                c = srv.conn(timeout=cfg.request_timeout)
                                continue
                            with lock:
                                if status == 200:
                                    lat.append((wall, time.perf_counter()))
                                else:
                                    errors.append(status)
                    finally:
                        c.close()

                ths = [threading.Thread(target=client, args=(k,), daemon=True) for k in range(clients)]
                for t in ths:
                    t.start()
                for t in ths:
                    t.join(cfg.sweep_seconds + cfg.request_timeout)
                end = max([e for _, e in lat], default=time.perf_counter())
                m1 = srv.metrics()
                walls = sorted(w for w, _ in lat)
                bs = metric_sum(m1, "geoattn_batch_size_sum") - metric_sum(m0, "geoattn_batch_size_sum")
                bc = metric_sum(m1, "geoattn_batch_size_count") - metric_sum(m0, "geoattn_batch_size_count")
                qs = metric_sum(m1, "geoattn_queue_duration_seconds_sum") - metric_sum(m0, "geoattn_queue_duration_seconds_sum")
                qc = metric_sum(m1, "geoattn_queue_duration_seconds_count") - metric_sum(m0, "geoattn_queue_duration_seconds_count")
                row = {"config": label, "threads": threads, "max_batch": mb, "delay_ms": delay, "clients": clients,
                       "requests": len(walls), "errors": len(errors), "error_sample": errors[:3],
                       "seconds": end - start, "req_per_s": len(walls) / (end - start),
                       "points_per_s": len(walls) * cfg.sweep_points / (end - start),
                       "p50_ms": 1e3 * float(np.percentile(walls, 50)) if walls else float("nan"),
                       "p99_ms": 1e3 * float(np.percentile(walls, 99)) if walls else float("nan"),
                       "mean_batch": bs / bc if bc else float("nan"),
                       "mean_queue_ms": 1e3 * qs / qc if qc else float("nan")}
                rows.append(row)
                log(f"[sweep] {label} clients={clients}: {row['req_per_s']:.2f} req/s p50 {row['p50_ms']:.0f} ms p99 {row['p99_ms']:.0f} ms batch {row['mean_batch']:.2f} errors {len(errors)}")
        finally:
            srv.stop()
    res["sweep"] = rows


def tiling_via_metric(srv: Server, pts: np.ndarray, model: str, timeout: float) -> float:
    """The server's own tiling time (kiddo build + greedy cover) for a cloud, from its
    geoattn_stage_duration_seconds{stage="tiling"} metric, without paying for the inference: send the
    request, wait for the tiling observation, then hang up (the server withdraws the queued patches)."""
    import socket

    m0 = srv.metrics()
    c0 = metric_sum(m0, "geoattn_stage_duration_seconds_count", stage="tiling")
    s0 = metric_sum(m0, "geoattn_stage_duration_seconds_sum", stage="tiling")
    body = pts.astype("<f4").tobytes()
    sock = socket.create_connection((srv.host, srv.port), timeout=30)
    try:
        head = (f"POST /v1/predict?model={model}&outputs=normals,sharp HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                f"Content-Type: application/octet-stream\r\nContent-Length: {len(body)}\r\n\r\n").encode()
        sock.sendall(head + body)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = srv.metrics()
            if metric_sum(m, "geoattn_stage_duration_seconds_count", stage="tiling") > c0:
                return metric_sum(m, "geoattn_stage_duration_seconds_sum", stage="tiling") - s0
            time.sleep(0.05)
        raise TimeoutError("no tiling observation")
    finally:
        sock.close()
        # Let the server drain what was already running before anything else is timed.
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end:
            m = srv.metrics()
            if metric_sum(m, "geoattn_queue_depth") == 0:
                break
            time.sleep(0.1)
        time.sleep(2.0)


def section_knn(srv: Server, cfg, res):
    p = res["e2e_config"]["patch_points"]
    interior = int(np.ceil(p * 0.5))  # the reference greedy cover's, for the kNN libraries' query cost
    rows = []
    try:
        import open3d  # noqa: F401
        have_o3d = True
    except ImportError:
        have_o3d = False
    for n, reps in cfg.knn_sizes:
        pts = cloud(n)
        r = {"points": n, "reps": reps}
        kid = [tiling_via_metric(srv, pts, cfg.model, 120) for _ in range(reps)]
        r["kiddo_tiling_s"] = med(kid)
        ck = [tile_ckdtree(pts, p, interior) for _ in range(reps)]
        r["patches"] = len(ck[0][0])
        r["ckdtree_build_s"] = med([c[1] for c in ck])
        r["ckdtree_query_s"] = med([c[2] for c in ck])
        if have_o3d:
            o3 = [tile_open3d(pts, p, interior) for _ in range(reps)]
            r["open3d_build_s"] = med([o[1] for o in o3])
            r["open3d_query_s"] = med([o[2] for o in o3])
            r["open3d_patches"] = len(o3[0][0])
        # All-points kNN, k=16 (what pca and orientation need): SciPy with all cores vs Open3D's batched search.
        from scipy.spatial import cKDTree

        t16 = []
        for _ in range(reps):
            t = time.perf_counter()
            cKDTree(pts).query(pts, k=16, workers=-1)
            t16.append(time.perf_counter() - t)
        r["ckdtree_knn16_s"] = med(t16)
        if have_o3d:
            import open3d as o3d

            t16 = []
            for _ in range(reps):
                t = time.perf_counter()
                nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(pts))
                nns.knn_index()
                nns.knn_search(o3d.core.Tensor(pts), 16)
                t16.append(time.perf_counter() - t)
            r["open3d_knn16_s"] = med(t16)
        rows.append(r)
        log(f"[knn] {n}: kiddo tiling {r['kiddo_tiling_s']:.3f} s, cKDTree {r['ckdtree_build_s'] + r['ckdtree_query_s']:.3f} s"
            + (f", Open3D {r['open3d_build_s'] + r['open3d_query_s']:.3f} s" if have_o3d else ""))
    res["knn"] = rows
    res["have_open3d"] = have_o3d


def section_pca(srv: Server, cfg, res):
    rows = []
    try:
        import open3d as o3d
    except ImportError:
        o3d = None
    for n, reps in cfg.pca_sizes:
        pts = cloud(n)
        r = {"points": n, "reps": reps, "server_s": [], "server_pca_ms": [], "open3d_s": []}
        for _ in range(reps):
            status, body, wall = srv.predict(pts, "model=pca&outputs=normals", timeout=cfg.request_timeout)
            assert status == 200, body[:200]
            ans = json.loads(body)
            r["server_s"].append(wall)
            r["server_pca_ms"].append(ans["timings_ms"]["inference"])
            if o3d is not None:
                pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
                t = time.perf_counter()
                pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
                r["open3d_s"].append(time.perf_counter() - t)
        r["server_median_s"] = med(r["server_s"])
        r["server_pca_median_s"] = med(r["server_pca_ms"]) / 1e3
        r["open3d_median_s"] = med(r["open3d_s"])
        rows.append(r)
        log(f"[pca] {n}: server e2e {r['server_median_s']:.3f} s (pca {r['server_pca_median_s']:.3f} s), Open3D {r['open3d_median_s']:.3f} s")
    res["pca"] = rows


def section_orient(srv: Server, cfg, res):
    rows = []
    try:
        import open3d as o3d
    except ImportError:
        o3d = None
    for n, reps in cfg.orient_sizes:
        pts = cloud(n)
        r = {"points": n, "reps": reps, "server_orient_ms": [], "server_s": [], "open3d_s": []}
        for rep in range(reps):
            status, body, wall = srv.predict(pts, "model=pca&outputs=normals,sharp&orient=consistent", timeout=cfg.request_timeout)
            assert status == 200, body[:200]
            ans = json.loads(body)
            r["server_orient_ms"].append(ans["timings_ms"]["orient"])
            r["server_s"].append(wall)
            # Open3D's propagation takes minutes per 100k points here: one run, and none past the cap.
            if o3d is not None and rep == 0 and n <= cfg.open3d_orient_max_points:
                pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
                pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
                t = time.perf_counter()
                pcd.orient_normals_consistent_tangent_plane(16)
                r["open3d_s"].append(time.perf_counter() - t)
        r["server_orient_median_s"] = med(r["server_orient_ms"]) / 1e3
        r["server_median_s"] = med(r["server_s"])
        r["open3d_median_s"] = med(r["open3d_s"])
        rows.append(r)
        log(f"[orient] {n}: server orient {r['server_orient_median_s']:.3f} s, Open3D {r['open3d_median_s']:.3f} s")
    res["orient"] = rows


def section_flops(cfg, res):
    mach = res["machine"]
    # Against every core of the machine: by default the server runs one session per core, so it uses all of them.
    cores = os.cpu_count() or 1
    lanes, isa = (16, "AVX-512") if mach.get("avx512f") else (8, "AVX2")
    peak = flopcount.cpu_peak(cores, mach["ghz"], lanes=lanes)
    rows = []
    for arch in ("ga", "dgcnn"):
        for f in model_files_of(cfg.models, arch):
            if f.exists():
                c = flopcount.count(str(f), 1024)
                c["name"] = f.stem
                c["arch"] = arch
                rows.append(c)
    res["flops"] = {"rows": rows, "peak_flops": peak, "peak_assumption":
                    f"{cores} cores x {mach['ghz']:.2f} GHz ({mach['ghz_source']}) x 2 {isa} FMA units x {lanes} fp32 lanes x 2 FLOP"}
    # Achieved rates, from the e2e section's measured times (both heads per patch).
    for r in res.get("e2e", []):
        per_patch = sum(x["dense_flops"] for x in rows if x["arch"] == cfg.model)
        work = per_patch * r["server_patches"]
        r["dense_gflop"] = work / 1e9
        r["raw_flop_rate"] = work / r["raw_best_s"]
        r["server_flop_rate"] = work / r["server_median_s"]


# --- the report -----------------------------------------------------------------------------------------
def fmt_rate(x):
    if x != x:
        return "n/a"
    return f"{x / 1e6:.3f} M" if x >= 1e6 else f"{x / 1e3:.1f} k" if x >= 1e3 else f"{x:.0f}"


def f2(x, nd=2):
    return "n/a" if x is None or x != x else f"{x:.{nd}f}"


def report(res: dict) -> str:
    m = res["machine"]
    L = []
    L.append("# geoattn benchmark results\n")
    L.append(f"Generated by `{res['command']}` on {res['date']} (git {m.get('git')}{', working tree with uncommitted changes' if m.get('git_dirty') else ''}), "
             f"{res['wall_s'] / 60:.1f} min in all. Every table below comes from that run; nothing is estimated unless it says so. "
             + (res.get("header_note", "") + "\n"))
    L.append("## Machine\n")
    L.append(f"- CPU: {m['cpu_model']}, {m['cpus']} logical CPUs ({m['cores_per_socket']} cores x {m['threads_per_core']} thread), "
             f"{'AVX-512' if m['avx512f'] else 'no AVX-512'}{', AMX' if m.get('amx') else ''}, hypervisor {m.get('hypervisor')}; "
             f"clock {m['ghz']:.2f} GHz ({m['ghz_source']}); {m['mem_gib']} GiB RAM.")
    if res.get("binary_note"):
        L.append(f"- Binary: {res['binary_note']}")
    L.append(f"- Server: `{res['binary']}`, intra-op threads {res['threads']}, ONNX Runtime 1.31.1 (project-local `.ort/`), CPU provider. "
             f"Python comparators: onnxruntime {res.get('e2e_config', {}).get('ort_python', '?')}, SciPy, Open3D {res.get('open3d_version', 'not installed')}.")
    if res.get("gpu"):
        L.append(f"- GPU run (bench/gpu.sh): server provider `{cfgd.get('provider')}`, raw ORT providers {cfgd.get('raw_providers')}.")
    else:
        L.append("- GPU: **none on this machine** — no GPU figures. `bench/gpu.sh` runs this suite with the CUDA build on a GPU host.")
    if m["background"]:
        L.append("- Other load while it ran (`ps`, at the start) — the machine is shared, so absolute numbers are noisy; ratios are measured in the same run, interleaved:")
        for j in m["background"]:
            L.append(f"  - {j}")
    L.append("")
    cfgd = res.get("e2e_config", {})
    if res.get("baseline"):
        b = res["baseline"]
        L.append(f"## This build vs `{b['rev']}`\n")
        L.append(f"The same clouds through `POST /v1/predict?model=M&outputs=normals,sharp` (raw f32 body, JSON answer) of this build's "
                 f"server and of `{b['binary']}` (git `{b['rev']}`, built by this script), each with the models bundled in its own tree and its "
                 f"default threading; one server at a time, runs alternated, warm-up request first. Wall time from sending the request to the last "
                 f"byte of the answer, median of the runs.\n")
        L.append("| model | points | runs | patches (baseline / this) | baseline s | this build s | **speedup** |")
        L.append("|---|---:|---:|---|---:|---:|---:|")
        for r in b["rows"]:
            L.append(f"| {r['model']} | {r['points']:,} | {r['reps']} | {r['patches'].get('baseline')} / {r['patches'].get('this')} | "
                     f"{med(r['baseline_s']):.2f} | {med(r['this_s']):.2f} | **{r['speedup']:.1f}×** |")
        L.append("")
    if res.get("e2e"):
        L.append("## End to end vs raw ONNX Runtime\n")
        L.append(f"`POST /v1/predict?model={cfgd['model']}&outputs=normals,sharp`, body `application/octet-stream` (LE f32 xyz), JSON answer, keep-alive "
                 f"connection on 127.0.0.1; wall time from sending the request to the last byte of the answer. Server batching: max batch "
                 f"{cfgd.get('server_max_batch')}, queue delay {cfgd.get('server_max_queue_delay_ms')} ms. **Raw** = the sum of "
                 f"`InferenceSession.run` wall times (Python onnxruntime, same ONNX file(s) {', '.join('`' + f + '`' for f in cfgd.get('files', []))}, "
                 f"intra-op threads {res['threads']}, inter-op 1) over as many patches as the server ran (its `patches`): kNN patches of "
                 f"P={cfgd['patch_points']} points around random seeds (a run costs the same whichever points it holds); raw is the faster of batch 1 and batch 4. Overhead = server / raw (goal ≤ 1.10 at 100k); the CPU-seconds overhead compares the server process's CPU time per request with the "
                 f"Python process's CPU time during the raw batch-1 runs, which depends less on how much of the shared machine each side got. "
                 f"Median of the runs shown; server and raw runs alternate.\n")
        L.append("| points | runs | patches (server / script) | server s | raw s (b1 / b4) | server points/s | raw points/s | **overhead** (wall) | overhead (CPU s) | tiling ms | inference ms | merge ms | decode ms | cores used (server CPU s / wall s) |")
        L.append("|---:|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in res["e2e"]:
            b4 = f2(med(r["raw_b4_s"])) if r["raw_b4_s"] else "—"
            cpu = med(r["server_cpu_s"]) / r["server_median_s"]
            L.append(f"| {r['points']:,} | {r['reps']} | {r['server_patches']} / {r['python_patches']}{' (raw scaled per patch)' if r['raw_scaled'] else ''} | "
                     f"{f2(r['server_median_s'])} | {f2(med(r['raw_b1_s']))} / {b4} | {fmt_rate(r['server_points_per_s'])} | {fmt_rate(r['raw_points_per_s'])} | "
                     f"**{f2(r['overhead'], 3)}** | {f2(r['cpu_overhead'], 3)} | {f2(r['tiling_ms_median'], 1)} | {f2(r['inference_ms_median'], 0)} | {f2(r['merge_ms_median'], 1)} | "
                     f"{f2(r['decode_ms_median'], 1)} | {f2(cpu)} |")
        for r in res.get("memory", []):
            if r["model"] == cfgd["model"]:
                L.append(f"| {r['points']:,} | 1 | {r['patches']} / — | {f2(r['wall_s'])} | not run | {fmt_rate(r['points'] / r['wall_s'])} | — | — | — | "
                         f"{f2(r['timings_ms']['tiling'], 1)} | {f2(r['timings_ms']['inference'], 0)} | {f2(r['timings_ms']['merge'], 1)} | {f2(r['timings_ms']['decode'], 1)} | — |")
        L.append("")
        for r in res["e2e"]:
            if r.get("raw_other_threads_median_s"):
                L.append(f"Raw ORT at other intra-op thread counts, {r['points']:,} points (batch 1, median s): "
                         + ", ".join(f"{t} threads {v:.2f}" for t, v in r["raw_other_threads_median_s"].items())
                         + f"; server / best raw at any of these: **{r['overhead_vs_best_raw_any_threads']:.3f}**.\n")
        L.append("Per run (seconds): " + "; ".join(f"{r['points']:,}: server {', '.join(f2(x) for x in r['server_s'])} / raw b1 {', '.join(f2(x) for x in r['raw_b1_s'])}" for r in res["e2e"]) + ".\n")
        if res.get("e2e_note"):
            L.append(res["e2e_note"] + "\n")
    if res.get("flops"):
        fl = res["flops"]
        L.append("## FLOPs per patch and achieved rate\n")
        L.append("Dense FLOPs = 2 x multiply-accumulates of every MatMul/Gemm/Conv of the exported graph at B=1, N=1024, with operand shapes "
                 "taken from a real run (bench/flops.py). Elementwise/reduction work is shown separately (1 FLOP per output element, a lower bound). "
                 f"CPU FP32 peak assumed: {fl['peak_assumption']} = **{fl['peak_flops'] / 1e9:.0f} GFLOP/s** (an upper bound: "
                 "vector clocks are usually below the nominal rate).\n")
        L.append("| network | dense GFLOP / patch | of which MatMul | elementwise GFLOP / patch (≥) | parameters |")
        L.append("|---|---:|---:|---:|---:|")
        for r in fl["rows"]:
            L.append(f"| {r['name']} | {r['dense_flops'] / 1e9:.3f} | {r['dense_by_op'].get('MatMul', 0) / 1e9:.3f} | {r['elementwise_flops_lower_bound'] / 1e9:.3f} | {r['parameters']:,} |")
        L.append("")
        if res.get("e2e"):
            L.append("| points | dense GFLOP (both heads, all patches) | raw ORT GFLOP/s | % of peak | server GFLOP/s | % of peak |")
            L.append("|---:|---:|---:|---:|---:|---:|")
            for r in res["e2e"]:
                L.append(f"| {r['points']:,} | {r['dense_gflop']:.0f} | {r['raw_flop_rate'] / 1e9:.1f} | {100 * r['raw_flop_rate'] / fl['peak_flops']:.1f}% | "
                         f"{r['server_flop_rate'] / 1e9:.1f} | {100 * r['server_flop_rate'] / fl['peak_flops']:.1f}% |")
            L.append("")
    if res.get("sweep"):
        L.append("## Concurrency sweep (batcher off and on)\n")
        L.append(f"Each client: its own keep-alive connection, sending one-patch clouds ({res['sweep_points']} points, "
                 f"`?model={cfgd.get('model')}&outputs=normals,sharp`, so every request is one patch through both heads) back to back for "
                 f"{res['sweep_seconds']} s (requests in flight at the deadline finish and count). Off = `--max-batch 1 --max-queue-delay-ms 0`; no solo session = `--solo-threads 1` (a lone batch runs on one single-threaded session like any other). "
                 "Mean batch and queue wait from the server's own metrics. p99 over few requests is close to the maximum.\n")
        L.append("| config | threads | max batch | delay ms | clients | requests | errors | req/s | points/s | p50 ms | p99 ms | mean batch | mean queue ms |")
        L.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in res["sweep"]:
            L.append(f"| {r['config']} | {r['threads']} | {r['max_batch']} | {r['delay_ms']} | {r['clients']} | {r['requests']} | {r['errors']} | "
                     f"{f2(r['req_per_s'])} | {fmt_rate(r['points_per_s'])} | {f2(r['p50_ms'], 0)} | {f2(r['p99_ms'], 0)} | {f2(r['mean_batch'])} | {f2(r['mean_queue_ms'], 0)} |")
        L.append("")
        if res.get("sweep_note"):
            L.append(res["sweep_note"] + "\n")
    if res.get("knn"):
        L.append("## Tiling and kNN\n")
        L.append(f"**kiddo**: the server's own tiling stage (src/geometry/tiling.rs: k-d tree, compact cells, one patch of "
                 f"{cfgd['patch_points']} per cell), `geoattn_stage_duration_seconds{{stage=\"tiling\"}}` for the request (the request is then "
                 "abandoned, so no inference is paid). **cKDTree / Open3D KDTreeFlann**: a reference kNN cover in Python (greedy, one "
                 f"{cfgd['patch_points']}-NN query per patch centre, half of each patch covered), for the libraries' query cost; their time is tree build + the time inside the query calls only "
                 "(the Python bookkeeping between queries is excluded, which favours them). kNN k=16 = build + query of every point "
                 "(cKDTree `workers=-1`; Open3D `core.nns.NearestNeighborSearch.knn_search`, batched C++).\n")
        L.append("| points | patches | kiddo tiling s | cKDTree tiling s (build + queries) | Open3D KDTreeFlann tiling s | kiddo tiling points/s | cKDTree k=16 all points s | Open3D k=16 all points s |")
        L.append("|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in res["knn"]:
            o3 = f"{r['open3d_build_s'] + r['open3d_query_s']:.3f}" if "open3d_build_s" in r else "n/a"
            L.append(f"| {r['points']:,} | {r['patches']} | {r['kiddo_tiling_s']:.3f} | {r['ckdtree_build_s'] + r['ckdtree_query_s']:.3f} "
                     f"({r['ckdtree_build_s']:.3f} + {r['ckdtree_query_s']:.3f}) | {o3} | {fmt_rate(r['points'] / r['kiddo_tiling_s'])} | "
                     f"{r['ckdtree_knn16_s']:.3f} | {f2(r.get('open3d_knn16_s', float('nan')), 3)} |")
        L.append("")
    if res.get("pca"):
        L.append("## pca model vs Open3D estimate_normals (kNN, k=16)\n")
        L.append("Server: `?model=pca&outputs=normals`, whole request (wall) and its compute alone (`timings_ms.inference`: kiddo tree, "
                 "16-NN, covariance and eigen-decomposition per point). Open3D: `estimate_normals(KDTreeSearchParamKNN(16))` on a "
                 "`PointCloud` built beforehand (conversion not timed). Medians.\n")
        L.append("| points | runs | server wall s | server pca s | Open3D s | server points/s (wall) | pca points/s | Open3D points/s | Open3D / pca |")
        L.append("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in res["pca"]:
            L.append(f"| {r['points']:,} | {r['reps']} | {f2(r['server_median_s'], 3)} | {f2(r['server_pca_median_s'], 3)} | {f2(r['open3d_median_s'], 3)} | "
                     f"{fmt_rate(r['points'] / r['server_median_s'])} | {fmt_rate(r['points'] / r['server_pca_median_s'])} | "
                     f"{fmt_rate(r['points'] / r['open3d_median_s'])} | {f2(r['open3d_median_s'] / r['server_pca_median_s'])} |")
        L.append("")
    if res.get("orient"):
        L.append("## Normal orientation: orient=consistent vs Open3D\n")
        L.append("Server: `?model=pca&outputs=normals,sharp&orient=consistent`, its `timings_ms.orient`. Open3D: "
                 "`orient_normals_consistent_tangent_plane(16)` after `estimate_normals(KNN 16)` (only the orientation timed), "
                 "one run and only up to 100k points (about 3 minutes per 100k here; n/a above). Medians. Orientation at 1M-10M "
                 "points on real ABC parts, with agreement and memory: `bench/orient_scale.py` → `orient_scale.md`.\n")
        L.append("| points | runs | server orient s | Open3D orient s | server points/s | Open3D points/s | Open3D / server |")
        L.append("|---:|---:|---:|---:|---:|---:|---:|")
        for r in res["orient"]:
            L.append(f"| {r['points']:,} | {r['reps']} | {f2(r['server_orient_median_s'], 3)} | {f2(r['open3d_median_s'], 3)} | "
                     f"{fmt_rate(r['points'] / r['server_orient_median_s'])} | {fmt_rate(r['points'] / r['open3d_median_s'])} | "
                     f"{f2(r['open3d_median_s'] / r['server_orient_median_s'])} |")
        L.append("")
    if res.get("memory"):
        L.append("## Peak memory\n")
        L.append("A fresh server per row, warmed with one small request; VmHWM (peak resident set) from `/proc/PID/status` after the request, "
                 "and the largest VmRSS sampled every 20 ms during it.\n")
        L.append("| model | points | patches | request MB | response MB | RSS before MiB | peak RSS (VmHWM) MiB | sampled max RSS MiB | request s | points/s |")
        L.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in res["memory"]:
            L.append(f"| {r['model']} | {r['points']:,} | {r['patches']} | {r['request_bytes'] / 1e6:.1f} | {r['response_bytes'] / 1e6:.1f} | {r['rss_before'] / 2**20:.0f} | "
                     f"**{r['hwm_after'] / 2**20:.0f}** | {r['rss_sampled_max'] / 2**20:.0f} | {r['wall_s']:.1f} | {fmt_rate(r['points'] / r['wall_s'])} |")
        L.append("")
        h = res.get("e2e_server_hwm")
        if h:
            L.append(f"The end-to-end section's server (one process for all its requests, largest {h['largest_points']:,} points with "
                     f"`{h['model']}`) peaked at {h['hwm'] / 2**20:.0f} MiB.\n")
    if res.get("not_run") or res.get("not_run_notes"):
        L.append("## Not measured in this run\n")
        for x in res.get("not_run", []) + res.get("not_run_notes", []):
            L.append(f"- {x}")
        L.append("")
    if res.get("findings"):
        L.append("## What the figures say\n")
        L.append(res["findings"] + "\n")
    if res.get("recommendation"):
        L.append("## Batching and thread defaults (recommendation)\n")
        L.append(res["recommendation"] + "\n")
    L.append("## Reproduce\n")
    L.append("```\nbash scripts/setup-ort.sh && cargo build --release   # the binary and ONNX Runtime\npip install -r bench/requirements.txt\n"
             f"{res['command']}\n```\n")
    L.append("Raw data: `results.json` beside this file; server logs of the run under `bench/out/`.\n")
    return "\n".join(L)


# --- main -----------------------------------------------------------------------------------------------
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run, < 2 minutes")
    ap.add_argument("--binary", type=Path, default=REPO / "target/release/geoattn")
    ap.add_argument("--models", type=Path, default=REPO / "models")
    ap.add_argument("--model", default="ga", help="learned model for e2e and sweep (ga or dgcnn)")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="intra-op threads, server and raw ORT")
    ap.add_argument("--out", type=Path, help="results directory [bench/results, or bench/out/quick with --quick]")
    ap.add_argument("--sections", default="e2e,flops,knn,pca,orient,memory,sweep")
    ap.add_argument("--e2e-sizes", help="points:runs,... e.g. 10000:3,100000:2")
    ap.add_argument("--sweep-clients", default=None)
    ap.add_argument("--sweep-seconds", type=float, default=None)
    ap.add_argument("--sweep-configs", default=None, help="semicolon-separated labels of the sweep's server configs to run")
    ap.add_argument("--request-timeout", type=float, default=900.0)
    ap.add_argument("--max-minutes", type=float, default=None, help="refuse to start a section past this budget")
    ap.add_argument("--large", action="store_true", help=f"also the learned model on 1M points (end to end + peak memory); long on CPU")
    ap.add_argument("--raw-threads", default="", help="also time raw ORT (batch 1) at these intra-op thread counts, e.g. 1,2")
    ap.add_argument("--report-only", action="store_true", help="re-render RESULTS.md from results.json (+ notes.json) in --out; runs nothing")
    ap.add_argument("--gpu", action="store_true", help="GPU host (bench/gpu.sh): sweep GPU batch sizes too")
    ap.add_argument("--baseline", help="git revision to compare with: built under bench/out/, run side by side "
                    "with this build on the same clouds (the baseline section)")
    ap.add_argument("--baseline-sizes", default="100000:2", help="points:runs,... for the baseline section")
    ap.add_argument("--baseline-models", default="ga,dgcnn")
    a = ap.parse_args()

    if a.report_only:
        out = a.out or REPO / "bench/results"
        res = json.loads((out / "results.json").read_text())
        notes = out / "notes.json"
        if notes.exists():
            extra = json.loads(notes.read_text())
            res.update({k: v for k, v in extra.items() if k != "not_run"})
            res["not_run_notes"] = extra.get("not_run", [])
        (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
        (out / "RESULTS.md").write_text(report(res))
        log(f"re-rendered {out / 'RESULTS.md'} from results.json")
        return 0
    if not a.binary.exists():
        log(f"{a.binary} missing: build it with `cargo build --release` (and `bash scripts/setup-ort.sh` for ONNX Runtime)")
        return 2
    out = a.out or (REPO / "bench/out/quick" if a.quick else REPO / "bench/results")
    out.mkdir(parents=True, exist_ok=True)
    logdir = REPO / "bench/out/logs"
    logdir.mkdir(parents=True, exist_ok=True)

    class Cfg:
        pass

    cfg = Cfg()
    cfg.binary, cfg.models, cfg.model, cfg.threads, cfg.logdir = a.binary.resolve(), a.models.resolve(), a.model, a.threads, logdir
    cfg.request_timeout = a.request_timeout
    Server.request_timeout_s = a.request_timeout
    cfg.gpu = a.gpu
    cfg.raw_threads = [int(t) for t in a.raw_threads.split(",") if t]
    cfg.raw_b4_max_points = 20_000
    cfg.open3d_orient_max_points = 100_000
    if a.quick:
        cfg.e2e_sizes = [(4_000, 1)]
        cfg.knn_sizes = [(10_000, 1)]
        cfg.pca_sizes = [(100_000, 1)]
        cfg.orient_sizes = [(10_000, 1)]
        cfg.memory_cases = [("pca", 100_000)]
        cfg.sweep_configs = [("off", a.threads, 1, 0), ("on", a.threads, 4, 1)]
        cfg.sweep_clients = [1, 4]
        cfg.sweep_seconds = 2.0
    else:
        cfg.e2e_sizes = [(10_000, 3), (100_000, 2)]
        cfg.knn_sizes = [(100_000, 3), (1_000_000, 1)]
        cfg.pca_sizes = [(100_000, 3), (1_000_000, 3)]
        cfg.orient_sizes = [(100_000, 3), (1_000_000, 3)]
        cfg.memory_cases = [("pca", 1_000_000)]  # add (a.model, 1_000_000) with --large: ~3 min on this machine (bench/results/large)
        other_threads = 2 if a.threads == 1 else 1  # the thread count the sweep compares the default with
        # (label, --threads, --max-batch, --max-queue-delay-ms, further server arguments...)
        cfg.sweep_configs = [("off (CPU default)", a.threads, 1, 0), ("off, no solo session", a.threads, 1, 0, "--solo-threads", "1"),
                             ("on, b4 1ms", a.threads, 4, 1), ("on, b8 2ms", a.threads, 8, 2),
                             (f"off, {other_threads} thread{'s' if other_threads > 1 else ''}", other_threads, 1, 0)]
        cfg.sweep_clients = [1, 2, 4, 8, 16, 32]
        cfg.sweep_seconds = 6.0
    if a.sweep_configs:
        cfg.sweep_configs = [c for c in cfg.sweep_configs if c[0] in a.sweep_configs.split(";")]
    if a.large or a.gpu:
        cfg.memory_cases.append((a.model, 1_000_000))
    if a.gpu:
        cfg.sweep_configs += [("gpu b32 5ms", a.threads, 32, 5), ("gpu b64 5ms", a.threads, 64, 5)]
        cfg.raw_b4_max_points = 10**9
    if a.e2e_sizes:
        cfg.e2e_sizes = [tuple(int(v) for v in s.split(":")) for s in a.e2e_sizes.split(",")]
    if a.sweep_clients:
        cfg.sweep_clients = [int(c) for c in a.sweep_clients.split(",")]
    if a.sweep_seconds:
        cfg.sweep_seconds = a.sweep_seconds
    cfg.sweep_points = 1024
    cfg.sweep_max_requests = 10_000
    cfg.baseline = a.baseline
    cfg.baseline_sizes = [tuple(int(v) for v in s.split(":")) for s in a.baseline_sizes.split(",")]
    cfg.baseline_models = a.baseline_models.split(",")

    started = time.monotonic()
    res = {"command": "python3 bench/run.py " + " ".join(shlex.quote(x) for x in sys.argv[1:]), "date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
           "binary": str(cfg.binary.relative_to(REPO)) if cfg.binary.is_relative_to(REPO) else str(cfg.binary), "threads": a.threads, "machine": machine(), "quick": a.quick,
           "sweep_points": cfg.sweep_points, "sweep_seconds": cfg.sweep_seconds, "gpu": a.gpu}
    res["command"] = res["command"].strip()
    try:
        import open3d as o3d

        res["open3d_version"] = o3d.__version__
    except ImportError:
        pass
    sections = a.sections.split(",")
    res["not_run"] = []

    def budget_ok(name):
        if a.max_minutes and (time.monotonic() - started) / 60 > a.max_minutes:
            res["not_run"].append(f"{name}: skipped, the run was past its --max-minutes {a.max_minutes} budget")
            return False
        return True

    def write():
        res["wall_s"] = time.monotonic() - started
        notes = out / "notes.json"
        if notes.exists():  # hand-written notes (recommendation, what was not run) kept across reruns
            extra = json.loads(notes.read_text())
            res.update({k: v for k, v in extra.items() if k != "not_run"})
            res["not_run_notes"] = extra.get("not_run", [])
        (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
        (out / "RESULTS.md").write_text(report(res))

    srv = Server(cfg.binary, cfg.models, cfg.threads, log_path=logdir / "server-main.log")
    try:
        if "e2e" in sections and budget_ok("e2e"):
            section_e2e(srv, cfg, res)
            write()
        elif "e2e_config" not in res:
            card = json.loads(srv.get("/v1/models")[1])
            info = next(m for m in card["models"] if m["name"] == cfg.model)
            res["e2e_config"] = {"model": cfg.model, "patch_points": info["patch_points"],
                                 "server_max_batch": card.get("max_batch"), "server_max_queue_delay_ms": card.get("max_queue_delay_ms")}
        if "flops" in sections:
            section_flops(cfg, res)
        if "knn" in sections and budget_ok("knn"):
            section_knn(srv, cfg, res)
            write()
        if "pca" in sections and budget_ok("pca"):
            section_pca(srv, cfg, res)
            write()
        if "orient" in sections and budget_ok("orient"):
            section_orient(srv, cfg, res)
            write()
    finally:
        srv.stop()
    small = [c for c in cfg.memory_cases if c[0] == "pca"]
    large = [c for c in cfg.memory_cases if c[0] != "pca"]
    if "memory" in sections and small and budget_ok("memory (pca)"):
        section_memory(cfg, res, small)
        write()
    if "sweep" in sections and budget_ok("sweep"):
        section_sweep(cfg, res)
        write()
    if cfg.baseline and budget_ok("baseline"):
        section_baseline(cfg, res)
        write()
    # Last, because it is the longest: a learned model on the largest cloud (end to end + peak memory).
    if "memory" in sections and large and budget_ok(f"memory + e2e ({large[0][0]}, {large[0][1]:,} points)"):
        section_memory(cfg, res, large)
    write()
    md = report(res)
    print(md)
    log(f"wrote {out / 'RESULTS.md'} and results.json in {res['wall_s'] / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
