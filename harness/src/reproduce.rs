//! `pireward reproduce`: the paper's whole experiment in one command. It solves the optimal
//! baseline, trains every reward variant on every selected model for seeds `0..S-1` as child
//! `pireward train` processes (`J` at a time, so a crash stays contained and every run is
//! bit-identical to running it alone), then writes `report.md`, `table.csv` and the figures.
//!
//! Re-running is cheap and safe: a run directory whose `summary.json` carries this sweep's
//! config hash and episode count is skipped, one with only a checkpoint is resumed, and one that
//! holds a different configuration is refused before anything starts.

use std::fs;
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, ValueEnum};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use pireward::{optimal, Config, Env, EnvKind, RewardKind};
use serde_json::json;

use crate::report::{self, OptimalData, RunData, SweepData, SweepTiming};
use crate::train_cmd::{self, RunSpec};
use crate::{config, output};

/// Which models a sweep covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EnvChoice {
    /// Adaptive cruise control only.
    Acc,
    /// Lane change only.
    Lane,
    /// Both models.
    All,
}

impl EnvChoice {
    fn envs(self) -> Vec<EnvKind> {
        match self {
            EnvChoice::Acc => vec![EnvKind::Acc],
            EnvChoice::Lane => vec![EnvKind::Lane],
            EnvChoice::All => vec![EnvKind::Acc, EnvKind::Lane],
        }
    }
}

/// The reward variants in the paper's table order.
pub const VARIANTS: [RewardKind; 4] = [RewardKind::Qua, RewardKind::Pi1, RewardKind::Pi2, RewardKind::Abs];

/// Flags of `pireward reproduce`.
#[derive(Args, Debug)]
pub struct ReproduceArgs {
    /// Which models to run.
    #[arg(long, value_enum, default_value_t = EnvChoice::All)]
    pub env: EnvChoice,
    /// Number of seeds; runs use seeds 0..S-1.
    #[arg(long, default_value_t = 5)]
    pub seeds: u64,
    /// Training runs at a time (default: the available cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Sweep directory: runs/, optimal/, logs/, figures/, report.md, table.csv.
    #[arg(long, value_name = "DIR", default_value = "runs/reproduce")]
    pub out: PathBuf,
    /// Episode budget of every run (replaces train.episodes; default: each model's config).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Worker processes per run, passed to `pireward train --workers`.
    #[arg(long)]
    pub workers: Option<usize>,
    /// Override a configuration value of every run, e.g. `--set ddpg.critic_lr=3e-4`; prefix
    /// `acc:` or `lane:` to touch one model only (repeatable; passed to the train children).
    #[arg(long = "set", value_name = "[MODEL:]KEY=VALUE")]
    pub set: Vec<String>,
}

/// What has to happen to one run of the sweep.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Action {
    /// `summary.json` matches: nothing to do.
    Skip,
    /// A checkpoint of this configuration exists: `--resume`.
    Resume,
    /// Nothing usable there: train from scratch.
    Fresh,
}

/// One training run of the sweep.
struct PlannedRun {
    env: EnvKind,
    kind: RewardKind,
    seed: u64,
    name: String,
    dir: PathBuf,
    action: Action,
}

/// The overrides that apply to `env`: unprefixed ones, and those prefixed with its name.
fn overrides_for(env: EnvKind, set: &[String]) -> Vec<String> {
    set.iter()
        .filter_map(|s| match s.split_once(':') {
            Some((model, rest)) if !model.contains('=') => (model == env.name()).then(|| rest.to_string()),
            _ => Some(s.clone()),
        })
        .collect()
}

/// The resolved configuration of one model in this sweep (what every train child resolves too).
fn sweep_config(env: EnvKind, args: &ReproduceArgs) -> Result<Config> {
    let mut cfg = config::load(env, None, &overrides_for(env, &args.set))?;
    if let Some(e) = args.episodes {
        cfg.train.episodes = e;
    }
    cfg.validate().map_err(|e| anyhow!("command line: {e}"))?;
    Ok(cfg)
}

pub fn run_name(env: EnvKind, kind: RewardKind, seed: u64) -> String {
    format!("{}-{}-seed{seed}", env.name(), kind.name())
}

/// Read and parse a run directory's `summary.json`.
use crate::jobs::read_summary;

/// Decide what to do with one run directory; refuse one that holds another configuration.
fn plan_one(spec: &RunSpec) -> Result<Action> {
    let dir = &spec.out;
    let want = crate::checkpoint::hex(&spec.config_hash());
    let episodes = spec.cfg.train.episodes;
    let foreign = |what: &str, got: &str| {
        anyhow!(
            "{} holds a run of another configuration ({what} config hash {got}, this sweep's is {want}); remove it or choose another --out",
            dir.display()
        )
    };
    if dir.join("summary.json").exists() {
        let s = read_summary(dir)?;
        if s.config_hash != want {
            return Err(foreign("summary.json has", &s.config_hash));
        }
        if s.episodes == episodes {
            return Ok(Action::Skip);
        }
        if s.episodes > episodes {
            bail!(
                "{} holds a run of {} episodes but this sweep asks for {episodes}; remove it or choose another --out",
                dir.display(),
                s.episodes
            );
        }
    }
    let cfg_path = dir.join("config.toml");
    if cfg_path.exists() {
        let text = fs::read_to_string(&cfg_path).with_context(|| format!("cannot read {}", cfg_path.display()))?;
        let cfg = config::parse(&text, &cfg_path.display().to_string())?;
        let theirs = RunSpec { cfg, ..spec.clone() };
        let got = crate::checkpoint::hex(&theirs.config_hash());
        if got != want {
            return Err(foreign("config.toml has", &got));
        }
    }
    if train_cmd::checkpoint_path(dir).exists() {
        return Ok(Action::Resume);
    }
    if dir.exists() {
        // This sweep's own run, stopped before its first checkpoint: nothing in it is worth
        // keeping, and `train` refuses a directory that already holds a config.toml.
        fs::remove_dir_all(dir).with_context(|| format!("cannot clear the unfinished run {}", dir.display()))?;
    }
    Ok(Action::Fresh)
}

/// The error a sweep returns when Ctrl-C stopped it; `main` maps it to exit code 130.
#[derive(Debug, thiserror::Error)]
#[error("sweep interrupted: {done} of {total} runs complete; the running ones checkpointed; run the same command again to continue")]
pub struct SweepInterrupted {
    pub done: usize,
    pub total: usize,
}

/// A run being trained by a child process.
struct Running {
    index: usize,
    child: Child,
    bar: ProgressBar,
    reader: JoinHandle<()>,
    last_line: Arc<Mutex<String>>,
    log: PathBuf,
}

/// Pull "episode P/N" and what follows out of a train child's plain progress line.
fn parse_progress(line: &str) -> Option<(u64, String)> {
    let rest = &line[line.find("episode ")? + "episode ".len()..];
    let (num, tail) = rest.split_once('/')?;
    let p = num.trim().parse().ok()?;
    let tail = tail.split_once(' ').map_or("", |(_, t)| t);
    Some((p, tail.to_string()))
}

fn spawn(exe: &Path, run: &PlannedRun, args: &ReproduceArgs, episodes: u64, logs: &Path) -> Result<(Child, PathBuf)> {
    let mut cmd = Command::new(exe);
    cmd.arg("train")
        .args(["--env", run.env.name(), "--reward", run.kind.name()])
        .args(["--seed", &run.seed.to_string(), "--episodes", &episodes.to_string()])
        .arg("--out")
        .arg(&run.dir);
    for s in overrides_for(run.env, &args.set) {
        cmd.args(["--set", &s]);
    }
    if let Some(w) = args.workers {
        cmd.args(["--workers", &w.to_string()]);
    }
    if run.action == Action::Resume {
        cmd.arg("--resume");
    }
    let log = logs.join(format!("{}.log", run.name));
    let log_file = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .with_context(|| format!("cannot open {}", log.display()))?;
    cmd.stdin(Stdio::null()).stdout(Stdio::from(log_file)).stderr(Stdio::piped());
    let child = cmd.spawn().with_context(|| format!("cannot start {} train for {}", exe.display(), run.name))?;
    Ok((child, log))
}

/// Print a line above the bars (or plainly when stderr is not a terminal).
fn say(multi: &MultiProgress, tty: bool, msg: &str) {
    if tty {
        let _ = multi.println(msg);
    } else {
        eprintln!("{msg}");
    }
}

/// `pireward reproduce`.
pub fn run(args: ReproduceArgs) -> Result<()> {
    let started = Instant::now();
    if args.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    for s in &args.set {
        if let Some((model, _)) = s.split_once(':') {
            if !model.contains('=') && !matches!(model, "acc" | "lane") {
                bail!("--set {s}: unknown model prefix `{model}:` (allowed: acc:, lane:)");
            }
        }
    }
    let jobs = args.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())).max(1);
    let exe = std::env::current_exe().context("cannot locate the pireward binary")?;
    let out = &args.out;
    let envs = args.env.envs();
    let mut configs = Vec::new();
    for &env in &envs {
        configs.push((env, sweep_config(env, &args)?));
    }
    for sub in ["runs", "logs", "optimal", "figures"] {
        fs::create_dir_all(out.join(sub)).with_context(|| format!("cannot create {}", out.join(sub).display()))?;
    }

    // Plan every run first, so a foreign directory stops the sweep before anything starts.
    let mut plan = Vec::new();
    let mut refusals = Vec::new();
    for (env, cfg) in &configs {
        for kind in VARIANTS {
            for seed in 0..args.seeds {
                let name = run_name(*env, kind, seed);
                let dir = out.join("runs").join(&name);
                let spec = RunSpec { cfg: cfg.clone(), kind, seed, out: dir.clone() };
                match plan_one(&spec) {
                    Ok(action) => plan.push(PlannedRun { env: *env, kind, seed, name, dir, action }),
                    Err(e) => refusals.push(format!("{e:#}")),
                }
            }
        }
    }
    if !refusals.is_empty() {
        bail!("{}", refusals.join("\n"));
    }

    // The optimal baseline: deterministic and well under a second per problem.
    let mut optimal_data = Vec::new();
    for (env_kind, cfg) in &configs {
        let env = Env::from_config(cfg)?;
        for kind in [RewardKind::Qua, RewardKind::Abs] {
            let sol = optimal::solve(cfg, kind)
                .with_context(|| format!("optimal baseline for {} {}", env_kind.name(), kind.name()))?;
            let dir = out.join("optimal").join(format!("{}-{}", env_kind.name(), kind.name()));
            fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
            fs::write(dir.join("config.toml"), config::to_text(cfg))
                .with_context(|| format!("cannot write {}/config.toml", dir.display()))?;
            output::write_trajectory_csv(&dir.join("trajectory.csv"), &env, &sol.trajectory)?;
            output::write_actions(&dir.join("actions.csv"), &sol.actions)?;
            let m = &sol.metrics;
            output::write_json(
                &dir.join("metrics.json"),
                &json!({
                    "env": env_kind.name(), "reward": kind.name(), "episodic_reward": m.episodic_reward,
                    "training_return": m.training_return, "steady_state_error": m.steady_state_error,
                    "steady_state_error_tail": m.steady_state_error_tail, "rate_peak": m.rate_peak,
                    "rate_rms": m.rate_rms, "iterations": sol.iterations, "converged": sol.converged,
                }),
            )?;
            optimal_data.push(OptimalData {
                env: *env_kind,
                kind,
                metrics: sol.metrics,
                converged: sol.converged,
                traj: report::Series::from_trajectory(&env, &sol.trajectory),
            });
        }
    }

    let timing = schedule(&exe, &args, &configs, &plan, jobs)?;

    // Collect whatever is complete (a failed run is listed as missing) and write the outputs.
    let mut runs = Vec::new();
    let mut missing = Vec::new();
    for (env, cfg) in &configs {
        for p in plan.iter().filter(|p| p.env == *env) {
            match RunData::load(p.env, p.kind, p.seed, &p.dir, cfg.train.episodes) {
                Ok(r) => runs.push(r),
                Err(e) => missing.push(format!("{}: {e:#}", p.name)),
            }
        }
    }
    let sweep = SweepData {
        seeds: args.seeds,
        jobs,
        configs: configs.clone(),
        overrides: args.set.clone(),
        runs,
        optimal: optimal_data,
        missing: missing.clone(),
        timing: SweepTiming { wall_seconds: started.elapsed().as_secs_f64(), ..timing.clone() },
    };
    let figures = crate::figures::write_all(&sweep, &out.join("figures"))?;
    report::write_table_csv(&sweep, &out.join("table.csv"))?;
    report::write_report(&sweep, &figures, &out.join("report.md"))?;
    eprintln!(
        "reproduce: {} runs ({} trained, {} resumed, {} skipped, {} failed) in {:.1} s; report {}",
        plan.len(),
        timing.trained,
        timing.resumed,
        timing.skipped,
        timing.failed.len(),
        sweep.timing.wall_seconds,
        out.join("report.md").display()
    );
    if timing.interrupted {
        return Err(SweepInterrupted { done: sweep.runs.len(), total: plan.len() }.into());
    }
    if !timing.failed.is_empty() {
        bail!("{} run(s) failed:\n{}", timing.failed.len(), timing.failed.join("\n"));
    }
    if !missing.is_empty() {
        bail!("{} run(s) have no usable results:\n{}", missing.len(), missing.join("\n"));
    }
    Ok(())
}

/// Run the planned training runs, `jobs` child processes at a time, with one progress display.
fn schedule(
    exe: &Path,
    args: &ReproduceArgs,
    configs: &[(EnvKind, Config)],
    plan: &[PlannedRun],
    jobs: usize,
) -> Result<SweepTiming> {
    let logs = args.out.join("logs");
    let tty = std::io::stderr().is_terminal();
    let multi =
        MultiProgress::with_draw_target(if tty { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() });
    let total = plan.len() as u64;
    let main_bar = multi.add(ProgressBar::new(total));
    main_bar.set_style(
        ProgressStyle::with_template("reproduce [{bar:30}] {pos}/{len} runs  {elapsed_precise}  eta {eta}  {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let run_style = ProgressStyle::with_template("  {prefix:<22} [{bar:20}] {pos}/{len} episodes {elapsed} {msg}")
        .expect("valid template")
        .progress_chars("=> ");
    let episodes_of = |env: EnvKind| configs.iter().find(|(e, _)| *e == env).map_or(0, |(_, c)| c.train.episodes);

    let mut timing = SweepTiming::default();
    let mut pending: Vec<usize> = Vec::new();
    for (i, p) in plan.iter().enumerate() {
        if p.action == Action::Skip {
            timing.skipped += 1;
            main_bar.inc(1);
        } else {
            pending.push(i);
        }
    }
    if timing.skipped > 0 {
        say(&multi, tty, &format!("skipping {} complete run(s) with the same config hash", timing.skipped));
    }
    pending.reverse(); // pop() takes them in plan order
    train_cmd::install_sigint_handler();
    let mut running: Vec<Running> = Vec::new();
    let mut forwarded = false;
    while !pending.is_empty() || !running.is_empty() {
        if train_cmd::interrupted() {
            pending.clear();
            timing.interrupted = true;
            if !forwarded {
                // Children in the terminal's process group got the signal already; the others
                // (e.g. `kill -INT` of this process alone) learn it here. Twice is harmless.
                for r in &running {
                    // SAFETY: kill(2) with a pid of our own live child.
                    unsafe {
                        libc::kill(r.child.id() as libc::pid_t, libc::SIGINT);
                    }
                }
                forwarded = true;
            }
        }
        while running.len() < jobs {
            let Some(index) = pending.pop() else { break };
            let p = &plan[index];
            let episodes = episodes_of(p.env);
            let (mut child, log) = spawn(exe, p, args, episodes, &logs)?;
            let bar = multi.insert_before(&main_bar, ProgressBar::new(episodes));
            bar.set_style(run_style.clone());
            bar.set_prefix(p.name.clone());
            if p.action == Action::Resume {
                bar.set_message("(resuming)");
            }
            let stderr = child.stderr.take().expect("stderr is piped");
            let last_line = Arc::new(Mutex::new(String::new()));
            let reader = {
                let bar = bar.clone();
                let last_line = Arc::clone(&last_line);
                let log = log.clone();
                std::thread::spawn(move || {
                    let mut file = fs::OpenOptions::new().append(true).open(&log).ok();
                    for line in BufReader::new(stderr).lines() {
                        let Ok(line) = line else { break };
                        if let Some(f) = file.as_mut() {
                            let _ = writeln!(f, "{line}");
                        }
                        if let Some((pos, msg)) = parse_progress(&line) {
                            bar.set_position(pos);
                            bar.set_message(msg);
                        }
                        *last_line.lock().expect("no panics while holding the lock") = line;
                    }
                })
            };
            if p.action == Action::Resume {
                timing.resumed += 1;
            } else {
                timing.trained += 1;
            }
            running.push(Running { index, child, bar, reader, last_line, log });
        }
        let mut still = Vec::new();
        for mut r in running.drain(..) {
            match r.child.try_wait().context("waiting for a train child")? {
                None => still.push(r),
                Some(status) => finish_child(r, status, plan, &multi, &main_bar, tty, &mut timing),
            }
        }
        running = still;
        if !running.is_empty() {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    main_bar.finish_with_message(if timing.interrupted { "interrupted" } else { "done" });
    Ok(timing)
}

fn finish_child(
    mut r: Running,
    status: ExitStatus,
    plan: &[PlannedRun],
    multi: &MultiProgress,
    main_bar: &ProgressBar,
    tty: bool,
    timing: &mut SweepTiming,
) {
    let _ = r.child.wait();
    let _ = r.reader.join();
    let p = &plan[r.index];
    r.bar.finish_and_clear();
    multi.remove(&r.bar);
    let last = r.last_line.lock().map(|l| l.clone()).unwrap_or_default();
    if status.success() {
        main_bar.inc(1);
        let line = match read_summary(&p.dir) {
            Ok(s) => format!(
                "[{}/{}] {} done in {:.0} s: reward {:.4}, steady-state error {:.3e}, rate peak {:.3}",
                main_bar.position(),
                main_bar.length().unwrap_or(0),
                p.name,
                s.wall_seconds,
                s.episodic_reward,
                s.steady_state_error,
                s.rate_peak
            ),
            Err(e) => format!("{} finished but {e:#}", p.name),
        };
        say(multi, tty, &line);
    } else if status.code() == Some(130) {
        say(multi, tty, &format!("{} interrupted; checkpoint kept (log {})", p.name, r.log.display()));
    } else {
        let msg = format!("{} failed ({status}): {last} (log {})", p.name, r.log.display());
        say(multi, tty, &msg);
        timing.failed.push(msg);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_lines_parse() {
        let l = "acc qua seed 0: episode 10/200 reward -12.3456 steady-state error 1.234e-1";
        let (p, msg) = parse_progress(l).unwrap();
        assert_eq!(p, 10);
        assert_eq!(msg, "reward -12.3456 steady-state error 1.234e-1");
        assert!(parse_progress("error: something").is_none());
    }

    #[test]
    fn model_prefixed_overrides() {
        let set = vec!["ddpg.actor_lr=1e-4".to_string(), "acc:ddpg.batch_size=64".to_string()];
        assert_eq!(overrides_for(EnvKind::Acc, &set), vec!["ddpg.actor_lr=1e-4", "ddpg.batch_size=64"]);
        assert_eq!(overrides_for(EnvKind::Lane, &set), vec!["ddpg.actor_lr=1e-4"]);
        // A colon inside a value does not make a prefix.
        let odd = vec!["x=a:b".to_string()];
        assert_eq!(overrides_for(EnvKind::Lane, &odd), odd);
    }
}
