"""Start `target/release/geoattn serve` on free ports once per session and hand out its addresses."""

import os
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BINARY = Path(os.environ.get("GEOATTN_BIN", REPO / "target" / "release" / "geoattn"))


class Server:
    def __init__(self, proc, http, grpc):
        self.proc, self.http, self.grpc = proc, http, grpc


def _listening(proc, scheme):
    line = proc.stdout.readline()
    prefix = f"geoattn listening on {scheme}://"
    assert line.startswith(prefix), f"unexpected line {line!r} (is {BINARY} built?)"
    return line[len(prefix):].strip()


API_KEY = "python-test-key"


def _serve(*extra, models_dir=REPO / "models"):
    """The server with `extra` flags, once it is ready; stopped when the generator is closed."""
    assert BINARY.exists(), f"{BINARY} missing: run cargo build --release"
    env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "warn"))
    proc = subprocess.Popen(
        [str(BINARY), "serve", "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0",
         "--models-dir", str(models_dir), *extra],
        stdout=subprocess.PIPE, text=True, env=env,
    )
    try:
        http = _listening(proc, "http")
        grpc = _listening(proc, "grpc")
        deadline = time.time() + 120
        while True:
            try:
                with urllib.request.urlopen(f"http://{http}/v2/health/ready", timeout=5) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            assert proc.poll() is None, "server exited"
            assert time.time() < deadline, "not ready after 120 s"
            time.sleep(0.05)
        yield Server(proc, http, grpc)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="session")
def server():
    yield from _serve()


@pytest.fixture(scope="session")
def keyed_server():
    """A server that wants `Authorization: Bearer API_KEY`."""
    yield from _serve("--api-key", API_KEY)
