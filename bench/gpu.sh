#!/usr/bin/env bash
# Run the benchmark suite on a GPU host with the CUDA build. Not run in the CPU-only session that produced
# bench/results/RESULTS.md. Needs an NVIDIA driver that supports CUDA 13, Rust, Python 3.11 with pip.
#
#   bash bench/gpu.sh [--quick] [run.py args...]
#
# 1. onnxruntime-gpu 1.31.1 + NVIDIA's CUDA 13 wheels into .ort-gpu/ (about 2 GB), by the same stages the
#    CUDA image uses (docker/build-steps.sh ort-gpu / ort-libs / cuda-libs), into .ort-gpu/root/.
# 2. cargo build --release --features cuda into target/cuda/ (the CPU build in target/release is untouched).
# 3. The server finds ONNX Runtime through ORT_DYLIB_PATH and the CUDA libraries through LD_LIBRARY_PATH; it
#    reports the provider it really got in /v1/models (RESULTS.md shows it). The raw-ORT comparator uses the
#    same onnxruntime-gpu wheel through PYTHONPATH with the CUDA provider.
# 4. The suite, results into bench/results-gpu/ (GPU defaults: larger batches; the sweep adds b32/5 ms).
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
PYTHON="${PYTHON:-python3}"
command -v nvidia-smi >/dev/null || { echo "error: nvidia-smi not found: this script needs an NVIDIA GPU host" >&2; exit 1; }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader

WHEEL="$REPO/.ort-gpu/wheel"
ROOT="$REPO/.ort-gpu/root"
if [[ ! -f "$ROOT/usr/local/lib/geoattn/libonnxruntime.so" ]]; then
  bash docker/build-steps.sh ort-gpu "$WHEEL"
  bash docker/build-steps.sh ort-libs "$WHEEL" "$ROOT"
  bash docker/build-steps.sh cuda-libs "$WHEEL" "$ROOT"
fi
CARGO_TARGET_DIR="$REPO/target/cuda" cargo build --release --locked --features cuda

export ORT_DYLIB_PATH="$ROOT/usr/local/lib/geoattn/libonnxruntime.so"
export LD_LIBRARY_PATH="$ROOT/usr/local/lib/geoattn/cuda:$ROOT/usr/local/lib/geoattn${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export PYTHONPATH="$WHEEL${PYTHONPATH:+:$PYTHONPATH}"   # onnxruntime-gpu for the raw comparator
export BENCH_ORT_PROVIDERS="CUDAExecutionProvider,CPUExecutionProvider"
exec "$PYTHON" bench/run.py --binary "$REPO/target/cuda/release/geoattn" --out "$REPO/bench/results-gpu" --gpu "$@"
