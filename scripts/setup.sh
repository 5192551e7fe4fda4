#!/usr/bin/env bash
# Everything geoattn needs on a fresh Debian machine with Rust and Python 3.11:
#   scripts/setup.sh serve   the ONNX Runtime library and a release build (enough to serve the bundled models)
#   scripts/setup.sh test    also the Python packages the test suite uses (PyTorch, onnxruntime, pytest, ...)
#                            and Debian's chromium, the headless browser of the viewer test
# Idempotent: a second run only checks.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
PURPOSE="${1:-serve}"
PYTHON="${PYTHON:-python3}"

command -v cargo >/dev/null || { echo "error: cargo not found — install Rust (https://rustup.rs)" >&2; exit 1; }
command -v "$PYTHON" >/dev/null || { echo "error: $PYTHON not found — install Python 3.11 with pip" >&2; exit 1; }

bash scripts/setup-ort.sh

if [[ "$PURPOSE" == "test" ]]; then
  echo "Installing the Python packages for the tests (training pipeline, protocol clients, deployment checks)"
  "$PYTHON" -m pip install --quiet --disable-pip-version-check \
    -r models/training/requirements.txt -r tests/python/requirements.txt -r deploy/requirements.txt
  # The Python client, installed the way its users install it (the tests import this copy).
  "$PYTHON" -m pip install --quiet --disable-pip-version-check ./clients/python
  if ! command -v chromium >/dev/null; then
    if command -v apt-get >/dev/null && [[ "$(id -u)" == 0 ]]; then
      echo "Installing chromium (Debian's package) for the viewer's headless browser test"
      apt-get update -q
      DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends chromium
    else
      echo "warning: no chromium, and no apt-get as root to install it: the viewer test will be skipped" >&2
    fi
  fi
fi

echo "Building geoattn (release)"
cargo build --release --locked
