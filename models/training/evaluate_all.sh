#!/usr/bin/env bash
# Every evaluation of models/eval/README.md (the table in eval_suites.py), of the ONNX files in models/, through the
# release binary: first the clean validation suite with --embed (it writes geoattn.metrics into the ONNX files, so
# nothing else may read them meanwhile), then the rest as one-thread jobs, two at a time (this machine has 2 cores),
# the longest first so the two queues end together. Each job writes its own models/eval/results*.{md,json}; logs go to $LOGS.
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

# the rest of models/training/eval_suites.py's table, longest first by the shipped files' wall times
jobs_list=$(python3 models/training/eval_suites.py --jobs)  # a failure here stops the script, unlike in <(...)
mapfile -t jobs <<< "$jobs_list"
printf '%s\n' "${jobs[@]}" | xargs -P 2 -I{} bash -c 'run_job "$@"' _ {}
echo "logs: $LOGS"
