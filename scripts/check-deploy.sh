#!/usr/bin/env bash
# Deployment checks, offline and fast (< 1 minute); exits non-zero on the first failure.
#  1. Kubernetes and KServe manifests: schema validation (strict) + cross-checks, and a negative self-test
#     that proves broken manifests are rejected (deploy/validate.py).
#  2. Dockerfiles: hadolint, every referenced file and build stage exists, the required runtime settings.
#  3. The image's build steps (docker/build-steps.sh) run on the host in a temp dir: the runtime stage's
#     layout (ONNX Runtime library, models, binary), then the binary is started from that layout, as a
#     non-root user, and docker/healthcheck.sh must see /health answer (and fail on a closed port).
#  4. The CUDA stage's library linking, on a fake wheel tree (the real wheels are 2 GB).
# Needs target/release/geoattn for step 3 (skipped with a notice when missing, unless
# CHECK_DEPLOY_REQUIRE_BINARY=1, or CI=true).
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
PYTHON="${PYTHON:-python3}"
BIN="${GEOATTN_BIN:-$REPO/target/release/geoattn}"
STEPS="$REPO/docker/build-steps.sh"
TMP="$(mktemp -d /tmp/geoattn-check-deploy.XXXXXX)"
SERVER_PID=""
cleanup() {
  if [[ -n "$SERVER_PID" ]] && kill -0 "$SERVER_PID" 2>/dev/null; then kill "$SERVER_PID"; wait "$SERVER_PID" 2>/dev/null || true; fi
  rm -rf "$TMP"
}
trap cleanup EXIT
pass=0
ok() { echo "ok    $*"; pass=$((pass + 1)); }
fail() { echo "FAIL  $*" >&2; echo "check-deploy: $pass passed, 1 failed" >&2; exit 1; }
step() { echo; echo "== $*"; }

if ! "$PYTHON" -c 'import kubernetes_validate, jsonschema, yaml' 2>/dev/null || ! command -v hadolint >/dev/null; then
  echo "Installing deploy/requirements.txt"
  "$PYTHON" -m pip install --quiet --disable-pip-version-check -r deploy/requirements.txt
fi

step "Manifests (deploy/): schema + cross-checks"
validate_args=()
[[ -x "$BIN" ]] && validate_args+=(--binary "$BIN")
"$PYTHON" deploy/validate.py --quiet "${validate_args[@]}" || fail "deploy/ manifests do not validate"
ok "deploy/k8s and deploy/kserve validate (Kubernetes 1.30 and 1.37 strict schemas, KServe schema)${validate_args:+, GEOATTN_* env names checked against geoattn serve --help}"
"$PYTHON" deploy/validate.py --self-test >"$TMP/self-test.log" 2>&1 || { cat "$TMP/self-test.log"; fail "validator self-test: a broken manifest was accepted"; }
ok "validator rejects broken manifests: $(tail -n1 "$TMP/self-test.log")"
# The command-line path too: a broken file on disk must make the validator exit non-zero.
cat >"$TMP/broken.yaml" <<'YAML'
apiVersion: apps/v1
kind: Deployment
metadata: {name: broken}
spec:
  replicas: "three"
  selector: {matchLabels: {app: broken}}
  template:
    metadata: {labels: {app: broken}}
    spec: {containers: [{name: c, image: x, ports: [{containerPort: 80, name: http}]}]}
YAML
if "$PYTHON" deploy/validate.py --quiet "$TMP/broken.yaml" >"$TMP/broken.log" 2>&1; then
  fail "deploy/validate.py accepted $TMP/broken.yaml"
fi
ok "deploy/validate.py exits non-zero on a broken file ($(head -n1 "$TMP/broken.log" | cut -c1-100))"

step "Dockerfiles"
for df in docker/Dockerfile docker/Dockerfile.cuda; do
  lint="hadolint not installed"
  if command -v hadolint >/dev/null; then
    hadolint "$df" || fail "hadolint $df"
    lint="hadolint clean"
  fi
  # Every stage the Dockerfile runs exists in build-steps.sh.
  for stage in $(grep -v '^COPY' "$df" | grep -oE 'build-steps(\.sh)? [a-z-]+' | awk '{print $2}' | sort -u); do
    grep -qE "^  $stage\) " "$STEPS" || fail "$df runs build-steps stage '$stage', which build-steps.sh lacks"
  done
  # Every file copied from the build context exists.
  while read -r src; do
    compgen -G "$src" >/dev/null || fail "$df copies $src, which does not exist"
  done < <(grep -E '^COPY ' "$df" | grep -v -- '--from=' | sed -E 's/^COPY +//' | awk '{for (i = 1; i < NF; i++) print $i}')
  for want in 'USER 10001' 'HEALTHCHECK ' 'EXPOSE 8080 50051' 'GEOATTN_HTTP_ADDR=0.0.0.0:8080' 'ORT_DYLIB_PATH=/usr/local/lib/geoattn/libonnxruntime.so'; do
    grep -q "$want" "$df" || fail "$df lacks '$want'"
  done
  [[ -f "$df.dockerignore" ]] || fail "$df has no $df.dockerignore (the build context would include target/)"
  ok "$df: $lint, stages and sources exist, non-root, HEALTHCHECK, ports, env"
done
grep -q 'features "\$features"' "$STEPS" && grep -q 'build /src /out cuda' docker/Dockerfile.cuda || fail "Dockerfile.cuda does not build with --features cuda"
grep -q 'LD_LIBRARY_PATH=/usr/local/lib/geoattn/cuda' docker/Dockerfile.cuda || fail "Dockerfile.cuda does not set LD_LIBRARY_PATH"
for f in docker/build-steps.sh docker/healthcheck.sh scripts/check-deploy.sh bench/gpu.sh; do
  [[ -f "$f" ]] && { bash -n "$f" || fail "bash -n $f"; }
  if [[ -f "$f" ]] && command -v shellcheck >/dev/null; then shellcheck -S warning "$f" || fail "shellcheck $f"; fi
done
ok "Dockerfile.cuda builds with --features cuda and sets LD_LIBRARY_PATH; scripts parse"

step "Image build steps on the host (runtime stage layout)"
ROOT="$TMP/root"
if [[ -f .ort/onnxruntime/capi/libonnxruntime.so.1.31.1 ]]; then
  WHEEL=.ort   # the same `pip install --no-deps --target` tree the ort-cpu stage makes (scripts/setup-ort.sh)
else
  WHEEL="$TMP/wheel"
  bash "$STEPS" ort-cpu "$WHEEL"
fi
bash "$STEPS" ort-libs "$WHEEL" "$ROOT" >/dev/null
[[ "$(readlink "$ROOT/usr/local/lib/geoattn/libonnxruntime.so")" == libonnxruntime.so.1.31.1 ]] || fail "libonnxruntime.so link"
ok "ort-libs: $ROOT/usr/local/lib/geoattn/libonnxruntime.so -> libonnxruntime.so.1.31.1"
# Stages fail loudly on bad input.
if bash "$STEPS" ort-libs "$TMP/nowhere" "$TMP/x" 2>/dev/null; then fail "ort-libs accepted a missing wheel"; fi
if bash "$STEPS" layout /nonexistent models "$TMP/x" 2>/dev/null; then fail "layout accepted a missing binary"; fi
ok "stages refuse missing inputs"

step "CUDA stage (library links, on a fake wheel tree)"
FAKE="$TMP/cuda/opt/geoattn"
for lib in cu13/lib/libcudart.so.13 cu13/lib/libcublas.so.13 cu13/lib/libcublasLt.so.13 cu13/lib/libcufft.so.12 cu13/lib/libcurand.so.10 cudnn/lib/libcudnn.so.9; do
  mkdir -p "$FAKE/nvidia/$(dirname "$lib")"; echo fake >"$FAKE/nvidia/$lib"
done
bash "$STEPS" cuda-libs "$FAKE" "$TMP/cuda" >/dev/null || fail "cuda-libs on the fake tree"
# The links are relative, so the tree still resolves after it is copied to another root (the image's runtime stage).
cp -a "$TMP/cuda" "$TMP/cuda-copy"
for l in "$TMP"/cuda-copy/usr/local/lib/geoattn/cuda/*; do
  [[ -e "$l" ]] || fail "dangling CUDA link after copying the tree: $l -> $(readlink "$l")"
  [[ "$(readlink -f "$l")" == "$TMP/cuda-copy/"* ]] || fail "CUDA link escapes the copied tree: $l"
done
rm "$FAKE/nvidia/cudnn/lib/libcudnn.so.9"
if bash "$STEPS" cuda-libs "$FAKE" "$TMP/cuda2" >/dev/null 2>&1; then fail "cuda-libs accepted wheels without cuDNN"; fi
ok "cuda-libs links every library relatively and refuses an incomplete set"

step "Runtime stage: start the binary from the image layout"
if [[ ! -x "$BIN" ]]; then
  if [[ "${CHECK_DEPLOY_REQUIRE_BINARY:-0}" == 1 || "${CI:-}" == true ]]; then
    fail "$BIN missing (cargo build --release first)"
  fi
  echo "SKIP  $BIN missing: build it (cargo build --release) to check the runtime stage"
  echo; echo "check-deploy: $pass passed, 0 failed, 1 skipped"; exit 0
fi
bash "$STEPS" layout "$BIN" models "$ROOT" >/dev/null
bash "$STEPS" verify "$ROOT" >/dev/null || fail "verify stage"
ok "layout + verify: binary, $(ls "$ROOT/opt/geoattn/models" | wc -l) models, library"
port="$("$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
gport="$("$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
chmod 755 "$TMP"
run_as=()
if [[ $EUID -eq 0 ]] && command -v setpriv >/dev/null; then
  run_as=(setpriv --reuid=10001 --regid=10001 --clear-groups --)   # the image's non-root user
fi
# The image's environment, with the library path inside the temp root; cwd has no .ort/ to fall back on.
(cd "$ROOT" && exec env -i PATH=/usr/bin:/bin HOME=/nonexistent RUST_LOG=warn \
  GEOATTN_HTTP_ADDR="127.0.0.1:$port" GEOATTN_GRPC_ADDR="127.0.0.1:$gport" \
  ORT_DYLIB_PATH="$ROOT/usr/local/lib/geoattn/libonnxruntime.so" \
  "${run_as[@]}" "$ROOT/usr/local/bin/geoattn" serve --models-dir "$ROOT/opt/geoattn/models") >"$TMP/server.log" 2>&1 &
SERVER_PID=$!
healthy=0
for _ in $(seq 1 60); do
  if GEOATTN_HTTP_ADDR="0.0.0.0:$port" "$ROOT/usr/local/bin/geoattn-healthcheck" /health 2>/dev/null; then healthy=1; break; fi
  kill -0 "$SERVER_PID" 2>/dev/null || break
  sleep 0.5
done
[[ $healthy == 1 ]] || { tail -n 30 "$TMP/server.log" >&2; fail "the server from the image layout never answered /health"; }
ok "server started from the layout${run_as:+ as uid 10001}; docker/healthcheck.sh: /health healthy"
for _ in $(seq 1 60); do
  GEOATTN_HTTP_ADDR="0.0.0.0:$port" "$ROOT/usr/local/bin/geoattn-healthcheck" /ready 2>/dev/null && break
  sleep 0.5
done
GEOATTN_HTTP_ADDR="0.0.0.0:$port" "$ROOT/usr/local/bin/geoattn-healthcheck" /ready || fail "/ready never became healthy"
models_json="$(curl -fsS "http://127.0.0.1:$port/v1/models")" || fail "GET /v1/models"
for m in ga dgcnn; do
  grep -q "\"$m\"" <<<"$models_json" || fail "/v1/models does not list $m: ${models_json:0:300}"
done
ok "/ready healthy; /v1/models lists ga and dgcnn (models and ONNX Runtime found from the image paths)"
kill "$SERVER_PID"; wait "$SERVER_PID" 2>/dev/null || true; SERVER_PID=""
if GEOATTN_HTTP_ADDR="0.0.0.0:$port" "$ROOT/usr/local/bin/geoattn-healthcheck" /health 2>/dev/null; then
  fail "healthcheck reported healthy with no server"
fi
ok "healthcheck reports unhealthy once the server has stopped"
echo; echo "check-deploy: $pass passed, 0 failed"
