//! Where the runs of `reproduce` and `sweep` run: the choice of backend (`--backend local`,
//! `slurm` or `plan`), the plan file `DIR/jobs.tsv` every backend writes, `DIR/claim.json` that
//! keeps a local run and a cluster job off the same run directories, `pireward jobs`, and the
//! Slurm backend: the job-array script `DIR/slurm/array.sbatch`, `sbatch`, `squeue`, `scancel`
//! and the wait with one progress display. A run directory stays the unit of truth: a task only
//! ever runs its line of the plan, which starts, resumes or skips by what the directory holds
//! (`train --if-needed`), so a requeued or preempted task picks up from its checkpoint. `DIR`
//! must be on a filesystem the compute nodes share with the submitting machine (docs/cluster.md).

use std::fs;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::cli::{BackendArgs, BackendKind, JobsArgs};
use crate::rundir;
use crate::scheduler::{self, shell_quote, Action, Backend, Job, Local, Outcome, Plan, Report};

/// Read a `jobs.tsv`: `(run directory, command)` per line.
pub fn read_plan(path: &Path) -> Result<Vec<(PathBuf, String)>> {
    let text = fs::read_to_string(path).with_context(|| format!("cannot read the plan {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.is_empty())
        .map(|(i, l)| {
            let (dir, cmd) = l.split_once('\t').ok_or_else(|| {
                anyhow!("{} line {}: no tab between run directory and command", path.display(), i + 1)
            })?;
            Ok((PathBuf::from(dir), cmd.to_string()))
        })
        .collect()
}

/// Write `text` to `path` atomically (a task or a second command reading it never sees half a
/// file), creating its directory.
fn write_atomic(path: &Path, text: &str) -> Result<()> {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
    }
    crate::checkpoint::write_atomic(path, text.as_bytes())
}

/// What the user asked of `sbatch`.
#[derive(Clone, Debug, Default)]
pub struct SlurmOptions {
    /// `--partition`, if any (otherwise the cluster's default partition).
    pub partition: Option<String>,
    /// `--time` limit of one task, in any form sbatch accepts (`30`, `1:00:00`, `1-0`).
    pub time: Option<String>,
    /// Further arguments for `sbatch`, passed as they are (they override the script's lines).
    pub extra: Vec<String>,
    /// Tasks running at once (the `%J` of `--array`).
    pub throttle: usize,
    /// CPUs one task needs (`--cpus-per-task`): the learner plus its worker processes.
    pub cpus_per_task: usize,
    /// The job name shown by squeue.
    pub job_name: String,
}

/// Seconds before the time limit at which Slurm sends SIGTERM to the task: `pireward train`
/// then finishes its round and writes its checkpoint (a round takes well under a minute).
pub const TERM_LEAD_S: u32 = 60;

/// The job-array script: task `t` runs line `todo[t]` (0-based) of `plan`, by `exec`, so that
/// the signals Slurm sends to the batch shell (`--signal=B:TERM`, `scancel`) reach `pireward
/// train` itself. Paths are absolute: the task may start in another directory on another node.
pub fn array_script(sweep_dir: &Path, plan: &Path, todo: &[usize], opts: &SlurmOptions) -> Result<String> {
    if todo.is_empty() {
        bail!("no run needs work: nothing to submit");
    }
    let sweep_dir = absolute(sweep_dir)?;
    let plan = absolute(plan)?;
    let logs = sweep_dir.join("slurm");
    let utf8 = |p: &Path| p.to_str().map(str::to_owned).ok_or_else(|| anyhow!("{} is not UTF-8", p.display()));
    let mut s = String::new();
    let mut line = |t: &str| {
        s.push_str(t);
        s.push('\n');
    };
    line("#!/bin/bash");
    line(&format!("# Written by pireward: {} run(s) of {}, one array task each.", todo.len(), utf8(&plan)?));
    line("# Each task runs its line of the plan; the plan's command resumes from the run's checkpoint.");
    line(&format!("#SBATCH --job-name={}", opts.job_name));
    line(&format!("#SBATCH --array=0-{}%{}", todo.len() - 1, opts.throttle.max(1)));
    line("#SBATCH --ntasks=1");
    line(&format!("#SBATCH --cpus-per-task={}", opts.cpus_per_task.max(1)));
    line("#SBATCH --requeue");
    line(&format!("#SBATCH --signal=B:TERM@{TERM_LEAD_S}"));
    line("#SBATCH --open-mode=append");
    line(&format!("#SBATCH --chdir={}", utf8(&sweep_dir)?));
    line(&format!("#SBATCH --output={}/%A_%a.log", utf8(&logs)?));
    if let Some(p) = &opts.partition {
        line(&format!("#SBATCH --partition={p}"));
    }
    if let Some(t) = &opts.time {
        line(&format!("#SBATCH --time={t}"));
    }
    line("set -euo pipefail");
    let todo_words: Vec<String> = todo.iter().map(usize::to_string).collect();
    line(&format!("lines=({})", todo_words.join(" ")));
    line(&format!("plan={}", shell_quote(&utf8(&plan)?)));
    line("n=$(( ${lines[$SLURM_ARRAY_TASK_ID]} + 1 ))");
    line("entry=$(sed -n \"${n}p\" \"$plan\")");
    line("[ -n \"$entry\" ] || { echo \"pireward: line $n of $plan is missing\" >&2; exit 2; }");
    line("echo \"pireward: task $SLURM_ARRAY_TASK_ID of job $SLURM_ARRAY_JOB_ID (line $n of the plan) on $(hostname), restart ${SLURM_RESTART_COUNT:-0}: ${entry%%$'\\t'*}\"");
    line("eval \"exec ${entry#*$'\\t'}\"");
    Ok(s)
}

/// Write the script to `sweep_dir/slurm/array.sbatch`.
pub fn write_array_script(sweep_dir: &Path, plan: &Path, todo: &[usize], opts: &SlurmOptions) -> Result<PathBuf> {
    let path = sweep_dir.join("slurm").join("array.sbatch");
    write_atomic(&path, &array_script(sweep_dir, plan, todo, opts)?)?;
    Ok(path)
}

/// `path` made absolute against the current directory (it need not exist yet).
fn absolute(path: &Path) -> Result<PathBuf> {
    std::path::absolute(path).with_context(|| format!("cannot make {} absolute", path.display()))
}

/// The log Slurm writes for task `task` of array job `job` (the script's `--output`).
pub fn task_log(sweep_dir: &Path, job: &str, task: usize) -> PathBuf {
    sweep_dir.join("slurm").join(format!("{job}_{task}.log"))
}

/// Find a Slurm client program on PATH, or say what to do without it.
fn tool(name: &str) -> Result<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path).map(|d| d.join(name)).find(|p| p.is_file()).ok_or_else(|| {
        anyhow!(
            "`{name}` is not on PATH: --backend slurm needs the Slurm client tools (sbatch, squeue, scancel) \
             on the machine that submits; install them (Debian: apt-get install slurm-client) or use --backend local"
        )
    })
}

/// Run a Slurm client; its stdout on success, an error quoting its stderr otherwise.
fn call(name: &str, args: &[String]) -> Result<String> {
    let exe = tool(name)?;
    let out = Command::new(&exe)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("cannot run {}", exe.display()))?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        bail!("`{name} {}` failed ({}): {}", args.join(" "), out.status, stderr.trim());
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Submit `script` with `sbatch --parsable` plus the user's extra arguments; the job id.
pub fn submit(script: &Path, extra: &[String]) -> Result<String> {
    let mut args = vec!["--parsable".to_string()];
    args.extend(extra.iter().cloned());
    args.push(script.to_str().ok_or_else(|| anyhow!("{} is not UTF-8", script.display()))?.to_string());
    let out = call("sbatch", &args).context("sbatch refused the job array")?;
    parse_job_id(&out).ok_or_else(|| anyhow!("sbatch printed no job id: `{}`", out.trim()))
}

/// `sbatch --parsable` prints `ID` or `ID;CLUSTER`.
fn parse_job_id(out: &str) -> Option<String> {
    let id = out.trim().split(';').next()?.trim();
    (!id.is_empty() && id.bytes().all(|b| b.is_ascii_digit())).then(|| id.to_string())
}

/// The state of one array task as squeue reports it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TaskState {
    Pending,
    Running,
    /// Completing, suspended, requeued and the like: still the scheduler's.
    Other,
}

/// Parse `squeue -h -r -j ID -o '%K %T'`: one `TASK STATE` per line. Pending tasks that squeue
/// still folds into one line (`2-4%2 PENDING`, or `[2-4%2]`) are expanded.
pub fn parse_squeue(text: &str) -> Result<Vec<(usize, TaskState)>> {
    let mut tasks = Vec::new();
    for line in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
        let (ids, state) = line.split_once(' ').ok_or_else(|| anyhow!("unexpected squeue line `{line}`"))?;
        let state = match state.trim() {
            "PENDING" => TaskState::Pending,
            "RUNNING" => TaskState::Running,
            _ => TaskState::Other,
        };
        let ids = ids.trim_start_matches('[').trim_end_matches(']');
        let ids = ids.split('%').next().unwrap_or(ids);
        let bad = || anyhow!("unexpected array task ids `{ids}` in squeue line `{line}`");
        for part in ids.split(',') {
            match part.split_once('-') {
                Some((a, b)) => {
                    let (a, b): (usize, usize) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
                    tasks.extend((a..=b).map(|t| (t, state)));
                }
                None => tasks.push((part.parse().map_err(|_| bad())?, state)),
            }
        }
    }
    Ok(tasks)
}

/// The tasks of array job `job` still known to the scheduler (pending, running, …); empty once
/// the whole job has left the queue (squeue then reports an invalid job id, or nothing).
pub fn queue(job: &str) -> Result<Vec<(usize, TaskState)>> {
    let exe = tool("squeue")?;
    let out = Command::new(&exe)
        .args(["-h", "-r", "-j", job, "-o", "%K %T"])
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("cannot run {}", exe.display()))?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    if !out.status.success() {
        if stderr.contains("Invalid job id") {
            return Ok(Vec::new());
        }
        bail!("`squeue -j {job}` failed ({}): {}", out.status, stderr.trim());
    }
    parse_squeue(&String::from_utf8_lossy(&out.stdout))
}

/// `scancel JOB`: Slurm sends SIGTERM to every task (which checkpoints), SIGKILL after KillWait.
pub fn cancel(job: &str) -> Result<()> {
    call("scancel", &[job.to_string()]).map(drop)
}

// ---------------------------------------------------------------------------------------------
// Claims

/// Who is working on a sweep directory's runs, recorded in `DIR/claim.json` while they run, so
/// that a local run and a cluster job never train the same run directories at once.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "backend", rename_all = "lowercase")]
pub enum Claim {
    /// A `pireward` process on `host` runs the children itself.
    Local { host: String, pid: u32 },
    /// Slurm array job `job` runs them: task `t` makes line `tasks[t]` of `jobs.tsv`, whose
    /// SHA-256 is `plan`.
    Slurm { job: String, tasks: Vec<usize>, plan: String },
}

pub fn claim_path(sweep_dir: &Path) -> PathBuf {
    sweep_dir.join("claim.json")
}

/// The claim recorded in `sweep_dir`, if any (an unreadable one is an error naming the file).
pub fn read_claim(sweep_dir: &Path) -> Result<Option<Claim>> {
    let path = claim_path(sweep_dir);
    match fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .with_context(|| format!("{} is not a pireward claim; remove it if no run is in progress", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
    }
}

pub fn write_claim(sweep_dir: &Path, claim: &Claim) -> Result<()> {
    write_atomic(&claim_path(sweep_dir), &serde_json::to_string_pretty(claim).expect("a claim serialises"))
}

/// Remove the claim if it is still `claim` (another process may have taken over meanwhile).
pub fn release_claim(sweep_dir: &Path, claim: &Claim) {
    if read_claim(sweep_dir).ok().flatten().as_ref() == Some(claim) {
        let _ = fs::remove_file(claim_path(sweep_dir));
    }
}

/// This machine's host name, for a local claim.
pub fn host_name() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "unknown".into())
}

/// Whether the process of a local claim is alive. Only this host's processes can be checked;
/// one on another host counts as alive (the message says how to clear it by hand).
pub fn local_claim_alive(host: &str, pid: u32) -> bool {
    if host != host_name() {
        return true;
    }
    if pid == std::process::id() {
        return false;
    }
    // SAFETY: kill(2) with signal 0 only checks that the process exists.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Refuse to work on `sweep_dir` while a live local process has claimed it; and, unless
/// `slurm_follows` (the Slurm backend follows its own jobs), while a Slurm job of it is queued.
fn check_claim(sweep_dir: &Path, slurm_follows: bool) -> Result<()> {
    let path = claim_path(sweep_dir);
    match read_claim(sweep_dir)? {
        Some(Claim::Local { host, pid }) if local_claim_alive(&host, pid) => bail!(
            "{} is being worked on by pireward pid {pid} on host {host} ({}): wait for it or stop it (Ctrl-C); \
             if that process is gone, remove {}",
            sweep_dir.display(),
            path.display(),
            path.display()
        ),
        Some(Claim::Slurm { job, .. })
            if !slurm_follows
                && !queue(&job)
                    .with_context(|| {
                        format!(
                            "{} names Slurm job {job}, which cannot be checked here; if that job has ended, remove {}",
                            path.display(),
                            path.display()
                        )
                    })?
                    .is_empty() =>
        {
            bail!(
                "{} is being worked on by Slurm job {job} ({}): follow it with the same command and --backend slurm, \
             or stop it with `scancel {job}`",
                sweep_dir.display(),
                path.display()
            )
        }
        _ => Ok(()),
    }
}

// ---------------------------------------------------------------------------------------------
// Choosing the backend

/// Run `plan`, the runs of the sweep directory `sweep_dir`, on the backend the flags name, after
/// writing `jobs.tsv` and claiming the directory. `None` when the runs were left to run
/// elsewhere (`--backend plan`, or `--detach` after submitting): the command then writes no
/// results. `jobs` is the local parallelism or the array's throttle, `cpus_per_task` what one
/// run needs (1 + its worker processes).
pub fn run_plan(
    sweep_dir: &Path,
    plan: &Plan,
    flags: &BackendArgs,
    jobs: usize,
    title: &str,
    cpus_per_task: usize,
) -> Result<Option<Report>> {
    flags.check()?;
    fs::create_dir_all(sweep_dir).with_context(|| format!("cannot create {}", sweep_dir.display()))?;
    let text = plan.to_tsv()?;
    match flags.backend {
        BackendKind::Local => {
            check_claim(sweep_dir, false)?;
            write_atomic(&plan_path(sweep_dir), &text)?;
            let claim = Claim::Local { host: host_name(), pid: std::process::id() };
            write_claim(sweep_dir, &claim)?;
            let report = scheduler::execute(plan, &mut Local { jobs, title: title.into() });
            release_claim(sweep_dir, &claim);
            report.map(Some)
        }
        BackendKind::Plan => {
            check_claim(sweep_dir, false)?;
            plan.prepare()?;
            write_atomic(&plan_path(sweep_dir), &text)?;
            let todo = plan.jobs.iter().filter(|j| j.action != Action::Skip).count();
            eprintln!(
                "wrote the plan {}: {todo} of {} run(s) still to make; run it with any engine (`pireward jobs --plan {}` \
                 prints one command a line; docs/cluster.md), then this command with --backend local writes the results",
                plan_path(sweep_dir).display(),
                plan.jobs.len(),
                sweep_dir.display()
            );
            Ok(None)
        }
        BackendKind::Slurm => {
            check_claim(sweep_dir, true)?;
            let opts = SlurmOptions {
                partition: flags.slurm_partition.clone(),
                time: flags.slurm_time.clone(),
                extra: flags.slurm_arg.clone(),
                throttle: jobs,
                cpus_per_task,
                job_name: format!("pireward-{title}"),
            };
            let mut slurm =
                Slurm { opts, sweep_dir: sweep_dir.to_path_buf(), detach: flags.detach, title: title.into(), text };
            // While a job of this directory is in the queue its tasks are writing the run
            // directories: following it must not prepare (clear) any of them.
            let following = match read_claim(sweep_dir)? {
                Some(Claim::Slurm { job, .. }) => !queue(&job)?.is_empty(),
                _ => false,
            };
            let report = if following { slurm.run(plan)? } else { scheduler::execute(plan, &mut slurm)? };
            Ok((!slurm.detach).then_some(report))
        }
    }
}

fn plan_path(sweep_dir: &Path) -> PathBuf {
    sweep_dir.join("jobs.tsv")
}

// ---------------------------------------------------------------------------------------------
// The Slurm backend

/// How often the waiting command asks squeue and looks at the run directories.
const POLL: Duration = Duration::from_secs(2);

/// How long squeue may keep failing (a controller restarting, a network hiccup) before the
/// waiting command gives up; the job itself is not touched.
const SQUEUE_PATIENCE: Duration = Duration::from_secs(120);

/// How long a task may be gone from the queue, its run incomplete and its log without an
/// `error:` line, before it counts as failed: on a network filesystem the files a node wrote
/// can take a moment to be seen here.
const GONE_GRACE: Duration = Duration::from_secs(20);

/// Runs a plan as one Slurm job array and waits for it (unless `detach`).
struct Slurm {
    opts: SlurmOptions,
    /// The sweep directory: `jobs.tsv`, `slurm/` and `claim.json` are there.
    sweep_dir: PathBuf,
    /// Return right after submitting; cleared when there is nothing to submit.
    detach: bool,
    /// The name of the progress display (`reproduce`, `sweep`).
    title: String,
    /// The plan file's text.
    text: String,
}

/// Whether `job`'s run is complete: its `summary.json` reached the step budget (its config hash
/// was checked when the plan was made, and `train` refuses another configuration).
fn complete(job: &Job) -> bool {
    rundir::read_summary(&job.dir).is_ok_and(|s| s.env_steps_budget >= job.env_steps && s.env_steps >= job.env_steps)
}

impl Backend for Slurm {
    fn run(&mut self, plan: &Plan) -> Result<Report> {
        let dir = self.sweep_dir.clone();
        let digest = pireward::train::hex(Sha256::digest(self.text.as_bytes()).as_slice());
        let todo: Vec<usize> = (0..plan.jobs.len()).filter(|&i| plan.jobs[i].action != Action::Skip).collect();
        let display = Display::new(&self.title, plan.jobs.len() as u64);

        // A job of an earlier identical command that is still in the queue is followed, not
        // submitted twice; one of another plan is not ours to join.
        let mut follow = None;
        if let Some(Claim::Slurm { job, tasks, plan: theirs }) = read_claim(&dir)? {
            if !queue(&job)?.is_empty() {
                if theirs != digest {
                    bail!(
                        "{} is being worked on by Slurm job {job}, submitted for another plan (another command or \
                         other flags): wait for it (`squeue -j {job}`), stop it (`scancel {job}`), or choose another --out",
                        dir.display()
                    );
                }
                display.say(&format!("following Slurm job {job}, submitted earlier for this same plan"));
                follow = Some((job, tasks));
            }
        }
        let (job, tasks) = match follow {
            Some(f) => f,
            None => {
                write_atomic(&plan_path(&dir), &self.text)?;
                if todo.is_empty() {
                    display.say(&format!("skipping {} complete run(s) with the same config hash", plan.jobs.len()));
                    display.main.finish_and_clear();
                    self.detach = false;
                    return Ok(Report { outcomes: vec![Outcome::Skipped; plan.jobs.len()], interrupted: None });
                }
                let skipped = plan.jobs.len() - todo.len();
                if skipped > 0 {
                    display.say(&format!("skipping {skipped} complete run(s) with the same config hash"));
                }
                let script = write_array_script(&dir, &plan_path(&dir), &todo, &self.opts)?;
                let job = submit(&script, &self.opts.extra)?;
                write_claim(&dir, &Claim::Slurm { job: job.clone(), tasks: todo.clone(), plan: digest.clone() })?;
                display.say(&format!(
                    "submitted Slurm job {job}: {} task(s), {} at a time; script {}; logs {}",
                    todo.len(),
                    self.opts.throttle.max(1),
                    script.display(),
                    dir.join("slurm").join(format!("{job}_*.log")).display()
                ));
                (job, todo)
            }
        };
        let claim = Claim::Slurm { job: job.clone(), tasks: tasks.clone(), plan: digest };
        if self.detach {
            display.main.finish_and_clear();
            eprintln!(
                "detached: Slurm job {job} runs on without this command (`squeue -j {job}` shows it, `scancel {job}` stops it); \
                 run the same command again to wait for it and write the results"
            );
            return Ok(Report { outcomes: vec![Outcome::NotStarted; plan.jobs.len()], interrupted: None });
        }
        let report = wait(plan, &dir, &job, &tasks, &display);
        if report.is_ok() {
            release_claim(&dir, &claim);
        }
        report
    }
}

/// Poll squeue and the run directories until every task of `job` has finished or failed, or a
/// signal asks to stop.
fn wait(plan: &Plan, dir: &Path, job: &str, tasks: &[usize], display: &Display) -> Result<Report> {
    rundir::install_stop_handlers()?;
    let n = plan.jobs.len();
    let mut outcomes: Vec<Option<Outcome>> = vec![None; n];
    for (i, o) in outcomes.iter_mut().enumerate() {
        // A run that is not a task of this job (complete when it was submitted, or, when
        // following an earlier job, made since) is not waited for.
        if !tasks.contains(&i) {
            *o = Some(if complete(&plan.jobs[i]) { Outcome::Skipped } else { Outcome::NotStarted });
        }
    }
    display.main.set_position(outcomes.iter().filter(|o| o.is_some()).count() as u64);
    let mut gone_since: Vec<Option<Instant>> = vec![None; tasks.len()];
    let mut last_counts = String::new();
    let mut squeue_ok = Instant::now();
    loop {
        if let Some(signal) = rundir::stop_requested() {
            return stop(plan, job, tasks, outcomes, display, signal);
        }
        let queued = match queue(job) {
            Ok(q) => {
                squeue_ok = Instant::now();
                q
            }
            Err(e) if squeue_ok.elapsed() < SQUEUE_PATIENCE => {
                display.main.set_message(format!("Slurm job {job}: squeue failed, retrying ({e:#})"));
                sleep_unless_stopped(POLL);
                continue;
            }
            Err(e) => {
                return Err(e.context(format!(
                    "cannot follow Slurm job {job} any more; it may still be running: run the same command again to follow it"
                )))
            }
        };
        let (mut running, mut pending) = (0, 0);
        for (t, &line) in tasks.iter().enumerate() {
            if outcomes[line].is_some() {
                continue;
            }
            let j = &plan.jobs[line];
            let state = queued.iter().find(|(task, _)| *task == t).map(|(_, s)| *s);
            if state.is_none() && complete(j) {
                display.main.inc(1);
                display.say(&scheduler::done_line(j, display.main.position(), display.main.length().unwrap_or(0)));
                outcomes[line] = Some(Outcome::Done);
                continue;
            }
            match state {
                Some(TaskState::Pending) => pending += 1,
                Some(_) => running += 1,
                None => {
                    let log = task_log(dir, job, t);
                    let since = *gone_since[t].get_or_insert_with(Instant::now);
                    let text = fs::read_to_string(&log).unwrap_or_default();
                    let said_error = text.lines().any(|l| l.starts_with("error:"));
                    if said_error || since.elapsed() >= GONE_GRACE {
                        display.main.inc(1);
                        // A run stopped by SIGTERM (time limit, preemption, scancel) kept its
                        // checkpoint: it is a resumable stop, not a broken run.
                        let hint = if text.contains("by SIGTERM; checkpoint written") {
                            "; it was stopped by SIGTERM (the time limit, a preemption or scancel) and kept its \
                             checkpoint: the same command again resumes it (a longer --slurm-time lets it finish)"
                        } else {
                            ""
                        };
                        let msg = format!(
                            "{} failed as task {t} of Slurm job {job} in {}{hint}; log {}, last lines:\n{}",
                            j.name,
                            j.dir.display(),
                            log.display(),
                            scheduler::log_tail(&log, 8)
                        );
                        display.say(&msg);
                        outcomes[line] = Some(Outcome::Failed(msg));
                    } else {
                        running += 1; // ending: its files may still be on their way
                    }
                }
            }
        }
        let failed = outcomes.iter().filter(|o| matches!(o, Some(Outcome::Failed(_)))).count();
        let finished = outcomes.iter().filter(|o| matches!(o, Some(Outcome::Done | Outcome::Skipped))).count();
        let counts =
            format!("Slurm job {job}: {finished} finished, {running} running, {pending} pending, {failed} failed");
        if counts != last_counts {
            display.main.set_message(counts.clone());
            if !display.tty {
                eprintln!("{}: {counts} (of {n})", display.title);
            }
            last_counts = counts;
        }
        if outcomes.iter().all(Option::is_some) {
            break;
        }
        sleep_unless_stopped(POLL);
    }
    display.main.finish_with_message("done");
    Ok(Report { outcomes: outcomes.into_iter().map(|o| o.unwrap_or(Outcome::NotStarted)).collect(), interrupted: None })
}

/// Sleep `d`, waking early when a signal asks to stop.
fn sleep_unless_stopped(d: Duration) {
    let until = Instant::now() + d;
    while Instant::now() < until && rundir::stop_requested().is_none() {
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Ctrl-C (or SIGTERM) while waiting: cancel the job (its running tasks get SIGTERM, checkpoint
/// and stop), wait until it has left the queue, and say what was done and how to continue.
fn stop(
    plan: &Plan,
    job: &str,
    tasks: &[usize],
    mut outcomes: Vec<Option<Outcome>>,
    display: &Display,
    signal: i32,
) -> Result<Report> {
    display.say(&format!(
        "{}: cancelling Slurm job {job} (scancel {job}); its running tasks checkpoint and stop; \
         the same command again resubmits what is left (--detach leaves a job running instead)",
        rundir::signal_name(signal)
    ));
    cancel(job)?;
    // Slurm sends SIGKILL after KillWait (30 s by default); the tasks write their checkpoints
    // well within it, so waiting somewhat longer is enough.
    let until = Instant::now() + Duration::from_secs(90);
    while Instant::now() < until && !queue(job)?.is_empty() {
        std::thread::sleep(Duration::from_millis(500));
    }
    for &line in tasks {
        if outcomes[line].is_none() {
            outcomes[line] = Some(if complete(&plan.jobs[line]) { Outcome::Done } else { Outcome::Interrupted });
        }
    }
    display.main.finish_with_message("cancelled");
    Ok(Report {
        outcomes: outcomes.into_iter().map(|o| o.unwrap_or(Outcome::NotStarted)).collect(),
        interrupted: Some(signal),
    })
}

/// The waiting command's one progress display: an overall bar whose message holds the counts
/// on a terminal; a plain line whenever the counts change otherwise.
struct Display {
    main: ProgressBar,
    tty: bool,
    title: String,
}

impl Display {
    fn new(title: &str, total: u64) -> Display {
        let tty = std::io::stderr().is_terminal();
        let target = if tty { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() };
        let main = ProgressBar::with_draw_target(Some(total), target);
        main.set_style(
            ProgressStyle::with_template(&format!(
                "{title} [{{bar:30}}] {{pos}}/{{len}} runs  {{elapsed_precise}}  {{msg}}"
            ))
            .expect("valid template")
            .progress_chars("=> "),
        );
        Display { main, tty, title: title.to_string() }
    }

    fn say(&self, msg: &str) {
        if self.tty {
            self.main.println(msg);
        } else {
            eprintln!("{msg}");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// `pireward jobs`

/// `pireward jobs --plan DIR [--index I]`: print the plan's commands, one a line, or run line
/// `I` (through `sh`, as GNU parallel would; its exit status is this command's).
pub fn jobs_command(a: &JobsArgs) -> Result<()> {
    let path = if a.plan.is_dir() { plan_path(&a.plan) } else { a.plan.clone() };
    let lines = read_plan(&path)?;
    if let Some(i) = a.check {
        return check_line(&path, &lines, i);
    }
    let Some(i) = a.index else {
        for (_, cmd) in &lines {
            println!("{cmd}");
        }
        return Ok(());
    };
    let (dir, cmd) = lines
        .get(i)
        .ok_or_else(|| anyhow!("--index {i}: {} has {} line(s), numbered from 0", path.display(), lines.len()))?;
    eprintln!("pireward jobs: line {i} of {}: {}", path.display(), dir.display());
    use std::os::unix::process::CommandExt;
    // exec: the signals an engine sends (SIGTERM) reach `pireward train` itself.
    let err = Command::new("sh").arg("-c").arg(format!("exec {cmd}")).exec();
    Err(anyhow!("cannot run `sh -c` for line {i} of {}: {err}", path.display()))
}

/// The words of a command line written by [`shell_quote`]: plain words and single-quoted ones
/// (a single quote inside written `'\''`), separated by spaces.
fn shell_words(line: &str) -> Result<Vec<String>> {
    let (mut words, mut word, mut in_word, mut quoted) = (Vec::new(), String::new(), false, false);
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        match c {
            '\'' => {
                quoted = !quoted;
                in_word = true;
            }
            '\\' if !quoted => {
                word.push(chars.next().ok_or_else(|| anyhow!("a command line ends in a backslash: {line}"))?);
                in_word = true;
            }
            ' ' if !quoted => {
                if in_word {
                    words.push(std::mem::take(&mut word));
                    in_word = false;
                }
            }
            c => {
                word.push(c);
                in_word = true;
            }
        }
    }
    if quoted {
        bail!("an unclosed quote in the command line: {line}");
    }
    if in_word {
        words.push(word);
    }
    Ok(words)
}

/// `pireward jobs --plan DIR --check I`: rerun line `I`'s run into a scratch directory, from
/// scratch and in this process's environment, and compare its digests with the plan's result.
fn check_line(path: &Path, lines: &[(PathBuf, String)], i: usize) -> Result<()> {
    let (dir, cmd) = lines
        .get(i)
        .ok_or_else(|| anyhow!("--check {i}: {} has {} line(s), numbered from 0", path.display(), lines.len()))?;
    let theirs =
        rundir::read_summary(dir).with_context(|| format!("line {i} of {} is not complete yet", path.display()))?;
    let mut words = shell_words(cmd)?;
    let at = words.iter().position(|w| w == "--out").filter(|&k| k + 1 < words.len());
    let at = at.ok_or_else(|| anyhow!("line {i} of {} has no --out DIR: {cmd}", path.display()))?;
    let scratch = std::env::temp_dir().join(format!("pireward-check-{}-{i}", std::process::id()));
    let _ = fs::remove_dir_all(&scratch);
    words[at + 1] = scratch.to_str().ok_or_else(|| anyhow!("{} is not UTF-8", scratch.display()))?.to_string();
    words.retain(|w| w != "--if-needed" && w != "--resume");
    eprintln!("pireward jobs: rerunning line {i} ({}) into {}", dir.display(), scratch.display());
    let status = Command::new(&words[0])
        .args(&words[1..])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .status()
        .with_context(|| format!("cannot run {}", words[0]))?;
    if !status.success() {
        bail!("the rerun of line {i} failed ({status}); its run directory is {}", scratch.display());
    }
    let ours = rundir::read_summary(&scratch)?;
    let same = ours.params_digest == theirs.params_digest && ours.curve_digest == theirs.curve_digest;
    println!("{}", dir.display());
    println!("  params_digest {} (plan) {} (rerun)", theirs.params_digest, ours.params_digest);
    println!("  curve_digest  {} (plan) {} (rerun)", theirs.curve_digest, ours.curve_digest);
    if !same {
        bail!(
            "line {i}: the rerun differs from {} (config hash {} there, {} here; kept in {})",
            dir.display(),
            theirs.config_hash,
            ours.config_hash,
            scratch.display()
        );
    }
    println!("  equal, bit for bit");
    let _ = fs::remove_dir_all(&scratch);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_quoted_plan_line_survives_a_shell() {
        // Every word, quoted as jobs.tsv quotes it and run by a real shell, comes back exactly.
        let words = ["a b", "it's", "$HOME", "x=[1, 2]", "*", "", "back\\slash", "--set"];
        let line: Vec<String> = words.iter().map(|w| shell_quote(w)).collect();
        let script = format!("for w in {}; do printf '<%s>' \"$w\"; done", line.join(" "));
        let out = Command::new("sh").args(["-c", &script]).output().unwrap();
        let want: String = words.iter().map(|w| format!("<{w}>")).collect();
        assert_eq!(String::from_utf8(out.stdout).unwrap(), want);
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("pireward-slurm-unit-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn quoted_lines_split_back_into_their_words() {
        let words = ["/bin/pireward", "--set", "ddpg.hidden=[64, 64]", "it's", "", "--out", "/a b/c"];
        let line: Vec<String> = words.iter().map(|w| shell_quote(w)).collect();
        assert_eq!(shell_words(&line.join(" ")).unwrap(), words);
        assert!(shell_words("a 'b").is_err());
    }

    #[test]
    fn plans_read_back_and_bad_lines_are_named() {
        let dir = scratch("plan");
        let path = dir.join("jobs.tsv");
        fs::write(&path, "/s/runs/a b\t/bin/pireward train --out '/s/runs/a b' --if-needed\n/s/r2\techo 2\n").unwrap();
        let back = read_plan(&path).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(
            back[0],
            (PathBuf::from("/s/runs/a b"), "/bin/pireward train --out '/s/runs/a b' --if-needed".into())
        );
        fs::write(&path, "/s/r1\techo 1\nno tab here\n").unwrap();
        let e = read_plan(&path).unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("no tab"), "{e}");
        let _ = fs::remove_dir_all(&dir);
    }

    fn opts() -> SlurmOptions {
        SlurmOptions {
            partition: Some("debug".into()),
            time: Some("1:00:00".into()),
            extra: vec![],
            throttle: 2,
            cpus_per_task: 3,
            job_name: "pireward-reproduce".into(),
        }
    }

    #[test]
    fn the_array_script_has_one_task_per_run_to_make() {
        let s = array_script(Path::new("/s"), Path::new("/s/jobs.tsv"), &[1, 4, 5], &opts()).unwrap();
        for want in [
            "#SBATCH --array=0-2%2\n",
            "#SBATCH --requeue\n",
            "#SBATCH --signal=B:TERM@60\n",
            "#SBATCH --output=/s/slurm/%A_%a.log\n",
            "#SBATCH --open-mode=append\n",
            "#SBATCH --chdir=/s\n",
            "#SBATCH --partition=debug\n",
            "#SBATCH --time=1:00:00\n",
            "#SBATCH --cpus-per-task=3\n",
            "lines=(1 4 5)\n",
            "plan=/s/jobs.tsv\n",
            "eval \"exec ${entry#*$'\\t'}\"\n",
        ] {
            assert!(s.contains(want), "script lacks {want:?}:\n{s}");
        }
        assert!(s.starts_with("#!/bin/bash\n"));
        let bare = SlurmOptions { partition: None, time: None, ..opts() };
        let s = array_script(Path::new("/s"), Path::new("/s/jobs.tsv"), &[0], &bare).unwrap();
        assert!(s.contains("--array=0-0%2") && !s.contains("--partition") && !s.contains("--time"), "{s}");
        assert!(array_script(Path::new("/s"), Path::new("/s/jobs.tsv"), &[], &opts()).is_err());
    }

    #[test]
    fn a_task_execs_its_line_of_the_plan() {
        // The script's body, run by bash as array task 1, execs line 4 (0-based) of the plan.
        let dir = scratch("script");
        let plan: String = (0..6).map(|i| format!("/r/{i}\techo 'run {i}' 'it'\\''s'\n")).collect();
        fs::write(dir.join("jobs.tsv"), plan).unwrap();
        let script = write_array_script(&dir, &dir.join("jobs.tsv"), &[1, 4, 5], &opts()).unwrap();
        let out = Command::new("bash")
            .arg(&script)
            .env("SLURM_ARRAY_TASK_ID", "1")
            .env("SLURM_ARRAY_JOB_ID", "7")
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let stdout = String::from_utf8(out.stdout).unwrap();
        assert!(stdout.contains("task 1 of job 7 (line 5 of the plan)") && stdout.contains(": /r/4\n"), "{stdout}");
        assert!(stdout.ends_with("run 4 it's\n"), "{stdout}");
        // A task whose line is missing says so and fails.
        fs::write(dir.join("jobs.tsv"), "/r/0\techo 0\n").unwrap();
        let out = Command::new("bash")
            .arg(&script)
            .env("SLURM_ARRAY_TASK_ID", "2")
            .env("SLURM_ARRAY_JOB_ID", "7")
            .output()
            .unwrap();
        assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("line 6"), "{out:?}");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn squeue_lines_parse() {
        let text = "2-4%2 PENDING\n1 RUNNING\n0 COMPLETING\n[7,9] PENDING\n";
        let got = parse_squeue(text).unwrap();
        use TaskState::*;
        assert_eq!(
            got,
            vec![(2, Pending), (3, Pending), (4, Pending), (1, Running), (0, Other), (7, Pending), (9, Pending)]
        );
        assert_eq!(parse_squeue("").unwrap(), vec![]);
        assert!(parse_squeue("x RUNNING").is_err());
        assert!(parse_squeue("RUNNING").is_err());
    }

    #[test]
    fn job_ids_parse() {
        assert_eq!(parse_job_id("123\n").as_deref(), Some("123"));
        assert_eq!(parse_job_id("123;cluster\n").as_deref(), Some("123"));
        assert_eq!(parse_job_id("Submitted batch job 5"), None);
    }

    #[test]
    fn claims_round_trip_and_live_ones_refuse() {
        let dir = scratch("claim");
        assert_eq!(read_claim(&dir).unwrap(), None);
        let c = Claim::Slurm { job: "12".into(), tasks: vec![0, 3], plan: "ab".into() };
        write_claim(&dir, &c).unwrap();
        assert_eq!(read_claim(&dir).unwrap(), Some(c.clone()));
        release_claim(&dir, &Claim::Local { host: "h".into(), pid: 1 });
        assert!(read_claim(&dir).unwrap().is_some(), "another's claim stays");
        release_claim(&dir, &c);
        assert_eq!(read_claim(&dir).unwrap(), None);
        // This process's own claim is no rival; init (pid 1) is alive; another host counts as alive.
        let me = host_name();
        assert!(local_claim_alive("elsewhere", 1));
        assert!(!local_claim_alive(&me, std::process::id()));
        assert!(local_claim_alive(&me, 1));
        write_claim(&dir, &Claim::Local { host: me.clone(), pid: 1 }).unwrap();
        let e = check_claim(&dir, true).unwrap_err().to_string();
        assert!(e.contains("pid 1") && e.contains("claim.json"), "{e}");
        write_claim(&dir, &Claim::Local { host: me, pid: std::process::id() }).unwrap();
        check_claim(&dir, false).unwrap();
        fs::write(claim_path(&dir), "{").unwrap();
        assert!(read_claim(&dir).unwrap_err().to_string().contains("not a pireward claim"));
        let _ = fs::remove_dir_all(&dir);
    }
}
