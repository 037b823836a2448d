//! `pireward reproduce` end to end on a reduced sweep (1 seed, 450 environment steps, both models): the
//! report, the CSV and every figure are written; the CSV's numbers are the runs' `summary.json`
//! values bit for bit; a sweep's run equals the same run trained alone; a second invocation skips
//! every finished run, and a run with a checkpoint but no summary is resumed.

use std::path::Path;

use crate::common::{ok, refused, run, scratch};

/// The tiny learner both the sweep and the standalone run use.
const SMALL: [&str; 6] =
    ["--set", "train.eval_every_steps=150", "--set", "ddpg.warmup_steps=20", "--set", "ddpg.batch_size=16"];

fn reproduce(out: &Path) -> String {
    let args = ["reproduce", "--seeds", "1", "--env-steps", "450", "--env", "all", "--jobs", "2"];
    ok(&run(&[&args[..], &SMALL, &["--out", out.to_str().unwrap()]].concat()))
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A CSV cell as f64 bits (empty cells are `None`).
fn cell(row: &[&str], header: &[&str], name: &str) -> Option<u64> {
    let i = header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no column {name}"));
    let c = row[i];
    (!c.is_empty()).then(|| c.parse::<f64>().unwrap().to_bits())
}

fn bits(v: &serde_json::Value) -> Option<u64> {
    v.as_f64().map(f64::to_bits)
}

const FIGURES: [&str; 8] = [
    "fig3_acc_spacing_error.svg",
    "fig4_acc_jerk.svg",
    "seeds_acc.svg",
    "learning_acc.svg",
    "fig5_lane_lateral_offset.svg",
    "fig6_lane_wheel_angle_rate.svg",
    "seeds_lane.svg",
    "learning_lane.svg",
];
/// The metrics, as the core names them.
const METRICS: [&str; pireward::Metrics::COUNT] = pireward::Metrics::NAMES;

#[test]
fn reduced_sweep_writes_everything_and_skips_on_rerun() {
    let out = scratch("sweep");
    let first = reproduce(&out);
    assert!(first.contains("10 trained"), "{first}"); // four variants and IASA, two models

    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for needle in [
        "Table III",
        "Table IV",
        "IPO-qua",
        "IPO-pi1",
        "DDPG-qua-pi1",
        "DDPG-abs",
        "DDPG-IASA",
        "P(sse_iasa < sse_pi1)",
        "P(reward_iasa > reward_pi2)",
        "P(TV_pi1 < TV_abs)",
        "IQM",
        "probability of improvement",
        "success rates",
        "Ablations",
        "Verdict",
        "Wall time",
        "Per-seed",
        "Learning over the budget",
    ] {
        assert!(report.contains(needle), "report.md lacks `{needle}`");
    }
    // learning.csv: with one seed a method, every row is that run's evaluation in curve.csv.
    let learning = std::fs::read_to_string(out.join("learning.csv")).unwrap();
    let mut lines = learning.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let mut n_points = 0;
    for line in lines {
        let row: Vec<&str> = line.split(',').collect();
        let (env, method, steps) = (row[0], row[1], row[2]);
        assert_eq!(row[3], "1", "{line}");
        let curve =
            std::fs::read_to_string(out.join("runs").join(format!("{env}-{method}-seed0")).join("curve.csv")).unwrap();
        let mut curve_lines = curve.lines();
        let curve_header: Vec<&str> = curve_lines.next().unwrap().split(',').collect();
        let point: Vec<&str> = curve_lines
            .map(|l| l.split(',').collect::<Vec<&str>>())
            .find(|c| c[curve_header.iter().position(|h| *h == "env_steps").unwrap()] == steps)
            .unwrap_or_else(|| panic!("{env} {method}: no evaluation at {steps} steps"));
        for (q, col) in
            [("reward_q25", "episodic_reward"), ("reward_median", "episodic_reward"), ("sse_q75", "steady_state_error")]
        {
            assert_eq!(cell(&row, &header, q), cell(&point, &curve_header, col), "{line}");
        }
        n_points += 1;
    }
    let evaluations: usize = ["acc", "lane"]
        .iter()
        .flat_map(|env| ["qua", "pi1", "pi2", "abs", "iasa"].map(|m| format!("{env}-{m}-seed0")))
        .map(|run| std::fs::read_to_string(out.join("runs").join(run).join("curve.csv")).unwrap().lines().count() - 1)
        .sum();
    assert!(n_points > 0 && n_points == evaluations, "{n_points} rows, {evaluations} evaluations");
    // No ablation sweeps beside it: no ablation figure and no ablations.csv.
    assert!(!out.join("figures/ablations_acc.svg").exists() && !report.contains("ablations_acc.svg"));
    assert!(!out.join("ablations.csv").exists());
    for f in FIGURES {
        let svg = std::fs::read_to_string(out.join("figures").join(f)).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("<text") && svg.contains("<polyline"), "{f} is no chart");
        assert!(!svg.contains("NaN"), "{f} has NaN coordinates");
        assert!(report.contains(&format!("(figures/{f})")), "report.md does not embed {f}");
    }

    // Every number of table.csv is the runs' own summary.json (or the baseline's metrics.json).
    let csv = std::fs::read_to_string(out.join("table.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let mut n_runs = 0;
    let mut n_optimal = 0;
    for line in lines {
        let row: Vec<&str> = line.split(',').collect();
        assert_eq!(row.len(), header.len(), "{line}");
        let (env, method, seed) = (row[0], row[1], row[2]);
        if let Some(kind) = method.strip_prefix("optimal-") {
            n_optimal += 1;
            let m = json(&out.join("optimal").join(format!("{env}-{kind}")).join("metrics.json"));
            for k in METRICS {
                assert_eq!(cell(&row, &header, &format!("final_{k}")), bits(&m[k]), "{env} {method} {k}");
            }
            continue;
        }
        n_runs += 1;
        let s = json(&out.join("runs").join(format!("{env}-{method}-seed{seed}")).join("summary.json"));
        for k in METRICS {
            assert_eq!(cell(&row, &header, &format!("final_{k}")), bits(&s[k]), "{env} {method} {k}");
            assert_eq!(cell(&row, &header, &format!("best_{k}")), bits(&s["best"][k]), "{env} {method} best {k}");
        }
        assert_eq!(cell(&row, &header, "wall_seconds"), bits(&s["wall_seconds"]));
        let text =
            |name: &str| row[header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no column {name}"))];
        assert_eq!(text("config_hash"), s["config_hash"].as_str().unwrap());
        assert_eq!(text("params_digest"), s["params_digest"].as_str().unwrap());
        assert_eq!(text("episodes"), s["episodes"].to_string());
        assert_eq!(text("env_steps"), s["env_steps"].to_string());
        assert_eq!((text("env_steps_budget"), s["env_steps_budget"].as_u64()), ("450", Some(450)));
        // The paper has no IASA row: its paper columns are empty.
        let paper_empty = text("paper_steady_state_error").is_empty() && text("paper_episodic_reward").is_empty();
        assert_eq!(paper_empty, method == "iasa", "{line}");
    }
    // The optimum of every variant's objective: IPO-qua, IPO-abs, IPO-pi1, IPO-pi2 per model.
    assert_eq!((n_runs, n_optimal), (10, 8));

    // A sweep's run is the run trained alone.
    let alone = out.join("alone");
    ok(&run(&[
        &["train", "--env", "acc", "--reward", "pi1", "--seed", "0", "--env-steps", "450"][..],
        &SMALL,
        &["--out", alone.to_str().unwrap()],
    ]
    .concat()));
    let swept = json(&out.join("runs/acc-pi1-seed0/summary.json"));
    let single = json(&alone.join("summary.json"));
    for k in ["params_digest", "curve_digest", "config_hash", "updates"] {
        assert_eq!(swept[k], single[k], "{k}");
    }
    assert!(single["updates"].as_u64().unwrap() > 0, "the compared run must have learned something");

    // Second invocation: nothing to train. Then a run without summary.json is resumed.
    let digest = |p: &str| json(&out.join("runs").join(p).join("summary.json"))["params_digest"].clone();
    let before = digest("lane-abs-seed0");
    let second = reproduce(&out);
    assert!(second.contains("skipping 10 complete run(s)") && second.contains("0 trained"), "{second}");
    std::fs::remove_file(out.join("runs/lane-abs-seed0/summary.json")).unwrap();
    let third = reproduce(&out);
    assert!(third.contains("1 resumed") && third.contains("9 skipped"), "{third}");
    assert_eq!(digest("lane-abs-seed0"), before);

    // The sweep's own ACC runs, linked as an ablation (how a held-out subset of seeds is shown):
    // the rerun tables them, draws their figure and writes ablations.csv, whose medians are the
    // main runs' medians.
    let linked = out.join("ablations/linked/runs");
    std::fs::create_dir_all(&linked).unwrap();
    for m in ["qua", "pi1", "pi2", "abs"] {
        let name = format!("acc-{m}-seed0");
        std::os::unix::fs::symlink(out.join("runs").join(&name), linked.join(&name)).unwrap();
    }
    let fourth = reproduce(&out);
    assert!(fourth.contains("0 trained"), "{fourth}");
    assert!(out.join("figures/ablations_acc.svg").exists() && !out.join("figures/ablations_lane.svg").exists());
    let mut r = csv::Reader::from_path(out.join("ablations.csv")).unwrap();
    let h = r.headers().unwrap().clone();
    let col = |name: &str| h.iter().position(|c| c == name).unwrap_or_else(|| panic!("no column {name}"));
    let recs: Vec<csv::StringRecord> = r.records().map(Result::unwrap).collect();
    let of = |option: &str, method: &str| {
        recs.iter().find(|r| &r[col("option")] == option && &r[col("method")] == method && &r[col("env")] == "acc")
    };
    for m in ["qua", "pi1", "pi2", "abs"] {
        let (main, link) = (of("main runs", m).unwrap(), of("linked", m).unwrap());
        for c in ["seeds", "seed_list", "sse_median", "reward_median", "cost_pct", "successes"] {
            assert_eq!(main[col(c)], link[col(c)], "{m} {c}");
        }
    }
    assert_eq!(&of("linked", "pi1").unwrap()[col("seed_list")], "0");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("| ACC | linked | DDPG-qua-pi1 | 1 | "), "{report}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_foreign_run_directory_is_refused_before_anything_starts() {
    let out = scratch("foreign");
    let dir = out.join("runs/lane-qua-seed0");
    ok(&run(&["train", "--env", "lane", "--reward", "qua", "--env-steps", "150", "--out", dir.to_str().unwrap()]));
    // The sweep asks for another configuration (eval_every_steps differs) in the same directory.
    let o = run(&[
        "reproduce",
        "--env",
        "lane",
        "--seeds",
        "1",
        "--env-steps",
        "150",
        "--set",
        "train.eval_every_steps=150",
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("holds a run of another configuration") && err.contains("lane-qua-seed0"), "{err}");
    assert!(!out.join("runs/lane-pi1-seed0").exists(), "nothing may start");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn methods_trains_and_reports_only_the_named_ones() {
    let out = scratch("methods");
    let args = ["reproduce", "--env", "acc", "--seeds", "2", "--env-steps", "450", "--methods", "pi2,qua"];
    let stderr = ok(&run(&[&args[..], &SMALL, &["--out", out.to_str().unwrap()]].concat()));
    assert!(stderr.contains("4 runs (4 trained"), "{stderr}");
    let mut dirs: Vec<String> =
        std::fs::read_dir(out.join("runs")).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    dirs.sort();
    assert_eq!(dirs, ["acc-pi2-seed0", "acc-pi2-seed1", "acc-qua-seed0", "acc-qua-seed1"]);

    let csv = std::fs::read_to_string(out.join("table.csv")).unwrap();
    let methods: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').nth(1).unwrap()).collect();
    assert_eq!(methods.iter().filter(|m| !m.starts_with("optimal-")).count(), 4, "{csv}");
    assert!(methods.iter().all(|m| m.starts_with("optimal-") || *m == "qua" || *m == "pi2"), "{csv}");

    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("P(sse_pi2 < sse_qua)"), "pi2 is compared with qua");
    assert!(report.contains("not assessable (no runs)"), "pi1's claim has no runs");
    assert!(!report.contains("DDPG-IASA"), "IASA was not named");
    for f in ["fig3_acc_spacing_error.svg", "seeds_acc.svg", "learning_acc.svg"] {
        let svg = std::fs::read_to_string(out.join("figures").join(f)).unwrap();
        assert!(svg.starts_with("<svg") && !svg.contains("NaN"), "{f}");
    }

    // --first-seed: a sweep of seed 1 alone trains only that seed, bit-identical to the same
    // seed in the sweep above, and a sweep whose runs/ links to finished runs trains nothing.
    let digest =
        |dir: &Path, name: &str| json(&dir.join("runs").join(name).join("summary.json"))["params_digest"].clone();
    let fresh = scratch("first_seed");
    let args =
        ["reproduce", "--env", "acc", "--first-seed", "1", "--seeds", "1", "--env-steps", "450", "--methods", "qua"];
    let stderr = ok(&run(&[&args[..], &SMALL, &["--out", fresh.to_str().unwrap()]].concat()));
    assert!(stderr.contains("1 runs (1 trained"), "{stderr}");
    let dirs: Vec<String> =
        std::fs::read_dir(fresh.join("runs")).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert_eq!(dirs, ["acc-qua-seed1"]);
    assert_eq!(digest(&fresh, "acc-qua-seed1"), digest(&out, "acc-qua-seed1"));
    let report = std::fs::read_to_string(fresh.join("report.md")).unwrap();
    assert!(report.contains("- Seeds: 1 (1 per variant)"), "{report}");
    let linked = scratch("first_seed_linked");
    std::fs::create_dir_all(linked.join("runs")).unwrap();
    for name in ["acc-qua-seed1", "acc-pi2-seed1"] {
        std::os::unix::fs::symlink(out.join("runs").join(name), linked.join("runs").join(name)).unwrap();
    }
    let args = [
        "reproduce",
        "--env",
        "acc",
        "--first-seed",
        "1",
        "--seeds",
        "1",
        "--env-steps",
        "450",
        "--methods",
        "qua,pi2",
    ];
    let stderr = ok(&run(&[&args[..], &SMALL, &["--out", linked.to_str().unwrap()]].concat()));
    assert!(stderr.contains("0 trained") && stderr.contains("2 skipped"), "{stderr}");
    let table = std::fs::read_to_string(linked.join("table.csv")).unwrap();
    assert_eq!(table.lines().filter(|l| l.contains(",qua,") || l.contains(",pi2,")).count(), 2, "{table}");
    let o = out.to_str().unwrap();
    refused(
        &["reproduce", "--first-seed", "18446744073709551615", "--seeds", "2", "--out", o],
        &["--first-seed", "largest seed"],
    );
    let _ = std::fs::remove_dir_all(&fresh);
    let _ = std::fs::remove_dir_all(&linked);

    // --methods names the methods itself: --no-iasa beside it is refused, and so is a typo.
    refused(&["reproduce", "--methods", "qua", "--no-iasa", "--out", o], &["--no-iasa", "--methods"]);
    refused(&["reproduce", "--methods", "qua,pi3", "--out", o], &["pi3", "possible values"]);
    let _ = std::fs::remove_dir_all(&out);
}
