//! `pireward train` end to end: a run split by a checkpoint (or by Ctrl-C) and resumed equals
//! the uninterrupted run bit for bit (summary digests, checkpoint bytes, curve and trajectory
//! files), and damaged checkpoints, changed configurations and reused run directories are
//! refused with their messages.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::{refused, run, scratch, stderr, BIN};

/// The flags of a small, fast training run into `out`.
/// `env_steps` is the budget in environment steps; one evaluation and checkpoint every 300.
fn train_args(out: &Path, env_steps: u64, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = [
        "train",
        "--env",
        "acc",
        "--reward",
        "pi2",
        "--seed",
        "7",
        "--set",
        "ddpg.hidden=[8, 8]",
        "--set",
        "ddpg.batch_size=16",
        "--set",
        "ddpg.warmup_steps=100",
        "--set",
        "train.eval_every_steps=300",
        "--set",
        "train.checkpoint_every_steps=300",
        // Constant rates and a constant ω4: only then may --resume extend the budget (schedules
        // and the PI-weight ramp span it).
        "--set",
        "ddpg.lr_final_fraction=1.0",
        "--set",
        "ddpg.noise_final_fraction=1.0",
        "--set",
        "pi.omega4_ramp_fraction=0",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.extend(["--env-steps".to_string(), env_steps.to_string(), "--out".to_string(), out.display().to_string()]);
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

fn train_ok(out: &Path, env_steps: u64, extra: &[&str]) {
    let o = run(&train_args(out, env_steps, extra));
    assert!(o.status.success(), "train {env_steps} {extra:?} failed: {}", stderr(&o));
}

fn summary(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    // The only fields that depend on the clock.
    let m = v.as_object_mut().unwrap();
    assert!(m.remove("wall_seconds").is_some() && m.remove("updates_per_second").is_some());
    v
}

/// Everything deterministic a run directory holds must be equal, byte for byte.
fn assert_same_run(a: &Path, b: &Path) {
    let (sa, sb) = (summary(a), summary(b));
    assert_eq!(sa["params_digest"], sb["params_digest"]);
    assert_eq!(sa["curve_digest"], sb["curve_digest"]);
    assert_eq!(sa, sb, "summary.json (without the wall-clock fields)");
    assert!(sa["updates"].as_u64().unwrap() > 100, "the run must train: {sa}");
    for f in ["checkpoint.bin", "curve.csv", "trajectory.csv", "trajectory_best.csv", "config.toml"] {
        let (x, y) = (std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap());
        assert!(x == y, "{f} differs between {} and {}", a.display(), b.display());
    }
}

#[test]
fn resumed_run_equals_the_uninterrupted_run() {
    let root = scratch("resume");
    let (whole, split) = (root.join("whole"), root.join("split"));
    train_ok(&whole, 1800, &[]);
    train_ok(&split, 900, &[]);
    let half = summary(&split);
    assert_eq!((half["env_steps_budget"].as_u64(), half["env_steps"].as_u64()), (Some(900), Some(900)));
    assert!(half["episodes"].as_u64().unwrap() >= 1, "episodes are counted: {half}");
    assert_ne!(half["params_digest"], summary(&whole)["params_digest"]);
    train_ok(&split, 1800, &["--resume"]);
    assert_same_run(&whole, &split);
    assert_eq!(summary(&whole)["env_steps_budget"], 1800);
    let curve = std::fs::read_to_string(whole.join("curve.csv")).unwrap();
    assert_eq!(curve.lines().count(), 1 + 6, "a header and one row per 300 steps:\n{curve}");
}

/// How a test stops a run.
struct Stop {
    signal: libc::c_int,
    name: &'static str,
    code: i32,
    /// Extra train flags (the same for every run compared).
    extra: &'static [&'static str],
    /// Signal every process of the run (the learner and its workers, which have their own
    /// process group), as a cluster's scheduler does, instead of the learner alone.
    all_processes: bool,
}

/// Stop a long run with a signal once it has checkpointed: it must finish the round, write a
/// checkpoint, exit with the signal's code, and `--resume` must end bit-identical to an
/// uninterrupted run.
fn stopped_by_signal_checkpoints_and_resumes_bit_identically(stop: Stop) {
    let Stop { signal, name, code, extra, all_processes } = stop;
    let root = scratch(&format!("{name}-{}", extra.len()));
    let (interrupted, whole) = (root.join("interrupted"), root.join("whole"));
    let mut child = Command::new(BIN)
        .args(train_args(&interrupted, 1_000_000, extra))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the first checkpoint (after 300 steps): the handler is installed and training runs.
    let started = Instant::now();
    while !interrupted.join("checkpoint.bin").exists() {
        assert!(started.elapsed() < Duration::from_secs(60), "no checkpoint after a minute");
        assert!(child.try_wait().unwrap().is_none(), "train ended before it was interrupted");
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut targets = vec![child.id()];
    if all_processes {
        let workers = children_of(child.id());
        assert_eq!(workers.len(), 2, "the learner's worker processes: {workers:?}");
        targets.extend(workers);
    }
    for pid in targets {
        // SAFETY: kill(2) on the pid of a child we spawned (or of its child) that is running.
        assert_eq!(unsafe { libc::kill(pid as libc::pid_t, signal) }, 0, "kill {pid}");
    }
    let o = child.wait_with_output().unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(code), "stderr: {err}");
    assert!(err.contains("interrupted after round") && err.contains("continue with --resume"), "{err}");
    assert!(err.contains(&format!("by {name}")), "the message names the signal: {err}");
    // "interrupted after round R (S environment steps, E episodes)": resume to S + 900 and
    // compare with a run of S + 900.
    let steps: u64 = err
        .split("interrupted after round ")
        .nth(1)
        .and_then(|s| s.split(" environment steps").next())
        .and_then(|s| s.split('(').nth(1))
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no step count in: {err}"));
    assert!((300..1_000_000).contains(&steps));
    assert!(interrupted.join("checkpoint.bin").exists());
    assert!(!interrupted.join("summary.json").exists(), "an interrupted run writes no summary");
    let total = steps + 900;
    train_ok(&interrupted, total, &[extra, &["--resume"]].concat());
    train_ok(&whole, total, extra);
    assert_same_run(&whole, &interrupted);
}

#[test]
fn ctrl_c_checkpoints_exits_130_and_resume_is_bit_identical() {
    let stop = Stop { signal: libc::SIGINT, name: "SIGINT", code: 130, extra: &[], all_processes: false };
    stopped_by_signal_checkpoints_and_resumes_bit_identically(stop);
}

#[test]
fn sigterm_checkpoints_exits_143_and_resume_is_bit_identical() {
    let stop = Stop { signal: libc::SIGTERM, name: "SIGTERM", code: 143, extra: &[], all_processes: false };
    stopped_by_signal_checkpoints_and_resumes_bit_identically(stop);
}

/// The child processes of `pid` (Linux: /proc).
fn children_of(pid: u32) -> Vec<u32> {
    let path = format!("/proc/{pid}/task/{pid}/children");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    text.split_whitespace().map(|p| p.parse().unwrap()).collect()
}

/// A cluster stops a job by sending SIGTERM to all of its processes: the workers note it and keep
/// stepping until the learner has finished its round and checkpointed. (The signal lands wherever
/// the run is; this checks the whole path, it does not force it into the middle of a round.)
#[test]
fn sigterm_to_learner_and_workers_checkpoints_exits_143_and_resume_is_bit_identical() {
    let extra = &["--envs", "2", "--workers", "2"];
    let stop = Stop { signal: libc::SIGTERM, name: "SIGTERM", code: 143, extra, all_processes: true };
    stopped_by_signal_checkpoints_and_resumes_bit_identically(stop);
}

/// A change applied to a checkpoint's bytes.
type Damage = Box<dyn FnOnce(&mut Vec<u8>)>;

/// A copy of run directory `src` at `dst` whose checkpoint is `damage(bytes)`.
fn damaged_copy(src: &Path, dst: &Path, damage: impl FnOnce(&mut Vec<u8>)) {
    std::fs::create_dir_all(dst).unwrap();
    std::fs::copy(src.join("config.toml"), dst.join("config.toml")).unwrap();
    let mut bytes = std::fs::read(src.join("checkpoint.bin")).unwrap();
    damage(&mut bytes);
    std::fs::write(dst.join("checkpoint.bin"), bytes).unwrap();
}

#[test]
fn damaged_checkpoints_are_refused() {
    let root = scratch("damaged");
    let good = root.join("good");
    train_ok(&good, 600, &[]);
    let len = std::fs::read(good.join("checkpoint.bin")).unwrap().len();
    assert!(len > 84 + 100);
    let cases: Vec<(&str, Damage, Vec<String>)> = vec![
        (
            "short",
            Box::new(|b: &mut Vec<u8>| b.truncate(50)),
            vec!["truncated (50 bytes, the header alone is 84)".into()],
        ),
        (
            "truncated",
            Box::new(|b: &mut Vec<u8>| b.truncate(b.len() - 17)),
            vec![format!("truncated or padded (payload is {} bytes, the header says {})", len - 84 - 17, len - 84)],
        ),
        ("flipped", Box::new(|b: &mut Vec<u8>| b[84 + 40] ^= 0x10), vec!["checksum mismatch".into()]),
        ("magic", Box::new(|b: &mut Vec<u8>| b[0..8].copy_from_slice(b"NOTACKPT")), vec!["wrong magic number".into()]),
        (
            "version",
            Box::new(|b: &mut Vec<u8>| b[8..12].copy_from_slice(&4u32.to_le_bytes())),
            vec!["format version 4, this build reads version 3".into()],
        ),
        ("hash", Box::new(|b: &mut Vec<u8>| b[20] ^= 1), vec!["written with a different configuration".into()]),
    ];
    for (name, damage, needles) in cases {
        let dir = root.join(name);
        damaged_copy(&good, &dir, damage);
        let needles: Vec<&str> = needles.iter().map(String::as_str).chain(["checkpoint", "checkpoint.bin"]).collect();
        refused(&train_args(&dir, 900, &["--resume"]), &needles);
        // The refused checkpoint is left as it was.
        assert!(dir.join("checkpoint.bin").exists());
    }
    // The undamaged original still resumes.
    train_ok(&good, 900, &["--resume"]);
}

#[test]
fn changed_config_reused_directory_and_missing_checkpoint_are_refused() {
    let root = scratch("refusals");
    let run_dir = root.join("run");
    train_ok(&run_dir, 300, &[]);
    let before = std::fs::read(run_dir.join("checkpoint.bin")).unwrap();
    refused(
        &train_args(&run_dir, 600, &["--resume", "--set", "ddpg.actor_lr=5e-4"]),
        &["written with a different configuration", "only train.env_steps (--env-steps) may change on --resume"],
    );
    let mut other_seed = train_args(&run_dir, 600, &["--resume"]);
    let i = other_seed.iter().position(|a| a == "--seed").unwrap();
    other_seed[i + 1] = "8".into();
    refused(&other_seed, &["written with a different configuration"]);
    refused(&train_args(&run_dir, 600, &[]), &["already holds a run; pass --resume"]);
    // With a schedule on, the budget is part of the run: extending it is refused.
    let sched = root.join("scheduled");
    train_ok(&sched, 600, &["--set", "ddpg.lr_final_fraction=0.5"]);
    refused(
        &train_args(&sched, 1200, &["--resume", "--set", "ddpg.lr_final_fraction=0.5"]),
        &["written with a different configuration", "no learning-rate or noise schedule"],
    );
    assert_eq!(std::fs::read(run_dir.join("checkpoint.bin")).unwrap(), before, "refusals leave the run alone");
    let empty = root.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    refused(&train_args(&empty, 600, &["--resume"]), &["holds no checkpoint.bin to resume from"]);
}

/// `pireward eval --run DIR FLAGS...`.
fn eval_run(dir: &Path, flags: &[&str]) -> std::process::Output {
    let mut a = vec!["eval".to_string(), "--run".to_string(), dir.display().to_string()];
    a.extend(flags.iter().map(|f| f.to_string()));
    run(&a)
}

/// `pireward eval` re-runs the evaluations of a run's checkpoint: the final and the best policy
/// give the summary's metrics bit for bit, and `--target` evaluates the Polyak-averaged target
/// actor, a different policy.
#[test]
fn eval_reproduces_the_summary_and_evaluates_the_target_actor() {
    let dir = scratch("eval").join("run");
    train_ok(&dir, 900, &[]);
    let s = summary(&dir);
    let eval = |flag: Option<&str>| -> serde_json::Value {
        let o = eval_run(&dir, &[&["--json"][..], flag.as_slice()].concat());
        assert!(o.status.success(), "eval {flag:?}: {}", stderr(&o));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let (fin, best, target) = (eval(None), eval(Some("--best")), eval(Some("--target")));
    assert_eq!(
        (fin["policy"].as_str(), best["policy"].as_str(), target["policy"].as_str()),
        (Some("final"), Some("best"), Some("target"))
    );
    for key in ["episodic_reward", "steady_state_error", "rate_rms"] {
        assert_eq!(fin[key], s[key], "final {key}");
        assert_eq!(best[key], s["best"][key], "best {key}");
    }
    assert_ne!(target["episodic_reward"], fin["episodic_reward"], "the target actor is another policy");
    let o = eval_run(&dir, &["--best", "--target"]);
    assert_eq!(o.status.code(), Some(2), "--best and --target together are refused: {}", stderr(&o));
}

/// With `train.actor_average_rate` on, a run keeps the actor's average in its checkpoints
/// (a stopped and resumed run equals the uninterrupted one, average included), reports it in
/// summary.json and trajectory_average.csv, and `eval --average` reproduces it; without it,
/// `eval --average` says which key is off.
#[test]
fn the_actor_average_survives_a_resume_and_eval_reproduces_it() {
    let root = scratch("average");
    let (whole, split) = (root.join("whole"), root.join("split"));
    let on = ["--set", "train.actor_average_rate=0.01"];
    train_ok(&whole, 1800, &on);
    train_ok(&split, 900, &on);
    train_ok(&split, 1800, &[&["--resume"][..], &on[..]].concat());
    assert_same_run(&whole, &split);
    let s = summary(&whole);
    assert!(s["average"]["episodic_reward"].is_number(), "summary.json has the average: {s}");
    assert_ne!(s["average"], s["best"]);
    let (a, b) = (
        std::fs::read(whole.join("trajectory_average.csv")).unwrap(),
        std::fs::read(split.join("trajectory_average.csv")).unwrap(),
    );
    assert!(a == b && !a.is_empty());
    let o = eval_run(&whole, &["--average", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((e["policy"].as_str(), &e["episodic_reward"]), (Some("average"), &s["average"]["episodic_reward"]));

    let plain = root.join("plain");
    train_ok(&plain, 900, &[]);
    assert!(summary(&plain).get("average").is_none(), "off: no average in summary.json");
    assert!(!plain.join("trajectory_average.csv").exists());
    let o = eval_run(&plain, &["--average"]);
    assert!(!o.status.success() && stderr(&o).contains("train.actor_average_rate is 0"), "{}", stderr(&o));
}
