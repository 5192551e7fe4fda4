#!/usr/bin/env bash
# Set everything up, then run every test: the Rust unit and integration tests (against the real
# binary) and the training pipeline's tests (data labelling, networks, ONNX parity and metadata).
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
PYTHON="${PYTHON:-python3}"
bash scripts/setup.sh test

echo "== Rust tests"
cargo test --release --locked

echo "== Protocol clients nobody here wrote (tritonclient HTTP/gRPC, grpc health) and our Python client (clients/python, installed by setup.sh) against the release binary"
"$PYTHON" -m pytest tests/python -q --ignore=tests/python/test_viewer.py

echo "== Browser viewer (/viewer) in headless Chromium against the release binary"
if ! command -v chromium >/dev/null && [[ -z "${CHROMIUM:-}" ]]; then
  echo "!! WARNING: chromium not found: the viewer test is SKIPPED, not passed (scripts/setup.sh test installs it)" >&2
fi
"$PYTHON" -m pytest tests/python/test_viewer.py -q -rs

echo "== Deployment: Docker build steps on the host, Kubernetes and KServe manifests against their schemas"
bash scripts/check-deploy.sh

echo "== Training pipeline tests"
# Keep PyTorch to the machine's two cores and off the GPU whatever the host has.
OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}" CUDA_VISIBLE_DEVICES="" \
  "$PYTHON" -m pytest models/training/tests models/experiments/tests -q
