//! Multi-process training end to end (`pireward train --workers N`, harness/src/mp.rs): every
//! worker count gives the in-process run's files bit for bit; a killed or hung worker is named
//! with its round, the last complete round is checkpointed and `--resume` finishes bit-identical;
//! workers leave on their own when the learner dies; concurrent runs stay apart; a worker with a
//! different config hash or binary version is refused at the handshake.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_pireward");

/// A small, fast configuration with learning in it: short warm-up, small networks, frequent
/// evaluations and checkpoints.
const SMALL: &[&str] = &[
    "--set",
    "ddpg.warmup_steps=200",
    "--set",
    "ddpg.batch_size=32",
    "--set",
    "ddpg.hidden=[16,16]",
    "--set",
    "train.eval_every_steps=600",
    "--set",
    "train.checkpoint_every_steps=600",
];

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pireward-mp-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn train_args(env: &str, reward: &str, seed: u64, env_steps: u64, workers: usize, out: &Path) -> Vec<String> {
    let mut a: Vec<String> = ["train", "--env", env, "--reward", reward, "--envs", "4"].map(String::from).to_vec();
    a.extend(SMALL.iter().map(|s| s.to_string()));
    a.extend([
        "--seed".into(),
        seed.to_string(),
        "--env-steps".into(),
        env_steps.to_string(),
        "--workers".into(),
        workers.to_string(),
        "--out".into(),
        out.display().to_string(),
    ]);
    a
}

fn run(args: &[String], extra: &[&str], test_env: Option<&str>) -> Output {
    let mut c = Command::new(BIN);
    c.args(args).args(extra);
    if let Some(v) = test_env {
        c.env("PIREWARD_MP_TEST_ARGS", v);
    }
    c.output().expect("pireward runs")
}

fn ok(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "failed: {err}");
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn digests(stdout: &str) -> (String, String) {
    let get = |key: &str| {
        stdout
            .lines()
            .find_map(|l| l.strip_prefix(key).map(|v| v.trim().to_owned()))
            .unwrap_or_else(|| panic!("no {key} in {stdout}"))
    };
    (get("params_digest"), get("curve_digest"))
}

/// Every file of run directory `b` equals `a`'s; in summary.json only the two timing fields may
/// differ.
fn assert_same_run(a: &Path, b: &Path) {
    let mut names: Vec<String> =
        std::fs::read_dir(a).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    let mut names_b: Vec<String> =
        std::fs::read_dir(b).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    names_b.sort();
    assert_eq!(names, names_b, "{} vs {}", a.display(), b.display());
    assert!(names.contains(&"checkpoint.bin".to_string()) && names.contains(&"curve.csv".to_string()));
    for n in &names {
        let (x, y) = (std::fs::read(a.join(n)).unwrap(), std::fs::read(b.join(n)).unwrap());
        if n == "summary.json" {
            let mut x: serde_json::Value = serde_json::from_slice(&x).unwrap();
            let mut y: serde_json::Value = serde_json::from_slice(&y).unwrap();
            for v in [&mut x, &mut y] {
                let o = v.as_object_mut().unwrap();
                assert!(o.remove("wall_seconds").is_some() && o.remove("updates_per_second").is_some());
            }
            assert_eq!(x, y, "{} vs {}: summary.json", a.display(), b.display());
        } else {
            assert!(x == y, "{} vs {}: {n} differs", a.display(), b.display());
        }
    }
}

#[test]
fn every_worker_count_gives_the_in_process_files() {
    let dir = scratch("counts");
    for (env, reward, spr) in [("acc", "pi1", 1), ("lane", "qua", 3)] {
        let mut reference: Option<(PathBuf, (String, String))> = None;
        for workers in [0, 1, 2, 4] {
            let out = dir.join(format!("{env}-w{workers}"));
            let spr_set = format!("train.steps_per_round={spr}");
            let o = run(&train_args(env, reward, 3, 3000, workers, &out), &["--set", &spr_set], None);
            let d = digests(&ok(&o));
            match &reference {
                None => {
                    let s: serde_json::Value =
                        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
                    assert!(s["updates"].as_u64().unwrap() > 0, "the reference run must learn: {s}");
                    reference = Some((out, d));
                }
                Some((ref_dir, ref_d)) => {
                    assert_eq!(&d, ref_d, "{env} --workers {workers}");
                    assert_same_run(ref_dir, &out);
                }
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Spawns `pireward` with piped stderr; returns the child and a reader of its stderr lines.
fn spawn(args: &[String], test_env: Option<&str>) -> (Child, BufReader<std::process::ChildStderr>) {
    let mut c = Command::new(BIN);
    c.args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    if let Some(v) = test_env {
        c.env("PIREWARD_MP_TEST_ARGS", v);
    }
    let mut child = c.spawn().expect("spawn pireward");
    let err = BufReader::new(child.stderr.take().unwrap());
    (child, err)
}

/// Reads stderr lines until one contains `needle`; returns everything read so far.
fn read_until(err: &mut BufReader<std::process::ChildStderr>, needle: &str) -> String {
    let mut all = String::new();
    let mut line = String::new();
    loop {
        line.clear();
        assert!(err.read_line(&mut line).unwrap() > 0, "stderr ended before {needle:?}:\n{all}");
        all.push_str(&line);
        if line.contains(needle) {
            return all;
        }
    }
}

fn wait_within(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let t = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        if t.elapsed() > limit {
            let _ = child.kill();
            panic!("still running after {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// A process that is gone or a zombie nobody reaped yet.
fn process_gone(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(s) => s.rsplit_once(") ").is_some_and(|(_, rest)| rest.starts_with('Z')),
    }
}

fn worker_pids(stderr_text: &str) -> Vec<u32> {
    stderr_text
        .lines()
        .filter_map(|l| l.split_once("(pid ").and_then(|(_, r)| r.split_once(')')).and_then(|(p, _)| p.parse().ok()))
        .collect()
}

/// A worker fault: the learner must fail within 2 s of it, name the worker and the round, write
/// the checkpoint of the last complete round; `--resume` then ends bit-identical to `reference`.
fn fault_then_resume(name: &str, fault: &str, worker: usize, round: u64, needle: &str) {
    let dir = scratch(name);
    let reference = dir.join("reference");
    let ref_d = digests(&ok(&run(&train_args("acc", "pi1", 5, 3600, 0, &reference), &[], None)));

    let out = dir.join("faulty");
    let env = format!("{worker}:{fault} {round}");
    let (mut child, mut err) = spawn(&train_args("acc", "pi1", 5, 3600, 2, &out), Some(&env));
    let head = read_until(&mut err, "test fault:");
    let t_fault = Instant::now();
    let pids = worker_pids(&head);
    assert_eq!(pids.len(), 2, "{head}");
    let st = wait_within(&mut child, Duration::from_secs(10));
    let took = t_fault.elapsed();
    let mut rest = String::new();
    err.read_to_string(&mut rest).unwrap();
    assert!(!st.success(), "the learner must fail: {rest}");
    assert!(took < Duration::from_secs(2) + Duration::from_millis(700), "learner took {took:?} after the fault");
    let w = format!("worker{} {worker}", if needle.contains("hung") { "(s)" } else { "" });
    for n in [w.as_str(), &format!("round {round}"), needle, "checkpoint of the last complete round", "--resume"] {
        assert!(rest.contains(n), "stderr lacks {n:?}:\n{rest}");
    }
    assert!(rest.contains(&format!("({round} rounds")), "{rest}");
    assert!(out.join("checkpoint.bin").exists());
    // The other worker and the faulty one (if it only hung) are gone too.
    let t = Instant::now();
    while !pids.iter().all(|&p| process_gone(p)) {
        assert!(t.elapsed() < Duration::from_secs(2), "workers {pids:?} outlived the learner");
        std::thread::sleep(Duration::from_millis(10));
    }

    // Resume with another worker count: the result cannot tell.
    let resumed = run(&train_args("acc", "pi1", 5, 3600, 1, &out), &["--resume"], None);
    assert_eq!(digests(&ok(&resumed)), ref_d);
    assert_same_run(&reference, &out);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn killed_worker_is_named_checkpointed_and_resumed_bit_identical() {
    fault_then_resume("kill", "--fault-kill-at-round", 1, 120, "died in round 120");
}

#[test]
fn hung_worker_is_named_checkpointed_and_resumed_bit_identical() {
    fault_then_resume("hang", "--fault-hang-at-round", 0, 90, "alive but hung");
}

#[test]
fn workers_leave_when_the_learner_is_killed_and_its_leftovers_are_cleaned() {
    let dir = scratch("learner-dies");
    let out = dir.join("run");
    let (mut child, mut err) = spawn(&train_args("acc", "pi1", 1, 10_000_000, 2, &out), None);
    let head = read_until(&mut err, "worker 1 (pid");
    let pids = worker_pids(&head);
    let run_id = head.lines().last().unwrap().rsplit(' ').next().unwrap().to_owned();
    // Let it train for a moment, then kill -9 the learner.
    read_until(&mut err, ": step ");
    child.kill().unwrap();
    child.wait().unwrap();
    let t = Instant::now();
    while !pids.iter().all(|&p| process_gone(p)) {
        assert!(t.elapsed() < Duration::from_secs(2), "workers {pids:?} still running 2 s after the learner died");
        std::thread::sleep(Duration::from_millis(10));
    }
    // The next multi-process run cleans the dead run's shared-memory files up at start.
    let next = dir.join("next");
    ok(&run(&train_args("acc", "qua", 1, 600, 1, &next), &[], None));
    let prefix = format!("pw_{run_id}_");
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn two_concurrent_runs_keep_their_own_results() {
    let dir = scratch("concurrent");
    let mut expected = Vec::new();
    for seed in [11u64, 12] {
        expected.push(digests(&ok(&run(
            &train_args("acc", "pi2", seed, 3000, 0, &dir.join(format!("ref{seed}"))),
            &[],
            None,
        ))));
    }
    let children: Vec<Child> = [11u64, 12]
        .iter()
        .map(|&seed| {
            Command::new(BIN)
                .args(train_args("acc", "pi2", seed, 3000, 2, &dir.join(format!("mp{seed}"))))
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for (i, c) in children.into_iter().enumerate() {
        let o = c.wait_with_output().unwrap();
        assert_eq!(digests(&ok(&o)), expected[i], "seed {}", 11 + i);
        let seed = 11 + i;
        assert_same_run(&dir.join(format!("ref{seed}")), &dir.join(format!("mp{seed}")));
    }
    assert_ne!(expected[0], expected[1]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn handshake_refuses_a_foreign_config_hash_or_binary_version() {
    let dir = scratch("handshake");
    for (hook, needles) in [
        ("1:--fake-config-hash 12345", &["config hash 0x0000000000003039", "but the learner has 0x"][..]),
        (
            "0:--fake-version 0.0.0+feedface",
            &["binary version \"0.0.0+feedface\"", "but the learner runs \"0.1.0+"][..],
        ),
    ] {
        let out = dir.join(hook.split(' ').next().unwrap().replace(':', "-"));
        let t = Instant::now();
        let o = run(&train_args("acc", "qua", 0, 1200, 2, &out), &[], Some(hook));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{err}");
        assert!(err.contains("handshake refused"), "{err}");
        for n in needles {
            assert!(err.contains(n), "stderr lacks {n:?}:\n{err}");
        }
        assert!(t.elapsed() < Duration::from_secs(10), "{:?}", t.elapsed());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn more_workers_than_environments_is_refused_before_anything_is_written() {
    let dir = scratch("too-many");
    let out = dir.join("run");
    let o = run(&train_args("acc", "qua", 0, 1200, 5, &out), &[], None);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("--workers 5 exceeds the 4 environment"), "{err}");
    assert!(!out.exists(), "no run directory for a refused command");
    let _ = std::fs::remove_dir_all(&dir);
}
