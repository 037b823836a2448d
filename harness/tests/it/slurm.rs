//! The cluster backends against a real one-node Slurm (`.ci/slurm-up.sh`): a reduced
//! reproduction and a sweep through `--backend slurm` equal the same ones run locally, run
//! directory for run directory, in their report, CSV and figures; `--detach` then the same
//! command follows the job; a task requeued mid-run (SIGTERM) resumes and ends bit-identical to
//! an uninterrupted run; Ctrl-C while waiting cancels the job; a failing task fails the command
//! with the task's log. Without a controller these print why and pass, unless
//! `PIREWARD_REQUIRE_SLURM=1` (as in `.ci/run`), which makes them fail. The plan file on another
//! engine, `jobs --check`, and the refusals need no Slurm and always run.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use crate::common::{self, ok, run, BIN};
use std::time::{Duration, Instant};

/// Whether a Slurm controller answers; without one, skip (say so) or, when required, fail.
fn slurm_here(test: &str) -> bool {
    if Command::new("sinfo").arg("-h").stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success()) {
        return true;
    }
    let why = "no Slurm controller answers (`sinfo` failed or is not installed); start one with `bash .ci/slurm-up.sh`";
    if std::env::var("PIREWARD_REQUIRE_SLURM").as_deref() == Ok("1") {
        panic!("{test}: PIREWARD_REQUIRE_SLURM=1 but {why}");
    }
    eprintln!("skipped {test}: {why} (PIREWARD_REQUIRE_SLURM=1 makes this a failure)");
    false
}

/// A scratch directory of this module (the test modules share one process).
fn scratch(name: &str) -> PathBuf {
    common::scratch(&format!("slurm-{name}"))
}

/// The reduced reproduction of `tests/reproduce.rs`: 1 seed, 450 environment steps, both models.
const REDUCED: [&str; 15] = [
    "reproduce",
    "--seeds",
    "1",
    "--env-steps",
    "450",
    "--env",
    "all",
    "--jobs",
    "2",
    "--set",
    "train.eval_every_steps=150",
    "--set",
    "ddpg.warmup_steps=20",
    "--set",
    "ddpg.batch_size=16",
];

fn reduced(out: &Path, extra: &[&str]) -> Output {
    let mut a: Vec<&str> = REDUCED.to_vec();
    a.extend(["--out", out.to_str().unwrap()]);
    a.extend(extra);
    run(&a)
}

/// The environment steps of `episodes` full episodes of `env` (ACC 600 steps, lane 150).
fn steps_of(env: &str, episodes: u64) -> String {
    (episodes * if env == "acc" { 600 } else { 150 }).to_string()
}

/// A one-seed `reproduce` of one model, `episodes` full episodes' worth of environment steps
/// each, with a small learner, into `out`, then `extra`.
fn one_seed(env: &str, episodes: u64, out: &Path, extra: &[&str]) -> Vec<String> {
    let steps = steps_of(env, episodes);
    let mut a: Vec<String> = ["reproduce", "--env", env, "--seeds", "1", "--jobs", "2", "--env-steps", &steps]
        .into_iter()
        .chain(SMALL)
        .chain(["--out", out.to_str().unwrap()])
        .map(String::from)
        .collect();
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// The learner of `one_seed` and of the runs trained alone to compare with.
const SMALL: [&str; 4] = ["--set", "ddpg.warmup_steps=20", "--set", "ddpg.batch_size=16"];

/// Run and expect a failure whose stderr holds every one of `needles`; stderr.
#[track_caller]
fn fails<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(args: &[S], needles: &[&str]) -> String {
    let o = run(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "{args:?} must fail:\n{err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks `{n}`:\n{err}");
    }
    err
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// `text` without the columns named `drop` (a CSV, or the Markdown tables of report.md) and
/// without the lines of the wall-time section: what must not depend on where the runs ran.
fn without_timing(text: &str, sep: char, drop: &[&str]) -> String {
    let mut out = String::new();
    let mut skip_cols: Vec<usize> = Vec::new();
    let mut in_wall = false;
    for line in text.lines() {
        if line.starts_with("## ") {
            in_wall = line.starts_with("## Wall time");
        }
        if in_wall || line.contains("wall time") || line.contains("Wall time") {
            continue;
        }
        let cells: Vec<&str> = line.split(sep).collect();
        if cells.iter().any(|c| drop.contains(&c.trim())) {
            skip_cols = cells.iter().enumerate().filter(|(_, c)| drop.contains(&c.trim())).map(|(i, _)| i).collect();
        } else if cells.len() <= 1 {
            skip_cols.clear();
        }
        let kept: Vec<&str> =
            cells.iter().enumerate().filter(|(i, _)| !skip_cols.contains(i)).map(|(_, c)| *c).collect();
        out.push_str(&kept.join(&sep.to_string()));
        out.push('\n');
    }
    out
}

/// The run directories under `dir/runs`, sorted.
fn runs(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir.join("runs"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| !n.ends_with(".log"))
        .collect();
    v.sort();
    v
}

#[track_caller]
fn same_run(a: &Path, b: &Path) {
    let (sa, sb) = (json(&a.join("summary.json")), json(&b.join("summary.json")));
    for k in ["params_digest", "curve_digest", "config_hash", "episodes", "updates", "env_steps", "best"] {
        assert_eq!(sa[k], sb[k], "{k}: {} vs {}", a.display(), b.display());
    }
    for f in ["curve.csv", "trajectory.csv", "config.toml"] {
        assert_eq!(std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap(), "{f} of {}", a.display());
    }
}

#[test]
fn a_reproduction_through_slurm_equals_the_local_one() {
    if !slurm_here("a_reproduction_through_slurm_equals_the_local_one") {
        return;
    }
    let root = scratch("equal");
    let (local, cluster) = (root.join("local"), root.join("slurm"));
    // Both at once: the cluster's tasks and the local children share the machine's two cores.
    let l = std::thread::spawn({
        let local = local.clone();
        move || reduced(&local, &[])
    });
    // Submitted and left running; then the same command follows that job instead of
    // submitting another, and writes the results once it has ended.
    let d = ok(&reduced(&cluster, &["--backend", "slurm", "--detach"]));
    assert!(d.contains("submitted Slurm job") && d.contains("detached"), "{d}");
    assert!(!cluster.join("report.md").exists(), "a detached command writes no results");
    // While that job is in the queue, a local run of the same directory is refused.
    let mut local_too: Vec<&str> = REDUCED.to_vec();
    local_too.extend(["--out", cluster.to_str().unwrap()]);
    fails(&local_too, &["being worked on by Slurm job"]);
    let c = ok(&reduced(&cluster, &["--backend", "slurm"]));
    ok(&l.join().unwrap());
    assert!(c.contains("following Slurm job") && !c.contains("submitted Slurm job"), "{c}");
    assert!(cluster.join("slurm/array.sbatch").exists() && cluster.join("jobs.tsv").exists());
    assert_eq!(runs(&local), runs(&cluster));
    assert_eq!(runs(&local).len(), 10); // four variants and IASA, two models
    for r in runs(&local) {
        same_run(&local.join("runs").join(&r), &cluster.join("runs").join(&r));
    }
    let read = |d: &Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    assert_eq!(
        without_timing(&read(&local, "table.csv"), ',', &["wall_seconds"]),
        without_timing(&read(&cluster, "table.csv"), ',', &["wall_seconds"]),
        "table.csv"
    );
    let report = without_timing(&read(&cluster, "report.md"), '|', &["run wall [s]"]);
    assert!(report.contains("Table III") && report.contains("Verdict"), "{report}");
    assert_eq!(without_timing(&read(&local, "report.md"), '|', &["run wall [s]"]), report, "report.md");
    for f in std::fs::read_dir(local.join("figures")).unwrap() {
        let name = f.unwrap().file_name();
        assert_eq!(
            read(&local.join("figures"), name.to_str().unwrap()),
            read(&cluster.join("figures"), name.to_str().unwrap())
        );
    }
    // Any single run of the cluster's result, rerun here, has the same digests.
    let check = ok_stdout(run(&["jobs", "--plan", cluster.to_str().unwrap(), "--check", "6"]));
    assert!(check.contains("lane-pi1-seed0") && check.contains("equal, bit for bit"), "{check}");
    // The same command again submits nothing: every run is complete.
    let again = ok(&reduced(&cluster, &["--backend", "slurm"]));
    assert!(again.contains("skipping 10 complete run(s)") && !again.contains("submitted Slurm job"), "{again}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_sweep_through_slurm_equals_the_local_one() {
    if !slurm_here("a_sweep_through_slurm_equals_the_local_one") {
        return;
    }
    let root = scratch("sweep");
    let sweep = |out: &Path, backend: &str| {
        run(&[
            "sweep",
            "--env",
            "lane",
            "--reward",
            "pi1",
            "--seeds",
            "2",
            "--env-steps",
            "300",
            "--set",
            "ddpg.batch_size=16,32",
            "--jobs",
            "2",
            "--backend",
            backend,
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let (local, cluster) = (root.join("local"), root.join("slurm"));
    let l = std::thread::spawn({
        let local = local.clone();
        move || ok(&sweep(&local, "local"))
    });
    let c = ok(&sweep(&cluster, "slurm"));
    l.join().unwrap();
    assert!(c.contains("submitted Slurm job") && c.contains("4 task(s)"), "{c}");
    assert_eq!(runs(&local), runs(&cluster));
    assert_eq!(runs(&local).len(), 4);
    for r in runs(&local) {
        same_run(&local.join("runs").join(&r), &cluster.join("runs").join(&r));
    }
    let read = |d: &Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    let csv = |d: &Path| without_timing(&read(d, "sweep.csv"), ',', &["wall_seconds"]);
    assert_eq!(csv(&local), csv(&cluster), "sweep.csv");
    assert_eq!(read(&local, "sweep.md"), read(&cluster, "sweep.md"), "sweep.md");
    let _ = std::fs::remove_dir_all(&root);
}

/// Waits up to 120 s for the first checkpoint of `run_dir`, a run of the Slurm sweep `out`; on a
/// timeout the panic shows the tasks' logs, which say why (a failed task never checkpoints).
#[track_caller]
fn wait_for_checkpoint(run_dir: &Path, out: &Path) {
    if poll_until(120, || run_dir.join("checkpoint.bin").exists()) {
        return;
    }
    let mut logs = String::new();
    if let Ok(entries) = std::fs::read_dir(out.join("slurm")) {
        let mut paths: Vec<PathBuf> = entries.flatten().map(|e| e.path()).collect();
        paths.sort();
        for p in paths.iter().filter(|p| p.extension().is_some_and(|e| e == "log")) {
            let text = std::fs::read_to_string(p).unwrap_or_default();
            logs.push_str(&format!("--- {}\n{text}\n", p.display()));
        }
    }
    panic!("timed out after 120 s waiting for the first checkpoint of {}; the tasks' logs:\n{logs}", run_dir.display());
}

/// Polls `f` every 100 ms for up to `secs` seconds; whether it became true.
fn poll_until(secs: u64, mut f: impl FnMut() -> bool) -> bool {
    let until = Instant::now() + Duration::from_secs(secs);
    while !f() {
        if Instant::now() >= until {
            return false;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    true
}

/// Asserts that `f` becomes true within `secs` seconds (polled every 100 ms).
#[track_caller]
fn wait_for(secs: u64, what: &str, f: impl FnMut() -> bool) {
    assert!(poll_until(secs, f), "timed out after {secs} s waiting for {what}");
}

#[test]
fn a_task_stopped_by_sigterm_resumes_bit_identical() {
    if !slurm_here("a_task_stopped_by_sigterm_resumes_bit_identical") {
        return;
    }
    let root = scratch("requeue");
    let out = root.join("sweep");
    let every = ["--set", "train.checkpoint_every_steps=1200"];
    let args = one_seed("acc", 60, &out, &[&every[..], &["--workers", "1", "--backend", "slurm"]].concat());
    let child = Command::new(BIN)
        .args(&args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    // Mid-run: once the first run has written a checkpoint, requeue its task, as a preemption
    // would. Slurm sends SIGTERM to every process of the task (learner and worker); the
    // requeued task must resume from the checkpoint the learner wrote on the way out.
    let run_dir = out.join("runs/acc-qua-seed0");
    wait_for_checkpoint(&run_dir, &out);
    assert!(!run_dir.join("summary.json").exists(), "the run must still be going when it is requeued");
    let claim = json(&out.join("claim.json"));
    let job = claim["job"].as_str().unwrap().to_string();
    let task = format!("{job}_0");
    let st = Command::new("scontrol").args(["requeue", &task]).status().unwrap();
    assert!(st.success(), "scontrol requeue {task}");
    // A requeued job is held for two minutes by default; let it start again at once.
    wait_for(60, "the requeued task to be pending", || {
        let o = Command::new("squeue").args(["-h", "-j", &task, "-o", "%T"]).output().unwrap();
        String::from_utf8_lossy(&o.stdout).contains("PENDING")
    });
    let st = Command::new("scontrol").args(["update", &format!("JobId={task}"), "StartTime=now"]).status().unwrap();
    assert!(st.success(), "scontrol update {task} StartTime=now");

    let o = child.wait_with_output().unwrap();
    let err = ok(&o);
    let log = std::fs::read_to_string(out.join("slurm").join(format!("{job}_0.log"))).unwrap();
    assert!(log.contains("by SIGTERM; checkpoint written"), "the task did not checkpoint on SIGTERM:\n{log}\n{err}");
    assert!(log.contains("restart 1"), "the task did not run again:\n{log}");

    // The same run trained alone, in-process and uninterrupted.
    let alone = root.join("alone");
    let train = ["train", "--env", "acc", "--reward", "qua", "--env-steps", "36000", "--out", alone.to_str().unwrap()];
    ok(&run(&[&train[..], &every, &SMALL].concat()));
    same_run(&run_dir, &alone);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn ctrl_c_while_waiting_cancels_the_job_and_the_same_command_resumes() {
    if !slurm_here("ctrl_c_while_waiting_cancels_the_job_and_the_same_command_resumes") {
        return;
    }
    let out = scratch("cancel");
    let args = one_seed("acc", 30, &out, &["--set", "train.checkpoint_every_steps=1200", "--backend", "slurm"]);
    let child = Command::new(BIN).args(&args).stdin(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let run_dir = out.join("runs/acc-qua-seed0");
    wait_for_checkpoint(&run_dir, &out);
    let job = json(&out.join("claim.json"))["job"].as_str().unwrap().to_string();
    // SAFETY: kill(2) with the pid of our own live child.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(130), "{err}");
    assert!(err.contains(&format!("cancelling Slurm job {job}")) && err.contains("same command"), "{err}");
    let q = Command::new("squeue").args(["-h", "-j", &job]).output().unwrap();
    assert!(String::from_utf8_lossy(&q.stdout).trim().is_empty(), "the job must have left the queue");
    assert!(!out.join("claim.json").exists(), "a cancelled job no longer claims the directory");
    // The same command again: resumes what was stopped (from the checkpoints written on SIGTERM).
    let again = ok(&run(&args));
    assert!(
        again.contains("submitted Slurm job") && again.contains(" resumed") && !again.contains(" 0 resumed"),
        "{again}"
    );
    assert!(out.join("report.md").exists());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_failing_task_fails_the_command_with_its_log() {
    if !slurm_here("a_failing_task_fails_the_command_with_its_log") {
        return;
    }
    let out = scratch("fail");
    // A checkpoint that is not one: the plan resumes the run, and its task fails to load it.
    let bad = out.join("runs/acc-pi1-seed0");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("checkpoint.bin"), b"not a checkpoint").unwrap();
    let needles = ["acc-pi1-seed0 failed as task", "/slurm/", ".log", "last lines"];
    let err = fails(&one_seed("acc", 2, &out, &["--backend", "slurm"]), &needles);
    assert!(err.contains("checkpoint"), "the log's last lines should say why:\n{err}");
    // The other runs completed and are in the results.
    assert!(out.join("runs/acc-qua-seed0/summary.json").exists() && out.join("table.csv").exists());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_job_sbatch_refuses_is_reported_with_its_message() {
    if !slurm_here("a_job_sbatch_refuses_is_reported_with_its_message") {
        return;
    }
    let out = scratch("refused");
    // `--slurm-arg` reaches sbatch as it is, and overrides the script's lines.
    let args = one_seed("lane", 1, &out, &["--backend", "slurm", "--slurm-arg", "--partition=no-such-partition"]);
    fails(&args, &["sbatch refused the job array", "invalid partition"]);
    assert!(!out.join("claim.json").exists(), "a refused job claims nothing");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn without_sbatch_the_command_says_what_to_do() {
    let out = scratch("nosbatch");
    let o = Command::new(BIN)
        .args(one_seed("lane", 1, &out, &["--backend", "slurm"]))
        .env("PATH", "/nonexistent")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("`sbatch` is not on PATH") && err.contains("--backend local"), "{err}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_sweep_directory_claimed_by_a_live_local_run_is_refused() {
    let out = scratch("claimed");
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap().trim().to_string();
    // This test process stands in for a live local `pireward reproduce`.
    let claim = serde_json::json!({"backend": "local", "host": host, "pid": std::process::id()});
    std::fs::write(out.join("claim.json"), claim.to_string()).unwrap();
    for backend in ["slurm", "local"] {
        let pid = format!("pid {}", std::process::id());
        fails(&one_seed("lane", 1, &out, &["--backend", backend]), &[&pid, "claim.json"]);
        assert!(!out.join("runs/lane-qua-seed0").exists(), "{backend}: nothing may start");
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn the_plan_runs_on_another_engine_and_the_results_follow() {
    let out = scratch("plan");
    let d = out.to_str().unwrap();
    // A Slurm flag with another backend is refused before anything starts.
    fails(&one_seed("lane", 2, &out, &["--detach"]), &["--detach applies to --backend slurm only"]);
    assert!(!out.join("runs").exists());
    // Write the plan only: nothing trains.
    let said = ok(&run(&one_seed("lane", 2, &out, &["--backend", "plan"])));
    assert!(said.contains("jobs.tsv") && said.contains("5 of 5"), "{said}");
    assert!(!out.join("runs/lane-qua-seed0/summary.json").exists());
    // `sh` stands in for GNU parallel: one command a line.
    let cmds = ok_stdout(run(&["jobs", "--plan", d]));
    assert_eq!(cmds.lines().count(), 5, "{cmds}"); // four variants and IASA
    assert!(cmds.lines().all(|l| l.contains(" train ") && l.ends_with(" --if-needed")), "{cmds}");
    let st = Command::new("sh").arg("-c").arg(&cmds).stdout(Stdio::null()).stderr(Stdio::null()).status().unwrap();
    assert!(st.success());
    // Line 0 again (a Kubernetes index, say): the run is complete, nothing to do.
    let again = ok_stdout(run(&["jobs", "--plan", d, "--index", "0"]));
    assert!(again.contains("already complete"), "{again}");
    // `--if-needed` clears a directory only if it holds a run (or nothing).
    let foreign = out.join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
    let train = ["train", "--env", "lane", "--reward", "qua", "--env-steps", "150", "--if-needed", "--out"];
    fails(&[&train[..], &[foreign.to_str().unwrap()]].concat(), &["no pireward run"]);
    assert!(foreign.join("notes.txt").exists());
    // A result that is not what its line makes is caught by a rerun.
    let summary = out.join("runs/lane-abs-seed0/summary.json");
    let mut s = json(&summary);
    s["params_digest"] = "0".repeat(64).into();
    std::fs::write(&summary, s.to_string()).unwrap();
    fails(&["jobs", "--plan", d, "--check", "3"], &["the rerun differs", "lane-abs-seed0"]);
    // The same reproduce command now only writes the results.
    let report = ok(&run(&one_seed("lane", 2, &out, &[])));
    assert!(report.contains("skipping 5 complete run(s)"), "{report}");
    assert!(out.join("report.md").exists());
    // And a run made by the plan is the run trained alone.
    let alone = out.join("alone");
    let train = ["train", "--env", "lane", "--reward", "pi2", "--env-steps", "300", "--out", alone.to_str().unwrap()];
    ok(&run(&[&train[..], &SMALL].concat()));
    same_run(&out.join("runs/lane-pi2-seed0"), &alone);
    let _ = std::fs::remove_dir_all(&out);
}

#[track_caller]
fn ok_stdout(o: Output) -> String {
    assert!(o.status.success(), "failed ({}):\n{}", o.status, String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}
