#!/usr/bin/env bash
# Wall-time benchmark of `pireward train --workers N` (docs/multiprocess.md).
# Usage: docs/multiprocess-bench.sh [REPS] [ENV_STEPS] [ENV_STEPS_EXPENSIVE] [LANE_STEPS]
#   (PIREWARD=path/to/pireward to choose a binary; ENV_STEPS=80000 is the default ACC config;
#   before step budgets the figures in docs/multiprocess.md were taken with 200 and 40 episodes)
# Runs are interleaved (N=0, N=1, N=0, ...) so that load from other processes hits both alike;
# the figure is the median of summary.json's wall_seconds (the whole run: worker start-up,
# handshake, training, final evaluation and output files).
set -euo pipefail
REPS=${1:-7}
ENV_STEPS=${2:-80000}
ENV_STEPS_X=${3:-24000}
LANE_STEPS=${4:-12000}   # lane qua against IASA (31-float records), every episode to the horizon
BIN=${PIREWARD:-target/release/pireward}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

median() { python3 -c 'import sys,statistics; print("%.3f" % statistics.median(float(x) for x in sys.argv[1:]))' "$@"; }

bench() { # label, workers list, env steps, model, reward, train args...
  local label=$1 workers=$2 env_steps=$3 env=$4 reward=$5; shift 5
  declare -A t
  local digests=""
  for r in $(seq 1 "$REPS"); do
    for w in $workers; do
      local out="$TMP/$label-$w-$r"
      "$BIN" train --env "$env" --reward "$reward" --env-steps "$env_steps" --workers "$w" --out "$out" "$@" >/dev/null 2>&1
      t[$w]="${t[$w]:-} $(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["wall_seconds"])' "$out/summary.json")"
      digests="$digests $(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["params_digest"][:16])' "$out/summary.json")"
      rm -rf "$out"
    done
  done
  # Every worker count gives the same run, bit for bit (docs/multiprocess.md).
  local distinct; distinct=$(echo $digests | tr ' ' '\n' | sort -u | wc -l)
  [ "$distinct" = 1 ] && echo "$label: params_digest $(echo $digests | cut -d" " -f1)... equal in every run" || echo "$label: params_digest DIFFERS:$digests"
  local base=""
  for w in $workers; do
    local m; m=$(median ${t[$w]})
    [ -z "$base" ] && base=$m
    printf '%-34s workers=%s  median %7.3f s  (x%.3f of workers=%s)  all:%s\n' "$label" "$w" "$m" \
      "$(python3 -c "print($m/$base)")" "${workers%% *}" "${t[$w]}"
  done
}

bench "acc default, steps_per_round=1" "0 1" "$ENV_STEPS" acc qua
bench "acc default, steps_per_round=16" "0 1" "$ENV_STEPS" acc qua --set train.steps_per_round=16
bench "extra_step_work=200, envs=4, spr=16" "0 1 2" "$ENV_STEPS_X" acc qua --envs 4 --set train.steps_per_round=16 --set train.extra_step_work=200 --set train.updates_per_round=4
bench "lane qua, seed 3, no envelope" "0 1" "$LANE_STEPS" lane qua --seed 3 --set envelope.enabled=false
bench "lane iasa, seed 3, no envelope" "0 1" "$LANE_STEPS" lane iasa --seed 3 --set envelope.enabled=false
