#!/usr/bin/env python3
"""Session 22's diagnosis of ACC pi2's chatter at 4 updates a step (docs/recipe.md "Session 22").

python3 chatter.py            the arms table, from the committed table.csv files
python3 chatter.py --curves   tv_over_steps.csv from local run directories (curve.csv of every
                              run; the directories are not committed, the CSV is)

Medians over seeds 0-9 of the final policies' jerk total variation (m/s^3), its peak after the
transient, the base episodic reward and the steady-state error, per arm.
"""
import csv
import os
import sys
from statistics import median

HERE = os.path.dirname(os.path.abspath(__file__))
UPS = os.path.dirname(HERE)
RESULTS = os.path.dirname(UPS)

ARMS = [
    ("cell A: 4 updates a step, defaults", os.path.join(UPS, "acc_utd_4", "table.csv")),
    ("(a) + observe t/T and c_I", os.path.join(HERE, "observe", "table.csv")),
    ("(b) + constant exploration noise", os.path.join(HERE, "noise", "table.csv")),
    ("(c) + a quarter of both learning rates", os.path.join(HERE, "lr4", "table.csv")),
    ("1 update a step, defaults", os.path.join(RESULTS, "table.csv")),
]


def runs(path):
    return [r for r in csv.DictReader(open(path)) if r["env"] == "acc" and r["method"] == "pi2"]


def arms_table():
    print("| pi2, ACC, seeds 0–9 | runs | median final TV (m/s³) | seeds with TV > 100 | median final peak after the transient | median final reward | median final error (m) | median best reward | median best TV |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, path in ARMS:
        if not os.path.exists(path):
            continue
        r = runs(path)
        med = lambda c: median(float(x[c]) for x in r)
        over = sum(float(x["final_rate_total_variation"]) > 100 for x in r)
        print(
            f"| {name} | {len(r)} | {med('final_rate_total_variation'):.1f} | {over} of {len(r)} | "
            f"{med('final_rate_peak_after_transient'):.2f} | {med('final_episodic_reward'):.3f} | "
            f"{med('final_steady_state_error'):.3g} | {med('best_episodic_reward'):.3f} | "
            f"{med('best_rate_total_variation'):.1f} |"
        )


# Where session 22 read the curves (local directories of sessions 20-22 on the Zen 3 EPYC).
CURVES = {
    "1x": "/work/sci/s20/fresh/runs/reproduce/runs",
    "utd2": "/work/sci/s21/runs/acc-utd2/runs",
    "utd4": "/work/sci/s21/runs/acc-utd4/runs",
}


def curves():
    out = csv.writer(open(os.path.join(HERE, "tv_over_steps.csv"), "w", newline=""))
    out.writerow(["cell", "method", "env_steps", "seeds", "tv_median", "reward_median"])
    for cell, d in CURVES.items():
        for m in ["qua", "pi1", "pi2", "abs"]:
            per = {}
            for s in range(10):
                for r in csv.DictReader(open(os.path.join(d, f"acc-{m}-seed{s}", "curve.csv"))):
                    per.setdefault(int(r["env_steps"]), []).append(
                        (float(r["rate_total_variation"]), float(r["episodic_reward"]))
                    )
            for step, v in sorted(per.items()):
                out.writerow([cell, m, step, len(v), repr(median(t for t, _ in v)), repr(median(w for _, w in v))])


if __name__ == "__main__":
    curves() if "--curves" in sys.argv else arms_table()
