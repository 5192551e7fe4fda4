#!/usr/bin/env bash
# The build steps of the geoattn images, one function per stage, so that the Dockerfiles RUN exactly
# what CI runs on the host (scripts/check-deploy.sh executes these stages in a temp dir: there is no
# Docker engine on the CI machine, so the image itself is not built there, but its steps are).
#
#   build-steps.sh build SRC OUT [cargo features]   cargo build --release --locked, install the binary to OUT/geoattn
#   build-steps.sh ort-cpu WHEELDIR                 pip-install onnxruntime==$ORT_VERSION (no deps) into WHEELDIR
#   build-steps.sh ort-gpu WHEELDIR                 pip-install onnxruntime-gpu==$ORT_VERSION + the CUDA 13 wheels into WHEELDIR
#   build-steps.sh ort-libs WHEELDIR ROOT           copy ONNX Runtime's shared libraries to ROOT/usr/local/lib/geoattn/
#                                                   (libonnxruntime.so -> libonnxruntime.so.$ORT_VERSION, providers beside it)
#   build-steps.sh cuda-libs WHEELDIR ROOT          link every CUDA library of the nvidia-* wheels into ROOT/usr/local/lib/geoattn/cuda/
#   build-steps.sh layout BINARY MODELS ROOT        binary to ROOT/usr/local/bin/geoattn, MODELS/*.onnx to ROOT/opt/geoattn/models/,
#                                                   the health check to ROOT/usr/local/bin/geoattn-healthcheck
#   build-steps.sh user ROOT                        the non-root user geoattn (uid/gid 10001); ROOT=/ only (image build)
#   build-steps.sh verify ROOT                      check the layout: library is a shared object, models present, binary runs
#
# Paths inside an image (the server looks for ONNX Runtime at /usr/local/lib/geoattn/libonnxruntime.so by itself):
#   /usr/local/bin/geoattn, /usr/local/lib/geoattn/libonnxruntime.so, /opt/geoattn/models/*.onnx
set -euo pipefail

ORT_VERSION="${ORT_VERSION:-1.31.1}"
PYTHON="${PYTHON:-python3}"
GEOATTN_UID="${GEOATTN_UID:-10001}"
# CUDA 13 runtime wheels from PyPI that onnxruntime-gpu's CUDA provider loads (about 2 GB installed).
CUDA_WHEELS=(nvidia-cuda-runtime nvidia-cublas nvidia-curand nvidia-cufft nvidia-cudnn-cu13)

die() { echo "build-steps: error: $*" >&2; exit 1; }
need() { [[ $# -ge $1 ]] || die "stage needs $1 argument(s); see the header of $0"; }

stage_build() {
  need 2 "$@"
  local src="$1" out="$2" features="${3:-}"
  local args=(build --release --locked)
  [[ -n "$features" ]] && args+=(--features "$features")
  (cd "$src" && cargo "${args[@]}")
  mkdir -p "$out"
  install -m 0755 "$src/target/release/geoattn" "$out/geoattn"
  echo "build-steps: built $out/geoattn${features:+ (features: $features)}"
}

pip_target() {
  local dir="$1"; shift
  "$PYTHON" -m pip install --quiet --disable-pip-version-check --no-cache-dir --no-deps --target "$dir" "$@"
}

stage_ort_cpu() {
  need 1 "$@"
  pip_target "$1" "onnxruntime==$ORT_VERSION"
  [[ -f "$1/onnxruntime/capi/libonnxruntime.so.$ORT_VERSION" ]] || die "the onnxruntime wheel has no libonnxruntime.so.$ORT_VERSION"
}

stage_ort_gpu() {
  need 1 "$@"
  pip_target "$1" "onnxruntime-gpu==$ORT_VERSION" "${CUDA_WHEELS[@]}"
  [[ -f "$1/onnxruntime/capi/libonnxruntime_providers_cuda.so" ]] || die "the onnxruntime-gpu wheel has no CUDA provider library"
}

stage_ort_libs() {
  need 2 "$@"
  local capi="$1/onnxruntime/capi" dest="$2/usr/local/lib/geoattn"
  [[ -f "$capi/libonnxruntime.so.$ORT_VERSION" ]] || die "$capi/libonnxruntime.so.$ORT_VERSION not found (run the ort-cpu or ort-gpu stage first)"
  mkdir -p "$dest"
  # The runtime and every provider library of the wheel (CPU wheel: just the shared-provider stub;
  # GPU wheel: also libonnxruntime_providers_cuda.so, which ORT loads from the directory of libonnxruntime).
  install -m 0644 "$capi/libonnxruntime.so.$ORT_VERSION" "$dest/"
  local f
  for f in "$capi"/libonnxruntime_providers_*.so; do
    [[ -e "$f" ]] && install -m 0644 "$f" "$dest/"
  done
  ln -sfn "libonnxruntime.so.$ORT_VERSION" "$dest/libonnxruntime.so"
  ln -sfn "libonnxruntime.so.$ORT_VERSION" "$dest/libonnxruntime.so.1"
  echo "build-steps: ONNX Runtime $ORT_VERSION libraries in $dest: $(cd "$dest" && ls | tr '\n' ' ')"
}

stage_cuda_libs() {
  need 2 "$@"
  local nv="$1/nvidia" dest="$2/usr/local/lib/geoattn/cuda"
  [[ -d "$nv" ]] || die "$nv not found (run the ort-gpu stage first)"
  mkdir -p "$dest"
  # The wheels' directory layout differs between CUDA releases (nvidia/<lib>/lib, nvidia/cu13/lib, ...);
  # link every shared library wherever it is, so one LD_LIBRARY_PATH entry finds them all.
  # Relative links, so the tree can be copied to another root (the image's runtime stage) unchanged.
  local n=0 f
  while IFS= read -r -d '' f; do
    ln -sfn "$(realpath -s --relative-to="$dest" "$f")" "$dest/$(basename "$f")"
    n=$((n + 1))
  done < <(find "$nv" -name 'lib*.so*' \( -type f -o -type l \) -print0)
  [[ $n -gt 0 ]] || die "no shared libraries under $nv"
  local lib
  for lib in libcudart libcublas libcublasLt libcurand libcufft libcudnn; do
    compgen -G "$dest/$lib.so*" >/dev/null || die "$lib not found in the CUDA wheels under $nv"
  done
  echo "build-steps: linked $n CUDA libraries into $dest"
}

stage_layout() {
  need 3 "$@"
  local binary="$1" models="$2" root="$3" here
  here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
  [[ -x "$binary" ]] || die "binary $binary not found or not executable"
  compgen -G "$models/*.onnx" >/dev/null || die "no *.onnx in $models"
  install -D -m 0755 "$binary" "$root/usr/local/bin/geoattn"
  install -D -m 0755 "$here/healthcheck.sh" "$root/usr/local/bin/geoattn-healthcheck"
  mkdir -p "$root/opt/geoattn/models"
  install -m 0644 "$models"/*.onnx "$root/opt/geoattn/models/"
  echo "build-steps: layout in $root: $(ls "$root/opt/geoattn/models" | tr '\n' ' ')"
}

stage_user() {
  need 1 "$@"
  [[ "$1" == "/" ]] || die "the user stage only runs inside an image build (ROOT=/)"
  groupadd --system --gid "$GEOATTN_UID" geoattn
  useradd --system --uid "$GEOATTN_UID" --gid "$GEOATTN_UID" --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin geoattn
}

stage_verify() {
  need 1 "$@"
  local root="$1" lib="$1/usr/local/lib/geoattn/libonnxruntime.so"
  [[ -e "$lib" ]] || die "$lib missing"
  # A real ELF shared object, not a dangling link or a Git LFS pointer.
  [[ "$(head -c 4 "$(readlink -f "$lib")" | od -An -c | tr -d ' ')" == '177ELF' ]] || die "$lib is not an ELF file"
  # Its shared-library dependencies resolve in this root (libstdc++ comes with the base image; ldd is in libc-bin).
  if command -v ldd >/dev/null; then
    local missing
    missing="$(ldd "$(readlink -f "$lib")" | grep 'not found' || true)"
    [[ -z "$missing" ]] || die "$lib needs libraries that are missing: $missing"
  fi
  compgen -G "$root/opt/geoattn/models/*.onnx" >/dev/null || die "no models in $root/opt/geoattn/models"
  local f
  for f in "$root"/opt/geoattn/models/*.onnx; do
    [[ $(stat -c %s "$f") -gt 1024 ]] || die "$f is suspiciously small (an LFS pointer?)"
  done
  "$root/usr/local/bin/geoattn" --help >/dev/null || die "$root/usr/local/bin/geoattn --help failed"
  echo "build-steps: layout verified in $root"
}

[[ $# -ge 1 ]] || die "usage: $0 STAGE ARGS... (see the header)"
stage="$1"; shift
case "$stage" in
  build) stage_build "$@" ;;
  ort-cpu) stage_ort_cpu "$@" ;;
  ort-gpu) stage_ort_gpu "$@" ;;
  ort-libs) stage_ort_libs "$@" ;;
  cuda-libs) stage_cuda_libs "$@" ;;
  layout) stage_layout "$@" ;;
  user) stage_user "$@" ;;
  verify) stage_verify "$@" ;;
  *) die "unknown stage $stage" ;;
esac
