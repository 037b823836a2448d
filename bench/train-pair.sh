#!/usr/bin/env bash
# Usage: bench/window.sh 300 bench/train-pair.sh OLD_BINARY NEW_BINARY [REPS]
# Wall time of one default training run (ACC, qua, seed 0, the default config) with two
# pireward binaries, interleaved REPS times (default 3); prints "rep binary seconds
# params_digest updates_per_second" per run. Same digests = the same numbers, faster or not.
set -eu
old=$1 new=$2 reps=${3:-3}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for r in $(seq "$reps"); do
  for b in "$old" "$new"; do
    out="$tmp/run"
    rm -rf "$out"
    s=$(date +%s.%N)
    "$b" train --env acc --reward qua --seed 0 --out "$out" >/dev/null 2>&1
    e=$(date +%s.%N)
    python3 -c "import json,sys; s=json.load(open('$out/summary.json')); print($r, '$b', round($e - $s, 2), s['params_digest'][:12], round(s['updates_per_second']))"
  done
done
