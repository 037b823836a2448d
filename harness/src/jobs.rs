//! Running many training runs as child processes of this binary, `jobs` at a time. Each child is
//! `pireward train …` into its own run directory, so every run is bit-identical to running it
//! alone, and a crash of one run does not take the others down. A run whose `summary.json`
//! exists with the expected config hash is skipped; one with only a checkpoint is resumed.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, Context, Result};

use crate::train_cmd::Summary;

/// One training run to make.
#[derive(Clone, Debug)]
pub struct Job {
    pub env: pireward::EnvKind,
    pub reward: pireward::RewardKind,
    pub seed: u64,
    pub out: PathBuf,
    /// `--config FILE` for the child, if any.
    pub config: Option<PathBuf>,
    /// `--set` overrides for the child.
    pub sets: Vec<String>,
    pub episodes: Option<u64>,
    /// The config hash the finished run must carry (hex), to decide whether it is complete.
    pub config_hash: String,
}

/// What became of a job.
#[derive(Clone, Debug)]
pub enum Outcome {
    /// Already complete before this call.
    Skipped(Summary),
    /// Trained (or resumed) now.
    Trained(Summary),
    Failed(String),
}

pub fn read_summary(dir: &Path) -> Result<Summary> {
    let p = dir.join("summary.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not a pireward summary", p.display()))
}

/// Whether `job` has a finished run with its config hash and episode budget.
fn complete(job: &Job) -> Option<Summary> {
    let s = read_summary(&job.out).ok()?;
    let episodes_ok = job.episodes.is_none_or(|e| s.episodes >= e);
    (s.config_hash == job.config_hash && episodes_ok).then_some(s)
}

fn run_child(job: &Job) -> Result<Summary> {
    let exe = std::env::current_exe().context("cannot locate the pireward binary")?;
    let mut cmd = Command::new(exe);
    cmd.arg("train")
        .args(["--env", job.env.name(), "--reward", job.reward.name()])
        .args(["--seed", &job.seed.to_string()])
        .arg("--out")
        .arg(&job.out);
    if let Some(c) = &job.config {
        cmd.arg("--config").arg(c);
    }
    for s in &job.sets {
        cmd.arg("--set").arg(s);
    }
    if let Some(e) = job.episodes {
        cmd.args(["--episodes", &e.to_string()]);
    }
    if job.out.join("checkpoint.bin").exists() {
        cmd.arg("--resume");
    } else if job.out.exists() {
        // A directory without a checkpoint holds nothing worth keeping (a run that died before
        // its first checkpoint, or an outdated one): start it afresh.
        std::fs::remove_dir_all(&job.out).with_context(|| format!("cannot clear {}", job.out.display()))?;
    }
    std::fs::create_dir_all(job.out.parent().unwrap_or(Path::new("."))).ok();
    let log_path = PathBuf::from(format!("{}.log", job.out.display()));
    let log = std::fs::File::create(&log_path).with_context(|| format!("cannot create {}", log_path.display()))?;
    let status = cmd
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .status()
        .context("cannot start a training process")?;
    if !status.success() {
        let tail = std::fs::read_to_string(&log_path).unwrap_or_default();
        let last = tail.lines().rev().find(|l| l.starts_with("error")).unwrap_or("(no error line)");
        return Err(anyhow!("{} exited with {status}: {last} (log: {})", job.out.display(), log_path.display()));
    }
    read_summary(&job.out)
}

/// Run every job, `jobs` at a time; `on_done(index, outcome)` is called as each finishes.
pub fn run_all(list: &[Job], jobs: usize, mut on_done: impl FnMut(usize, &Outcome)) -> Vec<Outcome> {
    let mut outcomes: Vec<Option<Outcome>> = vec![None; list.len()];
    let mut pending = Vec::new();
    for (i, job) in list.iter().enumerate() {
        match complete(job) {
            Some(s) => {
                let o = Outcome::Skipped(s);
                on_done(i, &o);
                outcomes[i] = Some(o);
            }
            None => pending.push(i),
        }
    }
    let queue = Arc::new(Mutex::new(pending.into_iter()));
    let (tx, rx) = mpsc::channel();
    let list_arc: Arc<Vec<Job>> = Arc::new(list.to_vec());
    let workers: Vec<_> = (0..jobs.max(1))
        .map(|_| {
            let (queue, tx, list) = (queue.clone(), tx.clone(), list_arc.clone());
            std::thread::spawn(move || loop {
                let next = queue.lock().expect("queue lock").next();
                let Some(i) = next else { break };
                let o = match run_child(&list[i]) {
                    Ok(s) => Outcome::Trained(s),
                    Err(e) => Outcome::Failed(format!("{e:#}")),
                };
                if tx.send((i, o)).is_err() {
                    break;
                }
            })
        })
        .collect();
    drop(tx);
    for (i, o) in rx {
        on_done(i, &o);
        outcomes[i] = Some(o);
    }
    for w in workers {
        let _ = w.join();
    }
    outcomes.into_iter().map(|o| o.expect("every job reports")).collect()
}
