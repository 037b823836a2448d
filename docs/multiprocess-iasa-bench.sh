#!/usr/bin/env bash
# IASA's 31-float records over `--workers 1` against in-process, beside qua (docs/multiprocess.md,
# "IASA's records over --workers 1"). Usage: docs/multiprocess-iasa-bench.sh [REPS] [ENV_STEPS]
# (PIREWARD=path/to/pireward to choose a binary). Prints one line per run: method, workers,
# repetition, summary.json's wall_seconds and the first 16 hex digits of params_digest.
set -euo pipefail
REPS=${1:-5}
ENV_STEPS=${2:-12000}
BIN=${PIREWARD:-target/release/pireward}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
for rep in $(seq 1 "$REPS"); do
  for m in qua iasa; do
    for w in 0 1; do
      d="$TMP/$m-w$w-r$rep"
      "$BIN" train --env lane --reward "$m" --seed 3 --env-steps "$ENV_STEPS" --set envelope.enabled=false \
        --workers "$w" --out "$d" >/dev/null 2>&1
      python3 -c 'import json,sys; s=json.load(open(sys.argv[1])); print(sys.argv[2], s["wall_seconds"], s["params_digest"][:16])' \
        "$d/summary.json" "$m w$w r$rep"
      rm -rf "$d"
    done
  done
done
