//! Multi-process tests of the shared-memory transport (`harness/src/shm.rs`), driven through the
//! hidden `shm-echo-learner` / `shm-echo-worker` subcommands of the `pireward` binary.

use std::io::{BufRead, BufReader, Read};
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

const EXE: &str = env!("CARGO_BIN_EXE_pireward");

struct Proc {
    child: Child,
    name: String,
}

impl Proc {
    fn spawn(name: &str, args: &[&str]) -> Proc {
        let child = Command::new(EXE)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn pireward");
        Proc { child, name: name.to_owned() }
    }

    /// Waits up to `limit`; panics if the process is still running then.
    fn wait_within(&mut self, limit: Duration) -> (ExitStatus, Duration) {
        let t = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                return (st, t.elapsed());
            }
            if t.elapsed() > limit {
                let _ = self.child.kill();
                panic!("{} still running after {limit:?}", self.name);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn stderr(&mut self) -> String {
        let mut s = String::new();
        self.child.stderr.take().unwrap().read_to_string(&mut s).unwrap();
        s
    }

    fn stdout_lines(&mut self) -> BufReader<ChildStdout> {
        BufReader::new(self.child.stdout.take().unwrap())
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn run_id(name: &str) -> String {
    format!("t{}-{name}", std::process::id())
}

fn learner(run: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["shm-echo-learner", "--run-id", run];
    args.extend_from_slice(extra);
    Proc::spawn("learner", &args)
}

fn worker(run: &str, id: u32, extra: &[&str]) -> Proc {
    let id = id.to_string();
    let mut args = vec!["shm-echo-worker", "--run-id", run, "--worker", &id];
    args.extend_from_slice(extra);
    Proc::spawn(&format!("worker {id}"), &args)
}

/// Reads learner stdout until a line equal to `want` (panics on EOF).
fn read_until(lines: &mut BufReader<ChildStdout>, want: &str) {
    let mut line = String::new();
    loop {
        line.clear();
        assert!(lines.read_line(&mut line).unwrap() > 0, "learner stdout ended before {want:?}");
        if line.trim_end() == want {
            return;
        }
    }
}

/// Files of a run left in /dev/shm, apart from iceoryx2's per-prefix management file.
fn shm_leftovers(run: &str) -> Vec<String> {
    let prefix = format!("pw_{run}_");
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix) && !n.ends_with("global_mgmt"))
        .collect()
}

/// Test hygiene: iceoryx2 keeps one management file per prefix; remove it once a run is over.
struct RunFiles(Vec<String>);

impl Drop for RunFiles {
    fn drop(&mut self) {
        for run in &self.0 {
            let prefix = format!("pw_{run}_");
            for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
                let n = e.file_name().to_string_lossy().into_owned();
                if n.starts_with(&prefix) && n.ends_with("global_mgmt") {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

const LONG: Duration = Duration::from_secs(60);

#[test]
fn two_workers_hundred_rounds_in_worker_order() {
    let run = run_id("a");
    let _files = RunFiles(vec![run.clone()]);
    // Workers first: they wait for the learner to create the services.
    let mut w0 = worker(&run, 0, &[]);
    let mut w1 = worker(&run, 1, &[]);
    let mut l = learner(&run, &["--workers", "2", "--rounds", "100", "--items", "37"]);
    let (st, _) = l.wait_within(LONG);
    let err = l.stderr();
    assert!(st.success(), "learner failed: {err}");
    let mut out = String::new();
    l.child.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    // The learner compares every batch with the expected echo, in worker order.
    let ok = out.lines().filter(|x| x.ends_with(" ok")).count();
    assert_eq!(ok, 100, "{out}");
    assert!(out.contains("done rounds=100"), "{out}");
    for w in [&mut w0, &mut w1] {
        let (st, _) = w.wait_within(Duration::from_secs(5));
        let err = w.stderr();
        assert!(st.success(), "{} failed: {err}", w.name);
    }
    assert!(shm_leftovers(&run).is_empty(), "{:?}", shm_leftovers(&run));
}

#[test]
fn killed_worker_is_reported_with_worker_and_round() {
    let run = run_id("b");
    let _files = RunFiles(vec![run.clone()]);
    let mut l = learner(&run, &["--workers", "2", "--rounds", "1000000", "--round-delay-ms", "2"]);
    let mut w0 = worker(&run, 0, &[]);
    let mut w1 = worker(&run, 1, &[]);
    let mut out = l.stdout_lines();
    read_until(&mut out, "round 20 ok");
    w1.child.kill().unwrap(); // SIGKILL
    let _ = w1.child.wait();
    let (st, took) = l.wait_within(Duration::from_secs(10));
    let err = l.stderr();
    assert!(!st.success());
    eprintln!("learner reported the killed worker after {took:?}: {}", err.trim());
    assert!(took < Duration::from_secs(2), "learner needed {took:?}");
    assert!(err.contains("worker 1") && err.contains("died in round"), "{err}");
    let round: u64 = err
        .split("died in round ")
        .nth(1)
        .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|r| r.parse().ok())
        .unwrap_or_else(|| panic!("no round in {err:?}"));
    assert!(round >= 20, "{err}");
    // The surviving worker is told to stop when the learner drops its link.
    let (_, took) = w0.wait_within(Duration::from_secs(10));
    assert!(took < Duration::from_secs(2), "worker 0 needed {took:?}");
    assert!(shm_leftovers(&run).is_empty(), "{:?}", shm_leftovers(&run));
}

#[test]
fn workers_exit_when_learner_is_killed() {
    let run = run_id("c");
    let _files = RunFiles(vec![run.clone()]);
    let mut l = learner(&run, &["--workers", "2", "--rounds", "1000000", "--round-delay-ms", "2"]);
    let mut ws = [worker(&run, 0, &[]), worker(&run, 1, &[])];
    let mut out = l.stdout_lines();
    read_until(&mut out, "round 10 ok");
    l.child.kill().unwrap(); // SIGKILL
    let _ = l.child.wait();
    for w in ws.iter_mut() {
        let (st, took) = w.wait_within(Duration::from_secs(10));
        let err = w.stderr();
        eprintln!("{} exited {took:?} after the learner was killed: {}", w.name, err.trim());
        assert!(took < Duration::from_secs(2), "{} needed {took:?}: {err}", w.name);
        assert!(!st.success(), "{} exited successfully", w.name);
        assert!(err.contains("learner"), "{err}");
    }
    assert!(shm_leftovers(&run).is_empty(), "{:?}", shm_leftovers(&run));
}

#[test]
fn concurrent_runs_do_not_interfere() {
    let (r1, r2) = (run_id("d1"), run_id("d2"));
    let _files = RunFiles(vec![r1.clone(), r2.clone()]);
    let mut l1 = learner(&r1, &["--workers", "2", "--rounds", "300", "--items", "5", "--params-len", "33"]);
    let mut l2 = learner(&r2, &["--workers", "2", "--rounds", "300", "--items", "9", "--params-len", "70"]);
    let mut ws = [worker(&r1, 0, &[]), worker(&r2, 0, &[]), worker(&r1, 1, &[]), worker(&r2, 1, &[])];
    for l in [&mut l1, &mut l2] {
        let (st, _) = l.wait_within(LONG);
        assert!(st.success(), "learner failed: {}", l.stderr());
    }
    for w in ws.iter_mut() {
        let (st, _) = w.wait_within(Duration::from_secs(5));
        let err = w.stderr();
        assert!(st.success(), "{} failed: {err}", w.name);
    }
}

#[test]
fn config_hash_mismatch_is_refused_naming_both_values() {
    let run = run_id("e");
    let _files = RunFiles(vec![run.clone()]);
    let mut l = learner(&run, &["--workers", "2", "--config-hash", "4660"]);
    let mut w0 = worker(&run, 0, &["--config-hash", "4660"]);
    let mut w1 = worker(&run, 1, &["--config-hash", "48879"]);
    let (st, _) = l.wait_within(LONG);
    let err = l.stderr();
    assert!(!st.success());
    assert!(err.contains("handshake refused"), "{err}");
    assert!(err.contains("worker 1"), "{err}");
    assert!(err.contains("0x000000000000beef"), "{err}"); // worker's 48879
    assert!(err.contains("0x0000000000001234"), "{err}"); // learner's 4660
    assert!(!err.contains("worker 0"), "{err}");
    let (st, _) = w1.wait_within(Duration::from_secs(5));
    let werr = w1.stderr();
    assert!(!st.success());
    assert!(werr.contains("refused"), "{werr}");
    let (st, _) = w0.wait_within(Duration::from_secs(5));
    assert!(!st.success());
}

#[test]
fn binary_version_mismatch_is_refused_naming_both_values() {
    let run = run_id("f");
    let _files = RunFiles(vec![run.clone()]);
    let mut l = learner(&run, &["--workers", "1"]);
    let mut w0 = worker(&run, 0, &["--fake-version", "9.9.9+feedface"]);
    let (st, _) = l.wait_within(LONG);
    let err = l.stderr();
    assert!(!st.success());
    assert!(err.contains("\"9.9.9+feedface\""), "{err}");
    assert!(err.contains(&format!("\"{}+", env!("CARGO_PKG_VERSION"))), "{err}");
    let _ = w0.wait_within(Duration::from_secs(5));
}

#[test]
fn hung_worker_times_out_naming_worker_and_round() {
    let run = run_id("g");
    let _files = RunFiles(vec![run.clone()]);
    let mut l =
        learner(&run, &["--workers", "2", "--rounds", "1000000", "--round-delay-ms", "2", "--timeout-ms", "500"]);
    let _w0 = worker(&run, 0, &[]);
    let mut w1 = worker(&run, 1, &[]);
    let mut out = l.stdout_lines();
    read_until(&mut out, "round 5 ok");
    let pid = w1.child.id().to_string();
    assert!(Command::new("kill").args(["-STOP", &pid]).status().unwrap().success());
    let (st, took) = l.wait_within(Duration::from_secs(10));
    let err = l.stderr();
    let _ = Command::new("kill").args(["-CONT", &pid]).status();
    // Resumed, it either finds the shutdown the learner sent on its way out or (if it was stopped
    // holding params) finds the learner gone when it sends; either way it leaves by itself.
    let (wst, _) = w1.wait_within(Duration::from_secs(5));
    let werr = w1.stderr();
    assert!(wst.success() || werr.contains("learner"), "worker 1: {werr}");
    assert!(!st.success());
    assert!(took < Duration::from_secs(2), "learner needed {took:?}");
    assert!(err.contains("worker(s) 1 sent no batch within 500ms"), "{err}");
    assert!(err.contains("round "), "{err}");
}
