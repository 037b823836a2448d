//! The one child-process scheduler of `sweep`, `reproduce` and `verify`. A [`Plan`] is a list of
//! jobs, each a run directory and the full `pireward train …` command line that makes it, with
//! the action [`decide`] chose for it (skip / resume / fresh: the rule is written here once). A
//! [`Backend`] runs a plan; [`Local`] runs the children on this machine, `J` at a time, with one
//! progress display, SIGINT/SIGTERM forwarded to the children, and every failure collected with
//! its run directory and the tail of its log. A cluster backend implements the same trait; the
//! plan it receives can be written as `jobs.tsv` ([`Plan::to_tsv`]).

use std::ffi::OsString;
use std::fs;
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use pireward::{EnvKind, RewardKind};

use crate::rundir::{self, RunSpec};

/// What has to happen to one run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Action {
    /// `summary.json` matches the run: nothing to do.
    Skip,
    /// A checkpoint of this run exists: `train --resume`.
    Resume,
    /// Nothing usable there: train from scratch (whatever the directory holds is cleared first).
    Fresh,
}

/// Decide what to do with `spec`'s run directory, refusing one that holds another run: a
/// `summary.json` or `config.toml` with another config hash, or a larger step budget than asked
/// for. A finished run of the same budget is skipped; one of a smaller budget (possible only when
/// the budget is outside the config hash: no schedule on) is resumed to the new budget.
pub fn decide(spec: &RunSpec) -> Result<Action> {
    let dir = spec.dir();
    let want = spec.config_hash_hex();
    let budget = spec.cfg().train.env_steps;
    let foreign = |what: &str, got: &str| {
        anyhow!(
            "{} holds a run of another configuration ({what} config hash {got}, this one's is {want}); remove it or choose another --out",
            dir.display()
        )
    };
    if rundir::summary_path(dir).exists() {
        let s = rundir::read_summary(dir)?;
        if s.config_hash != want {
            return Err(foreign("summary.json has", &s.config_hash));
        }
        if s.env_steps_budget == budget {
            return Ok(Action::Skip);
        }
        if s.env_steps_budget > budget {
            bail!(
                "{} holds a run of {} environment steps but {budget} are asked for; remove it or choose another --out",
                dir.display(),
                s.env_steps_budget
            );
        }
    }
    if dir.join("config.toml").exists() {
        let cfg = crate::config::read_run_config(dir)?;
        let got = pireward::train::hex(&rundir::config_hash(&cfg, spec.kind(), spec.seed()));
        if got != want {
            return Err(foreign("config.toml has", &got));
        }
    }
    Ok(if spec.checkpoint_path().exists() { Action::Resume } else { Action::Fresh })
}

/// The flags of one `pireward train` child.
#[derive(Clone, Debug)]
pub struct TrainCommand {
    pub env: EnvKind,
    pub reward: RewardKind,
    pub seed: u64,
    pub dir: PathBuf,
    /// `--config FILE`.
    pub config: Option<PathBuf>,
    /// `--set KEY=VALUE`, in order.
    pub sets: Vec<String>,
    /// `--env-steps N`.
    pub env_steps: Option<u64>,
    pub workers: Option<usize>,
}

impl TrainCommand {
    /// The arguments after the executable; `--resume` when `action` is [`Action::Resume`].
    pub fn args(&self, action: Action) -> Vec<OsString> {
        let mut a = self.words(|p| p.to_path_buf());
        if action == Action::Resume {
            a.push("--resume".into());
        }
        a
    }

    /// The arguments of the run's line in a plan file: absolute paths and `--if-needed`
    /// instead of an action, so the line does what the directory still needs whenever and
    /// wherever it runs (a requeued cluster task, GNU parallel, a second try).
    pub fn plan_args(&self) -> Vec<OsString> {
        let mut a = self.words(|p| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf()));
        a.push("--if-needed".into());
        a
    }

    fn words(&self, path: impl Fn(&Path) -> PathBuf) -> Vec<OsString> {
        let mut a: Vec<OsString> =
            ["train", "--env", self.env.name(), "--reward", self.reward.name(), "--seed"].map(OsString::from).to_vec();
        a.push(self.seed.to_string().into());
        a.push("--out".into());
        a.push(path(&self.dir).into());
        if let Some(c) = &self.config {
            a.push("--config".into());
            a.push(path(c).into());
        }
        for s in &self.sets {
            a.push("--set".into());
            a.push(s.into());
        }
        if let Some(e) = self.env_steps {
            a.push("--env-steps".into());
            a.push(e.to_string().into());
        }
        if let Some(w) = self.workers {
            a.push("--workers".into());
            a.push(w.to_string().into());
        }
        a
    }
}

/// One child process of a plan.
#[derive(Clone, Debug)]
pub struct Job {
    /// A short label for progress lines and reports (`acc-qua-seed0`).
    pub name: String,
    /// The run directory the child writes.
    pub dir: PathBuf,
    pub action: Action,
    /// The step budget, for the progress display.
    pub env_steps: u64,
    /// The arguments after the executable.
    pub args: Vec<OsString>,
    /// The arguments of its line in `jobs.tsv` ([`TrainCommand::plan_args`]).
    pub plan_args: Vec<OsString>,
    /// Where the child's stdout and stderr go.
    pub log: PathBuf,
}

impl Job {
    /// The job of a training run: `decide` its action and build its command line.
    pub fn train(name: String, spec: &RunSpec, cmd: &TrainCommand, log: PathBuf) -> Result<Job> {
        let action = decide(spec)?;
        Ok(Job {
            name,
            dir: spec.dir().to_path_buf(),
            action,
            env_steps: spec.cfg().train.env_steps,
            args: cmd.args(action),
            plan_args: cmd.plan_args(),
            log,
        })
    }
}

/// Every job of a command, in order, and the executable that runs them.
#[derive(Clone, Debug)]
pub struct Plan {
    pub exe: PathBuf,
    pub jobs: Vec<Job>,
}

impl Plan {
    /// An empty plan whose children run this binary.
    pub fn new() -> Result<Plan> {
        Ok(Plan { exe: std::env::current_exe().context("cannot locate the pireward binary")?, jobs: Vec::new() })
    }

    /// The plan file `jobs.tsv`: one line per job, its absolute run directory, a tab, and the
    /// full shell-quoted command that makes the run from whatever its directory holds
    /// ([`Job::plan_args`]). A path or argument that is not UTF-8 or holds a tab or line
    /// break cannot be written so, and is refused.
    pub fn to_tsv(&self) -> Result<String> {
        let word = |w: &std::ffi::OsStr| -> Result<String> {
            let w = w.to_str().ok_or_else(|| anyhow!("{w:?} is not UTF-8, which jobs.tsv cannot carry"))?;
            if w.contains(['\t', '\n', '\r']) {
                bail!("`{}` holds a tab or a line break, which jobs.tsv cannot carry", w.escape_debug());
            }
            Ok(w.to_string())
        };
        let mut s = String::new();
        for j in &self.jobs {
            let dir =
                std::path::absolute(&j.dir).with_context(|| format!("cannot make {} absolute", j.dir.display()))?;
            let cmd = std::iter::once(self.exe.as_os_str())
                .chain(j.plan_args.iter().map(OsString::as_os_str))
                .map(|a| word(a).map(|w| shell_quote(&w)))
                .collect::<Result<Vec<String>>>()?;
            s.push_str(&format!("{}\t{}\n", word(dir.as_os_str())?, cmd.join(" ")));
        }
        Ok(s)
    }

    /// Make the plan runnable: clear the directory of every fresh run (it holds nothing worth
    /// keeping: no checkpoint, and `train` refuses a directory with a `config.toml`), create the
    /// parents of run directories and logs. Called by [`execute`] before any backend runs.
    pub fn prepare(&self) -> Result<()> {
        for j in &self.jobs {
            if j.action == Action::Fresh && j.dir.exists() {
                fs::remove_dir_all(&j.dir)
                    .with_context(|| format!("cannot clear the unfinished run {}", j.dir.display()))?;
            }
            for p in [j.dir.parent(), j.log.parent()].into_iter().flatten() {
                fs::create_dir_all(p).with_context(|| format!("cannot create {}", p.display()))?;
            }
        }
        Ok(())
    }
}

/// Quote one word for a POSIX shell: as it is when no shell treats any of its characters
/// specially, otherwise in single quotes (a single quote inside becomes `'\''`).
pub fn shell_quote(s: &str) -> String {
    if !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=:,+".contains(c)) {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

/// The error a sweep returns when a signal stopped it; `main` exits 130 (SIGINT) or 143 (SIGTERM).
#[derive(Debug, thiserror::Error)]
#[error("sweep interrupted by {}: {done} of {total} runs complete; the running ones checkpointed; run the same command again to continue", rundir::signal_name(*.signal))]
pub struct SweepInterrupted {
    pub signal: i32,
    pub done: usize,
    pub total: usize,
}

/// What became of one job.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    /// Complete before this call (action `Skip`).
    Skipped,
    /// The child finished the run.
    Done,
    /// A signal stopped the child; its checkpoint is kept.
    Interrupted,
    /// A signal stopped the scheduler before this job started.
    NotStarted,
    /// The child failed, or never started: the message names the run directory and the log tail.
    Failed(String),
}

/// The outcomes of a plan, one per job in plan order.
#[derive(Clone, Debug)]
pub struct Report {
    pub outcomes: Vec<Outcome>,
    /// The signal that stopped the scheduler, if one did.
    pub interrupted: Option<i32>,
}

impl Report {
    fn count(&self, plan: &Plan, f: impl Fn(&Job, &Outcome) -> bool) -> usize {
        plan.jobs.iter().zip(&self.outcomes).filter(|(j, o)| f(j, o)).count()
    }

    /// Runs started in this call: `(fresh, resumed)`.
    pub fn started(&self, plan: &Plan) -> (usize, usize) {
        let ran = |o: &Outcome| !matches!(o, Outcome::Skipped | Outcome::NotStarted);
        (
            self.count(plan, |j, o| j.action == Action::Fresh && ran(o)),
            self.count(plan, |j, o| j.action == Action::Resume && ran(o)),
        )
    }

    pub fn skipped(&self) -> usize {
        self.outcomes.iter().filter(|o| **o == Outcome::Skipped).count()
    }

    pub fn failures(&self) -> Vec<String> {
        self.outcomes.iter().filter_map(|o| if let Outcome::Failed(m) = o { Some(m.clone()) } else { None }).collect()
    }
}

/// Something that runs the jobs of a plan. `run` returns one outcome per job, in plan order;
/// jobs with action `Skip` are not run (their outcome is `Skipped`).
pub trait Backend {
    fn run(&mut self, plan: &Plan) -> Result<Report>;
}

/// Prepare `plan` and run it on `backend`.
pub fn execute(plan: &Plan, backend: &mut dyn Backend) -> Result<Report> {
    plan.prepare()?;
    backend.run(plan)
}

/// Children on this machine, `jobs` at a time.
pub struct Local {
    pub jobs: usize,
    /// The name of the overall progress bar (`reproduce`, `sweep`, …).
    pub title: String,
}

/// A job being run by a child process.
struct Running {
    index: usize,
    child: Child,
    bar: ProgressBar,
    reader: JoinHandle<()>,
}

/// Pull "step P/N" (environment steps) and what follows out of a train child's plain progress
/// line (`train_cmd::run` writes them).
pub fn parse_progress(line: &str) -> Option<(u64, String)> {
    let rest = &line[line.find(": step ")? + ": step ".len()..];
    let (num, tail) = rest.split_once('/')?;
    let p = num.trim().parse().ok()?;
    let tail = tail.split_once(' ').map_or("", |(_, t)| t);
    Some((p, tail.to_string()))
}

/// The progress line of a job that finished, `done` of `total`: its run's final metrics.
pub fn done_line(job: &Job, done: u64, total: u64) -> String {
    match rundir::read_summary(&job.dir) {
        Ok(s) => format!(
            "[{done}/{total}] {} done in {:.0} s: reward {:.4}, steady-state error {:.3e}, rate peak after transient {:.3}",
            job.name,
            s.wall_seconds,
            s.metrics.episodic_reward,
            s.metrics.steady_state_error,
            s.metrics.rate_peak_after_transient
        ),
        Err(e) => format!("{} finished but {e:#}", job.name),
    }
}

/// The last `n` lines of a log (lossy), for a failure message.
pub fn log_tail(path: &Path, n: usize) -> String {
    let text = fs::read(path).map(|b| String::from_utf8_lossy(&b).into_owned()).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].iter().map(|l| format!("    {l}")).collect::<Vec<_>>().join("\n")
}

/// The one progress display: a bar per running child above an overall bar on a terminal, plain
/// lines otherwise.
struct Display {
    multi: MultiProgress,
    main: ProgressBar,
    tty: bool,
    run_style: ProgressStyle,
}

impl Display {
    fn new(title: &str, total: u64) -> Display {
        let tty = std::io::stderr().is_terminal();
        let multi = MultiProgress::with_draw_target(if tty {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        });
        let main = multi.add(ProgressBar::new(total));
        main.set_style(
            ProgressStyle::with_template(&format!(
                "{title} [{{bar:30}}] {{pos}}/{{len}} runs  {{elapsed_precise}}  eta {{eta}}  {{msg}}"
            ))
            .expect("valid template")
            .progress_chars("=> "),
        );
        let run_style = ProgressStyle::with_template("  {prefix:<22} [{bar:20}] {pos}/{len} steps {elapsed} {msg}")
            .expect("valid template")
            .progress_chars("=> ");
        Display { multi, main, tty, run_style }
    }

    /// A line above the bars (or plainly when stderr is not a terminal).
    fn say(&self, msg: &str) {
        if self.tty {
            let _ = self.multi.println(msg);
        } else {
            eprintln!("{msg}");
        }
    }

    fn run_bar(&self, job: &Job) -> ProgressBar {
        let bar = self.multi.insert_before(&self.main, ProgressBar::new(job.env_steps));
        bar.set_style(self.run_style.clone());
        bar.set_prefix(job.name.clone());
        if job.action == Action::Resume {
            bar.set_message("(resuming)");
        }
        bar
    }
}

fn spawn(exe: &Path, job: &Job, bar: ProgressBar) -> Result<(Child, JoinHandle<()>)> {
    let log = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&job.log)
        .with_context(|| format!("cannot open {}", job.log.display()))?;
    let mut child = Command::new(exe)
        .args(&job.args)
        .stdin(Stdio::null())
        .stdout(Stdio::from(log))
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("cannot start {} for {}", exe.display(), job.dir.display()))?;
    let stderr = child.stderr.take().expect("stderr is piped");
    let log_path = job.log.clone();
    // The child's stderr goes to its log too, and its progress lines move its bar.
    let reader = std::thread::spawn(move || {
        let mut file = fs::OpenOptions::new().append(true).open(&log_path).ok();
        for line in BufReader::new(stderr).lines() {
            let Ok(line) = line else { break };
            if let Some(f) = file.as_mut() {
                let _ = writeln!(f, "{line}");
            }
            if let Some((pos, msg)) = parse_progress(&line) {
                bar.set_position(pos);
                bar.set_message(msg);
            }
        }
    });
    Ok((child, reader))
}

/// Send `signal` to a child of ours.
fn forward(child: &Child, signal: i32) {
    // SAFETY: kill(2) with the pid of our own child that has not been reaped yet. std offers
    // only SIGKILL (`Child::kill`), and signal-hook only signals this process itself.
    unsafe {
        libc::kill(child.id() as libc::pid_t, signal);
    }
}

impl Backend for Local {
    fn run(&mut self, plan: &Plan) -> Result<Report> {
        let display = Display::new(&self.title, plan.jobs.len() as u64);
        let mut outcomes: Vec<Option<Outcome>> = vec![None; plan.jobs.len()];
        let mut pending: Vec<usize> = Vec::new();
        for (i, j) in plan.jobs.iter().enumerate() {
            if j.action == Action::Skip {
                outcomes[i] = Some(Outcome::Skipped);
                display.main.inc(1);
            } else {
                pending.push(i);
            }
        }
        let skipped = plan.jobs.len() - pending.len();
        if skipped > 0 {
            display.say(&format!("skipping {skipped} complete run(s) with the same config hash"));
        }
        pending.reverse(); // pop() takes them in plan order
        rundir::install_stop_handlers()?;
        let mut running: Vec<Running> = Vec::new();
        let mut interrupted = None;
        while !pending.is_empty() || !running.is_empty() {
            if let (Some(sig), None) = (rundir::stop_requested(), interrupted) {
                // Children in the terminal's process group got the signal already; the others
                // (`kill` of this process alone, a cluster's SIGTERM) learn it here. Twice is
                // harmless: a train child stops after its current round either way.
                interrupted = Some(sig);
                for i in pending.drain(..) {
                    outcomes[i] = Some(Outcome::NotStarted);
                }
                for r in &running {
                    forward(&r.child, sig);
                }
            }
            while running.len() < self.jobs.max(1) {
                let Some(index) = pending.pop() else { break };
                let job = &plan.jobs[index];
                let bar = display.run_bar(job);
                match spawn(&plan.exe, job, bar.clone()) {
                    Ok((child, reader)) => running.push(Running { index, child, bar, reader }),
                    Err(e) => {
                        bar.finish_and_clear();
                        display.main.inc(1);
                        let msg = format!("{}: {e:#}", job.dir.display());
                        display.say(&msg);
                        outcomes[index] = Some(Outcome::Failed(msg));
                    }
                }
            }
            let mut still = Vec::new();
            for mut r in running.drain(..) {
                match r.child.try_wait() {
                    Ok(None) => still.push(r),
                    Ok(Some(status)) => {
                        let o = finish(r, status, plan, &display);
                        outcomes[o.0] = Some(o.1);
                    }
                    Err(e) => {
                        let job = &plan.jobs[r.index];
                        outcomes[r.index] =
                            Some(Outcome::Failed(format!("{}: cannot wait for its process: {e}", job.dir.display())));
                    }
                }
            }
            running = still;
            if !running.is_empty() {
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        display.main.finish_with_message(if interrupted.is_some() { "interrupted" } else { "done" });
        Ok(Report { outcomes: outcomes.into_iter().map(|o| o.unwrap_or(Outcome::NotStarted)).collect(), interrupted })
    }
}

fn finish(r: Running, status: ExitStatus, plan: &Plan, display: &Display) -> (usize, Outcome) {
    let _ = r.reader.join();
    let job = &plan.jobs[r.index];
    r.bar.finish_and_clear();
    display.multi.remove(&r.bar);
    let log = job.log.display();
    if status.success() {
        display.main.inc(1);
        display.say(&done_line(job, display.main.position(), display.main.length().unwrap_or(0)));
        (r.index, Outcome::Done)
    } else if matches!(status.code(), Some(130 | 143)) {
        display.say(&format!("{} interrupted; checkpoint kept (log {log})", job.name));
        (r.index, Outcome::Interrupted)
    } else {
        display.main.inc(1);
        let msg = format!(
            "{} failed ({status}) in {}; log {log}, last lines:\n{}",
            job.name,
            job.dir.display(),
            log_tail(&job.log, 8)
        );
        display.say(&msg);
        (r.index, Outcome::Failed(msg))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_lines_parse() {
        let l = "acc qua seed 0: step 2000/80000 episode 7 reward -12.3456 steady-state error 1.234e-1";
        let (p, msg) = parse_progress(l).unwrap();
        assert_eq!(p, 2000);
        assert_eq!(msg, "episode 7 reward -12.3456 steady-state error 1.234e-1");
        assert!(parse_progress("error: something").is_none());
    }

    #[test]
    fn a_plan_writes_as_tsv() {
        let cmd = TrainCommand {
            env: EnvKind::Acc,
            reward: RewardKind::Pi1,
            seed: 2,
            dir: PathBuf::from("out/runs/a b"),
            config: None,
            sets: vec!["ddpg.hidden=[64, 64]".into()],
            env_steps: Some(5),
            workers: None,
        };
        let job = Job {
            name: "x".into(),
            dir: cmd.dir.clone(),
            action: Action::Resume,
            env_steps: 5,
            args: cmd.args(Action::Resume),
            plan_args: cmd.plan_args(),
            log: "out/logs/x.log".into(),
        };
        assert_eq!(
            job.args.iter().map(|a| a.to_str().unwrap()).collect::<Vec<_>>().join(" "),
            "train --env acc --reward pi1 --seed 2 --out out/runs/a b --set ddpg.hidden=[64, 64] --env-steps 5 --resume"
        );
        let plan = Plan { exe: "/bin/pireward".into(), jobs: vec![job] };
        // The plan file's line is absolute and carries `--if-needed`, not the action of now.
        let cwd = std::env::current_dir().unwrap().join("out/runs/a b");
        let cwd = cwd.to_str().unwrap();
        assert_eq!(
            plan.to_tsv().unwrap(),
            format!(
                "{cwd}\t/bin/pireward train --env acc --reward pi1 --seed 2 --out '{cwd}' \
                 --set 'ddpg.hidden=[64, 64]' --env-steps 5 --if-needed\n"
            )
        );
        let mut odd = plan.clone();
        odd.jobs[0].plan_args.push("a\tb".into());
        assert!(odd.to_tsv().unwrap_err().to_string().contains("tab"));
    }
}
