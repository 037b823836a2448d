#!/usr/bin/env python3
"""The medians and ratios of one sitting (bench/sitting.sh): reads its JSON lines (the JAX peer's
and `pireward bench --json`'s, in rounds) and prints, per precision, every round's updates/s, the
medians, the ratio of medians pireward / JAX and each round's ratio; then the f64 learner's
GFLOP/s and fraction of the measured peak. Usage: bench/sitting_summary.py SITTING.jsonl"""
import json
import statistics
import sys


def main(path):
    jax = {"float64": [], "float32": []}
    ours = {"float64": [], "float32": []}
    frac, gflops, peak = [], [], []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.startswith("{"):
                continue
            try:
                d = json.loads(line)
            except json.JSONDecodeError as e:
                sys.exit(f"{path}:{n}: not a JSON line ({e})")
            if d.get("impl") == "jax-scan":
                jax[d["dtype"]].append(d["updates_per_second"])
            elif "f64" in d and "f32" in d:
                ours["float64"].append(d["f64"]["updates_per_second"])
                ours["float32"].append(d["f32"]["updates_per_second"])
                frac.append(d["f64"]["fraction_of_peak"])
                gflops.append(d["f64"]["gflops"])
                peak.append(d["f64"]["peak_gflops"])
    if not ours["float64"] or not jax["float64"]:
        sys.exit(f"{path}: no complete round (need the JAX peer's and pireward bench's lines)")
    print(f"{path}: {len(ours['float64'])} rounds of pireward, {len(jax['float64'])} of JAX f64")
    print("| | JAX jit+scan (median) | pireward (median) | pireward / JAX | rounds |")
    print("| --- | --- | --- | --- | --- |")
    for dt, name in [("float64", "f64"), ("float32", "f32")]:
        j, p = jax[dt], ours[dt]
        if not j or not p:
            continue
        rounds = ", ".join(f"{b / a:.2f}" for a, b in zip(j, p))
        print(
            f"| {name} | {statistics.median(j):,.0f} ({min(j):,.0f}–{max(j):,.0f}) "
            f"| {statistics.median(p):,.0f} ({min(p):,.0f}–{max(p):,.0f}) "
            f"| {statistics.median(p) / statistics.median(j):.2f}× | {rounds} |"
        )
    print(
        f"f64 learner: {min(gflops):.1f}–{max(gflops):.1f} GFLOP/s, "
        f"{100 * min(frac):.0f}–{100 * max(frac):.0f} % of the measured peak "
        f"({statistics.median(peak):.1f} GFLOP/s, median)"
    )


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
