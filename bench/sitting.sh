#!/usr/bin/env bash
# Usage: bench/sitting.sh [ROUNDS] [PIREWARD]      (from anywhere; docs/performance.md)
# One sitting of issue 12's comparison: ROUNDS (default 4) rounds of the JAX peer in f64 and f32
# (whole update jitted, 1000 updates fused with lax.scan) and `pireward bench --json`, all in one
# bench/window.sh window (vCPU 0, every other cargo/pireward/python process paused). The raw JSON
# lines go to $SITTING_OUT (default runs/sitting-<UTC time>.jsonl); then the per-round values,
# their medians and the ratios of medians are printed (bench/sitting_summary.py).
# The peers' Python is $PEERS_PYTHON (default ~/.venvs/peers/bin/python; bench/peers/README.md
# builds it). PIREWARD defaults to target/release/pireward (`cargo build --release`).
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-4}
bin=${2:-target/release/pireward}
py=${PEERS_PYTHON:-$HOME/.venvs/peers/bin/python}
case $rounds in '' | *[!0-9]* | 0) echo "sitting.sh: ROUNDS must be a positive integer, not '$rounds'" >&2; exit 2 ;; esac
[ -x "$py" ] || { echo "sitting.sh: no peers' Python at $py (set PEERS_PYTHON; bench/peers/README.md builds the venv)" >&2; exit 2; }
[ -x "$bin" ] || { echo "sitting.sh: no pireward binary at $bin (cargo build --release, or pass its path)" >&2; exit 2; }
out=${SITTING_OUT:-runs/sitting-$(date -u +%Y%m%dT%H%M%SZ).jsonl}
mkdir -p "$(dirname "$out")"
export JAX_PLATFORMS=cpu XLA_FLAGS=--xla_cpu_multi_thread_eigen=false OMP_NUM_THREADS=1
jax=bench/peers/jax_ddpg.py
# About a minute a round here; the window's limit leaves room for slower machines.
limit=$((rounds * 150 + 60))
echo "sitting: $rounds rounds, $bin against $jax ($py), raw lines → $out" >&2
bench/window.sh "$limit" bash -c "for r in \$(seq $rounds); do
  echo round \$r >&2
  '$py' $jax --dtype float64 --updates 40000 --scan 1000
  '$py' $jax --dtype float32 --updates 80000 --scan 1000
  '$bin' bench --json
done" >"$out"
python3 bench/sitting_summary.py "$out"
