#!/usr/bin/env bash
# Set everything up, then serve the bundled models on CPU.
# Extra arguments go to `geoattn serve` (see `target/release/geoattn serve --help`).
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
bash scripts/setup.sh serve
exec target/release/geoattn serve --models-dir "$REPO/models" "$@"
