//! The `pireward` binary end to end: `optimal` and `simulate` outputs, their round trip, `--help`,
//! and every refusal (bad config files, bad action files) with its message and a non-zero exit.
//! These tests live in the harness package because only there Cargo builds the binary first and
//! exposes its path as `CARGO_BIN_EXE_pireward`.

use std::path::{Path, PathBuf};
use std::process::Output;

use crate::common::{refused, run, scratch, stderr, stdout};

const ACC: &str = include_str!("../../../configs/acc.toml");

fn json_of(o: &Output) -> serde_json::Value {
    assert!(o.status.success(), "failed: {}", stderr(o));
    serde_json::from_str(stdout(o).trim()).expect("stdout is one JSON object")
}

#[test]
fn optimal_json_reports_the_spec_value() {
    let v = json_of(&run(&["optimal", "--env", "acc", "--reward", "qua", "--json"]));
    for key in [
        "env",
        "reward",
        "episodic_reward",
        "steady_state_error",
        "steady_state_error_tail",
        "rate_peak",
        "rate_rms",
        "iterations",
        "solve_seconds",
    ] {
        assert!(v.get(key).is_some(), "missing key {key} in {v}");
    }
    let r = v["episodic_reward"].as_f64().unwrap();
    assert!((r - -9.111).abs() / 9.111 < 1e-3, "{r}");
    assert!(v["steady_state_error"].as_f64().unwrap() < 1e-4);
    assert_eq!(v["env"], "acc");
    assert_eq!(v["reward"], "qua");
}

#[test]
fn optimal_table_row_and_reward_refusal() {
    let o = run(&["optimal", "--env", "lane", "--reward", "qua"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2, "a header and one row: {text}");
    for col in ["env", "reward", "episodic_reward", "steady_state_error", "rate_peak", "iterations", "solve_seconds"] {
        assert!(lines[0].contains(col), "{text}");
    }
    assert!(lines[1].contains("lane") && lines[1].contains("-3.78"), "{text}");
    refused(&["optimal", "--env", "acc", "--reward", "pi3"], &["pi3", "qua", "pi1"]);
}

/// The optimum under each PI objective (issue 13): the independent values of the issue, within
/// 0.1 %, and what the integral term costs against IPO-qua (ACC −9.1176 vs −9.1110).
#[test]
fn optimal_under_the_pi_objectives() {
    for (env, kind, want, objective) in [
        ("acc", "pi1", -9.117641, Some(-9.118098)),
        ("acc", "pi2", -9.110979, None),
        ("lane", "pi1", -3.796763, Some(-3.797971)),
        ("lane", "pi2", -3.788056, None),
    ] {
        let v = json_of(&run(&["optimal", "--env", env, "--reward", kind, "--json"]));
        assert_eq!(v["reward"], kind);
        let r = v["episodic_reward"].as_f64().unwrap();
        assert!((r - want).abs() <= 1e-3 * want.abs(), "{env} {kind}: {r}");
        if let Some(o) = objective {
            let t = v["training_return"].as_f64().unwrap();
            assert!((t - o).abs() <= 1e-3 * o.abs(), "{env} {kind} objective: {t}");
            assert!(t <= r, "the PI term only adds cost");
        }
        assert!(v["steady_state_error"].as_f64().unwrap() < 1e-6, "{env} {kind}");
        assert_eq!(v["converged"], true);
    }
}

#[test]
fn optimal_out_writes_a_trajectory_that_simulate_replays() {
    let dir = scratch("roundtrip");
    let out = dir.join("run");
    let v = json_of(&run(&["optimal", "--env", "acc", "--reward", "abs", "--json", "--out", out.to_str().unwrap()]));
    let csv = std::fs::read_to_string(out.join("trajectory.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], "t,e,e_v,a_r,action,rate,base_cost");
    assert_eq!(lines.len(), 1 + 601, "header + t = 0..=600");
    assert!(lines[1].starts_with("0,5.0,5.0,0.0,"), "{}", lines[1]);
    assert!(lines[600].starts_with("599,"));
    assert!(lines[601].starts_with("600,") && lines[601].ends_with(",,,"), "{}", lines[601]);
    let cost_sum: f64 = lines[1..601].iter().map(|l| l.rsplit(',').next().unwrap().parse::<f64>().unwrap()).sum();
    assert!((-cost_sum - v["episodic_reward"].as_f64().unwrap()).abs() < 1e-9);

    // The resolved configuration is recorded and loads back as a config file.
    let cfg = out.join("config.toml");
    let again =
        json_of(&run(&["optimal", "--env", "acc", "--reward", "abs", "--json", "--config", cfg.to_str().unwrap()]));
    assert_eq!(again["episodic_reward"], v["episodic_reward"]);

    let actions = out.join("actions.csv");
    let s = json_of(&run(&[
        "simulate",
        "--env",
        "acc",
        "--reward",
        "abs",
        "--actions",
        actions.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(s["episodic_reward"], v["episodic_reward"], "the replay reproduces the optimum exactly");
    assert_eq!(s["steady_state_error"], v["steady_state_error"]);
    assert!(s.get("training_return").is_some());
    // The PI variants score the same actions with C_qua and their own training return.
    let p = json_of(&run(&[
        "simulate",
        "--env",
        "acc",
        "--reward",
        "pi2",
        "--actions",
        actions.to_str().unwrap(),
        "--json",
    ]));
    assert!(p["training_return"].as_f64().unwrap() < p["episodic_reward"].as_f64().unwrap());

    let sim_out = dir.join("sim");
    let o = run(&[
        "simulate",
        "--env",
        "acc",
        "--reward",
        "qua",
        "--actions",
        actions.to_str().unwrap(),
        "--out",
        sim_out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(sim_out.join("trajectory.csv")).unwrap().lines().count(), 602);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn help_explains_every_flag() {
    for (cmd, flags) in [
        ("optimal", &["--env", "--reward", "--config", "--json", "--out"][..]),
        ("simulate", &["--env", "--reward", "--config", "--actions", "--json", "--out"][..]),
    ] {
        // The short help puts each flag and its explanation on one line.
        let o = run(&[cmd, "-h"]);
        assert!(o.status.success());
        let text = stdout(&o);
        for f in flags {
            let line = text
                .lines()
                .find(|l| l.trim_start().starts_with(f))
                .unwrap_or_else(|| panic!("{cmd} -h lacks {f}:\n{text}"));
            let words: Vec<&str> =
                line.split_whitespace().filter(|w| !w.starts_with('<') && !w.starts_with("--")).collect();
            assert!(words.len() >= 2, "{cmd} -h: {f} has no explanation:\n{text}");
        }
    }
    let text = stdout(&run(&["simulate", "--help"]));
    assert!(text.contains("No header") && text.contains("radians"), "{text}");
}

/// Write the ACC default with `from` replaced by `to` (which must occur) and return the path.
fn acc_config_with(dir: &Path, name: &str, from: &str, to: &str) -> PathBuf {
    assert!(ACC.contains(from), "fixture: `{from}` not in configs/acc.toml");
    let path = dir.join(name);
    std::fs::write(&path, ACC.replacen(from, to, 1)).unwrap();
    path
}

#[test]
fn bad_config_files_name_the_file_and_the_key() {
    let dir = scratch("configs");
    let cases: [(&str, &str, &str, &[&str]); 9] = [
        ("unknown.toml", "dt_s = 0.1", "dt_s = 0.1\nbogus = 3", &["model.bogus", "unknown field"]),
        ("missing.toml", "dt_s = 0.1", "", &["model", "missing field `dt_s`"]),
        ("type.toml", "dt_s = 0.1", "dt_s = \"fast\"", &["model.dt_s", "invalid type"]),
        ("negative_dt.toml", "dt_s = 0.1", "dt_s = -0.1", &["model.dt_s", "must be > 0"]),
        ("zero_horizon.toml", "horizon = 600", "horizon = 0", &["model.horizon", "must be >= 1"]),
        ("bounds.toml", "u_min = -3.0", "u_min = 2.5", &["model.u_min", "must be < model.u_max"]),
        ("equal_bounds.toml", "u_min = -3.0", "u_min = 2.0", &["model.u_min", "must be < model.u_max"]),
        ("nan.toml", "dt_s = 0.1", "dt_s = nan", &["model.dt_s", "finite"]),
        ("inf.toml", "err_nmax = 15.0", "err_nmax = inf", &["cost.err_nmax", "finite"]),
    ];
    for (name, from, to, needles) in cases {
        let path = acc_config_with(&dir, name, from, to);
        let p = path.to_str().unwrap();
        let mut all = vec![name];
        all.extend_from_slice(needles);
        refused(&["optimal", "--env", "acc", "--reward", "qua", "--config", p], &all);
        // The same loader guards `simulate`, before the actions file is even read.
        refused(&["simulate", "--env", "acc", "--reward", "qua", "--config", p, "--actions", "/nonexistent.csv"], &all);
    }
    refused(
        &["optimal", "--env", "acc", "--reward", "qua", "--config", dir.join("absent.toml").to_str().unwrap()],
        &["absent.toml"],
    );
    let lane = include_str!("../../../configs/lane.toml");
    let path = dir.join("lane.toml");
    std::fs::write(&path, lane).unwrap();
    refused(
        &["optimal", "--env", "acc", "--reward", "qua", "--config", path.to_str().unwrap()],
        &["lane.toml", "`env`"],
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_action_files_name_the_file_and_the_line() {
    let dir = scratch("actions");
    let write = |name: &str, lines: &[String], tail: &str| -> String {
        let path = dir.join(name);
        std::fs::write(&path, lines.join("\n") + tail).unwrap();
        path.to_str().unwrap().to_string()
    };
    let zeros = |n: usize| vec!["0".to_string(); n];
    let sim = |file: &str, needles: &[&str]| {
        let mut all = vec![file];
        all.extend_from_slice(needles);
        refused(&["simulate", "--env", "acc", "--reward", "qua", "--actions", file], &all);
    };
    sim(&write("short.csv", &zeros(2), "\n"), &["line 3", "expected exactly 600 actions", "got 2"]);
    sim(&write("long.csv", &zeros(601), "\n"), &["line 601", "expected exactly 600 actions", "got 601"]);
    let mut nn = zeros(600);
    nn[9] = "abc".into();
    sim(&write("not_a_number.csv", &nn, "\n"), &["line 10", "`abc` is not a number"]);
    let mut nan = zeros(600);
    nan[41] = "NaN".into();
    sim(&write("nan.csv", &nan, ""), &["line 42", "not a finite number"]);
    let mut oob = zeros(600);
    oob[19] = "2.5".into();
    sim(&write("out_of_bounds.csv", &oob, "\n"), &["line 20", "2.5 is outside the action bounds [-3, 2]"]);
    let mut header = zeros(600);
    header.insert(0, "u".into());
    sim(&write("header.csv", &header, "\n"), &["line 1", "`u` is not a number"]);
    let mut blank = zeros(600);
    blank[5] = String::new();
    sim(&write("blank.csv", &blank, "\n"), &["line 6", "blank line"]);
    // Trailing blank lines, CRLF line ends and surrounding spaces are accepted.
    let ok = write("ok.csv", &zeros(600).iter().map(|z| format!(" {z}\r")).collect::<Vec<_>>(), "\n\n\n");
    let o = run(&["simulate", "--env", "acc", "--reward", "qua", "--actions", &ok]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lane = write("lane_oob.csv", &vec!["0.1".to_string(); 150], "\n");
    refused(
        &["simulate", "--env", "lane", "--reward", "abs", "--actions", &lane],
        &["lane_oob.csv", "line 1", "outside the action bounds"],
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Budgets are environment steps: `--env-steps` replaced `--episodes` on train, sweep and
/// reproduce, `--help` says so, and the old flag is refused rather than silently reinterpreted.
#[test]
fn budgets_are_environment_steps_and_episodes_is_gone() {
    for cmd in ["train", "sweep", "reproduce"] {
        let help = stdout(&run(&[cmd, "--help"]));
        assert!(help.contains("--env-steps <N>") && help.contains("former --episodes"), "{cmd} --help:\n{help}");
    }
    refused(&["train", "--env", "acc", "--reward", "qua", "--episodes", "3", "--out", "/nonexistent"], &["--episodes"]);
    // `verify --defaults` trains full runs, so it is in-process only.
    refused(&["verify", "--defaults", "--way", "workers"], &["--defaults", "in-process only"]);
}
