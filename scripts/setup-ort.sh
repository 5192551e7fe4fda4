#!/usr/bin/env bash
# Install the ONNX Runtime shared library that geoattn loads at run time (ort `load-dynamic`).
# It comes from the PyPI wheel, unpacked into the project-local .ort/ (git-ignored). Idempotent.
set -euo pipefail

ORT_VERSION="${ORT_VERSION:-1.31.1}"
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TARGET="$REPO/.ort"
LIB="$TARGET/onnxruntime/capi/libonnxruntime.so.$ORT_VERSION"

if [[ -f "$LIB" ]]; then
  echo "ONNX Runtime $ORT_VERSION already installed: $LIB"
  exit 0
fi

PYTHON="${PYTHON:-python3}"
echo "Installing ONNX Runtime $ORT_VERSION into $TARGET (PyPI wheel, no dependencies)"
"$PYTHON" -m pip install --quiet --disable-pip-version-check --no-deps --target "$TARGET" "onnxruntime==$ORT_VERSION"

if [[ ! -f "$LIB" ]]; then
  echo "error: the wheel did not contain $LIB" >&2
  exit 1
fi
echo "ONNX Runtime ready: $LIB"
echo "geoattn finds it there by itself; or set ORT_DYLIB_PATH=$LIB"
