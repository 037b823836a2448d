//! `pireward sweep`: a tiny grid (2 values × 2 seeds) writes one CSV row per run equal to that
//! run's summary.json, a second call trains nothing, and a bad key or value is refused by name.

use std::path::PathBuf;
use std::process::Command;

use crate::common::{scratch, BIN};

fn sweep(out: &PathBuf, extra: &[&str]) -> (bool, String) {
    let o = Command::new(BIN)
        .args(["sweep", "--env", "acc", "--reward", "qua", "--seeds", "2", "--jobs", "2", "--env-steps", "900"])
        .args(["--set", "ddpg.batch_size=16", "--set", "ddpg.warmup_steps=60"])
        .args(["--set", "train.eval_every_steps=300"])
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .expect("pireward runs");
    (o.status.success(), format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr)))
}

#[test]
fn grid_rows_equal_the_runs_summaries_and_a_second_call_skips() {
    let out = scratch("grid");
    let (ok, text) = sweep(&out, &["--set", "ddpg.actor_lr=1e-4,1e-3"]);
    assert!(ok, "{text}");
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let rows: Vec<Vec<String>> =
        lines.map(|l| l.split(',').map(|c| c.trim_matches('"').to_string()).collect()).collect();
    assert_eq!(rows.len(), 4, "2 values × 2 seeds:\n{csv}");
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no column {name}"));
    let lr_col = col("ddpg.actor_lr");
    for row in &rows {
        let lr = &row[lr_col];
        let seed = &row[col("seed")];
        let dir = std::fs::read_dir(out.join("runs"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| {
                let n = p.file_name().unwrap().to_string_lossy().to_string();
                p.is_dir() && n.contains(&format!("ddpg.actor_lr={lr}")) && n.ends_with(&format!("seed{seed}"))
            })
            .expect("the run directory of the row");
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
        let num = |c: &str| row[col(c)].parse::<f64>().unwrap();
        assert_eq!(num("final_episodic_reward"), s["episodic_reward"].as_f64().unwrap());
        assert_eq!(num("final_steady_state_error"), s["steady_state_error"].as_f64().unwrap());
        assert_eq!(num("final_rate_peak"), s["rate_peak"].as_f64().unwrap());
        assert_eq!(num("best_episodic_reward"), s["best"]["episodic_reward"].as_f64().unwrap());
        assert_eq!(num("best_steady_state_error"), s["best"]["steady_state_error"].as_f64().unwrap());
        assert_eq!((row[col("env_steps")].as_str(), s["env_steps_budget"].as_u64()), ("900", Some(900)));
        assert_eq!(row[col("episodes")], s["episodes"].to_string());
    }
    assert!(std::fs::read_to_string(out.join("sweep.md")).unwrap().contains("ddpg.actor_lr=1e-3"));
    let (ok, text) = sweep(&out, &["--set", "ddpg.actor_lr=1e-4,1e-3"]);
    assert!(ok, "{text}");
    assert!(text.contains("4 runs (4 already complete)"), "the second call trains nothing:\n{text}");
    // --first-seed 1: seeds 1 and 2, so seed 1 is found complete and only seed 2 trains.
    let (ok, text) = sweep(&out, &["--set", "ddpg.actor_lr=1e-4,1e-3", "--first-seed", "1"]);
    assert!(ok, "{text}");
    assert!(text.contains("4 runs (2 already complete)"), "{text}");
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let seed_col = csv.lines().next().unwrap().split(',').position(|h| h == "seed").unwrap();
    let mut seeds: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').nth(seed_col).unwrap()).collect();
    seeds.sort_unstable();
    assert_eq!(seeds, ["1", "1", "2", "2"], "{csv}");
    assert!(std::fs::read_to_string(out.join("sweep.md")).unwrap().contains("seeds 1..3"));
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_bad_key_or_value_is_refused_by_name() {
    let out = scratch("bad");
    let (ok, text) = sweep(&out, &["--set", "ddpg.actor_rate=1e-4,1e-3"]);
    assert!(!ok);
    assert!(text.contains("ddpg.actor_rate") && text.contains("does not exist"), "{text}");
    let (ok, text) = sweep(&out, &["--set", "ddpg.gamma=0.9,1.5"]);
    assert!(!ok);
    assert!(text.contains("ddpg.gamma") && text.contains("[0, 1]"), "{text}");
    assert!(!out.join("runs").exists(), "nothing runs when a value is bad");
}
