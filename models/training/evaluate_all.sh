#!/usr/bin/env bash
# Every evaluation of models/eval/README.md, of the ONNX files in models/, through the release binary: first the
# clean validation suite with --embed (it writes geoattn.metrics into the ONNX files, so nothing else may read them
# meanwhile), then the rest as one-thread jobs, two at a time (this machine has 2 cores), the longest first so the
# two queues end together. Each job writes its own models/eval/results*.{md,json}; logs go to $LOGS.
#
#     models/training/evaluate_all.sh            # after export.py; the figures of the card and the README
set -euo pipefail
cd "$(dirname "$0")/../.."
export LOGS=${LOGS:-$(mktemp -d)}

run_job() {
  local log="$LOGS/$(echo "$1" | tr -c 'a-z0-9' '_').log"
  # shellcheck disable=SC2086  # the job's arguments split on purpose
  if python3 models/training/evaluate.py --threads 1 $1 > "$log" 2>&1; then echo "done: $1"; else echo "FAILED: $1 ($log)"; return 1; fi
}
export -f run_job

run_job "--embed"

# longest first (their wall times on the 2-core machine, from the result files' wall_s)
jobs=(
  "--set step-test --condition noisy --models ga dgcnn --rotations 8"
  "--set sheets-val"
  "--set step-test --models ga dgcnn --rotations 8"
  "--set step-test --models ga dgcnn --rotations 4"
  "--condition dense --models ga dgcnn --rotations 8"
  "--set step-test --condition noisy --models ga dgcnn --rotations 4"
  "--set step-test --condition dense"
  "--condition dense --models ga dgcnn --rotations 4"
  "--set step-test"
  "--set step-test --condition scan --models ga dgcnn --rotations 8"
  "--set step-test --condition scan --models ga dgcnn --rotations 4"
  "--set step-test --condition noisy"
  "--models ga dgcnn --rotations 8"
  "--models ga dgcnn --rotations 4"
  "--condition noisy --models ga dgcnn --rotations 8"
  "--condition noisy --models ga dgcnn --rotations 4"
  "--condition dense"
  "--set step-test --condition scan"
  "--condition scan --models ga dgcnn --rotations 8"
  "--condition noisy"
  "--set synth-test"
  "--condition scan --models ga dgcnn --rotations 4"
  "--condition strays"
  "--set fandisk"
  "--condition scan"
  "--condition uneven"
)
printf '%s\n' "${jobs[@]}" | xargs -P 2 -I{} bash -c 'run_job "$@"' _ {}
echo "logs: $LOGS"
