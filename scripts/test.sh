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
"$PYTHON" -m pytest tests/python -q

echo "== Deployment: Docker build steps on the host, Kubernetes and KServe manifests against their schemas"
bash scripts/check-deploy.sh

echo "== Training pipeline tests"
# Keep PyTorch to the machine's two cores and off the GPU whatever the host has.
OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}" CUDA_VISIBLE_DEVICES="" \
  "$PYTHON" -m pytest models/training/tests -q
