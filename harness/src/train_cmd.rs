//! `pireward train` and `pireward eval`: one training run into its run directory (fresh, or
//! resumed from its checkpoint), checkpoints every `checkpoint_every_steps` environment steps and when SIGINT or
//! SIGTERM asks to stop, then the outputs (`config.toml`, `summary.json`, `curve.csv`,
//! `trajectory.csv`, `checkpoint.bin`); and the re-evaluation of a finished run's checkpoint.
//!
//! The learner's precision (`ddpg.precision`) is dispatched here, once per command: the training
//! loop and everything below it are generic over `F` (`pireward::nn::Float`).

use std::fs;
use std::io::IsTerminal;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use pireward::config::Precision;
use pireward::nn::Float;
use pireward::train::{evaluate, Stepper, Trainer};
use pireward::Env;

use crate::checkpoint;
use crate::cli::{EvalArgs, TrainArgs};
use crate::rundir::{self, Interrupted, RunSpec, Summary};
use crate::scheduler::{self, Action};

/// How a run reports progress.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Progress {
    /// An indicatif bar on stderr (when stderr is a terminal), else plain lines.
    Auto,
    /// Nothing (the caller shows its own progress).
    Silent,
}

/// Records whether the stepper itself failed (as opposed to the learner's own checks).
struct Watched<'a, F: Float> {
    inner: &'a mut dyn Stepper<F>,
    failed: bool,
}

impl<F: Float> Stepper<F> for Watched<'_, F> {
    fn step_round(
        &mut self,
        cmd: &pireward::train::RoundCommand,
        actor: &pireward::nn::Mlp<F>,
        out: &mut pireward::train::RoundOutput,
    ) -> pireward::Result<()> {
        let r = self.inner.step_round(cmd, actor, out);
        self.failed = r.is_err();
        r
    }
}

/// `pireward train`.
pub fn command(args: &TrainArgs) -> Result<()> {
    let spec = args.resolve()?;
    crate::mp::check_worker_count(args.workers, spec.cfg())?;
    let resume = if args.if_needed {
        match if_needed(&spec)? {
            Some(resume) => resume,
            None => return Ok(()),
        }
    } else {
        args.resume
    };
    rundir::install_stop_handlers()?;
    let workers = args.workers;
    let resume = match &args.init_from {
        Some(source) => {
            if args.resume || args.if_needed {
                bail!("--init-from starts a fresh run; it cannot be combined with --resume or --if-needed");
            }
            warm_start(&spec, source)?;
            // The warm-started round-0 checkpoint is now the run's; training continues from it.
            true
        }
        None => resume,
    };
    let s = run(&spec, resume, Progress::Auto, Stepping::Workers(workers))?;
    let m = &s.metrics;
    println!(
        "{} {} seed {}: {} environment steps ({} episodes), {} updates in {:.1} s; final reward {:.4}, steady-state error {:.3e}, rate peak after transient {:.3}; best {}",
        s.env,
        s.reward,
        s.seed,
        s.env_steps,
        s.episodes,
        s.updates,
        s.wall_seconds,
        m.episodic_reward,
        m.steady_state_error,
        m.rate_peak_after_transient,
        s.best.map(|b| format!("reward {:.4} sse {:.3e}", b.episodic_reward, b.steady_state_error)).unwrap_or_else(|| "none".into())
    );
    println!("params_digest {}\ncurve_digest  {}", s.params_digest, s.curve_digest);
    Ok(())
}

/// `train --if-needed`: what the run directory still needs, by the plan's own rule
/// ([`scheduler::decide`]): `None` when it holds this run complete (said on stdout), else
/// whether to resume. A directory to start afresh is cleared first, but only if it holds a run
/// (a `config.toml`) or nothing: `--out` naming some other directory must not empty it.
fn if_needed(spec: &RunSpec) -> Result<Option<bool>> {
    let dir = spec.dir();
    match scheduler::decide(spec)? {
        Action::Skip => {
            let s = rundir::read_summary(dir)?;
            println!("{} is already complete ({} episodes): nothing to do", dir.display(), s.episodes);
            println!("params_digest {}\ncurve_digest  {}", s.params_digest, s.curve_digest);
            Ok(None)
        }
        Action::Resume => Ok(Some(true)),
        Action::Fresh => {
            if dir.exists() {
                let empty =
                    fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))?.next().is_none();
                if !empty && !dir.join("config.toml").exists() {
                    bail!("{} holds files but no pireward run (no config.toml); choose another --out", dir.display());
                }
                fs::remove_dir_all(dir)
                    .with_context(|| format!("cannot clear the unfinished run {}", dir.display()))?;
            }
            Ok(Some(false))
        }
    }
}

/// `--init-from SOURCE` (docs/spec.md §8.1 f): a fresh run of `spec` whose networks are those of
/// the finished run in `SOURCE`, written as the run directory's round-0 checkpoint, with the
/// provenance in `init_from.json` (the source's directory, reward, seed, budget and digests).
fn warm_start(spec: &RunSpec, source: &std::path::Path) -> Result<()> {
    let dir = spec.dir();
    if spec.checkpoint_path().exists() || dir.join("config.toml").exists() {
        bail!("{} already holds a run; --init-from starts a fresh one, choose another --out", dir.display());
    }
    let src_cfg = crate::config::read_run_config(source).context("--init-from")?;
    let path = rundir::checkpoint_path(source);
    let bytes = fs::read(&path).with_context(|| format!("--init-from: cannot read checkpoint {}", path.display()))?;
    let (kind, seed) = checkpoint::probe(&bytes, &path)?;
    let src_spec = RunSpec::new(src_cfg, kind, seed, source.to_path_buf());
    // Source and run may differ in precision: four monomorphic cases.
    match (spec.cfg().ddpg.precision, src_spec.cfg().ddpg.precision) {
        (Precision::F64, Precision::F64) => warm_start_as::<f64, f64>(spec, &src_spec, &bytes),
        (Precision::F64, Precision::F32) => warm_start_as::<f64, f32>(spec, &src_spec, &bytes),
        (Precision::F32, Precision::F64) => warm_start_as::<f32, f64>(spec, &src_spec, &bytes),
        (Precision::F32, Precision::F32) => warm_start_as::<f32, f32>(spec, &src_spec, &bytes),
    }
}

/// [`warm_start`] for a run of precision `F` from a source of precision `G`.
fn warm_start_as<F: Float, G: Float>(spec: &RunSpec, src_spec: &RunSpec, bytes: &[u8]) -> Result<()> {
    let (dir, source, path) = (spec.dir(), src_spec.dir(), src_spec.checkpoint_path());
    let src = checkpoint::decode::<G>(bytes, &src_spec.config_hash(), &path)?;
    let src_cfg = src_spec.cfg();
    if src_cfg.env() != spec.cfg().env() {
        bail!(
            "--init-from {}: the source is a run of `{}`, this run is of `{}`",
            source.display(),
            src_cfg.env().name(),
            spec.cfg().env().name()
        );
    }
    if !src.is_done(src_cfg) {
        bail!(
            "--init-from {}: the run is not finished ({} of {} environment steps); finish it with --resume first",
            source.display(),
            src.env_steps,
            src_cfg.train.env_steps
        );
    }
    let env = Env::from_config(spec.cfg())?;
    let mut trainer = Trainer::<F>::new(spec.cfg(), &env, spec.kind(), spec.seed());
    trainer.warm_start_from(&src.learner).with_context(|| format!("--init-from {}", source.display()))?;
    fs::create_dir_all(dir).with_context(|| format!("cannot create run directory {}", dir.display()))?;
    let provenance = serde_json::json!({
        "source": source.display().to_string(),
        "source_reward": src.kind.name(),
        "source_seed": src.seed,
        "source_episodes": src.episodes_done,
        "source_env_steps": src.env_steps,
        "source_updates": src.learner.updates,
        "source_params_digest": src.params_digest(),
        "source_config_hash": src_spec.config_hash_hex(),
        "kept": "actor, critic(s), their targets (and PopArt statistics); replay, Adam moments, streams and counters are fresh",
    });
    let text = serde_json::to_string_pretty(&provenance).expect("json serialises") + "\n";
    fs::write(dir.join("init_from.json"), text)
        .with_context(|| format!("cannot write {}/init_from.json", dir.display()))?;
    spec.save_checkpoint(&trainer)
}

/// Who steps a run's environments.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stepping {
    /// This many worker processes (0: in this process; `mp::stepper`).
    Workers(usize),
    /// In this process, failing as a stepper failure when round `R` is due (the run then keeps
    /// its last checkpoint and the error names [`STOPPED_ON_PURPOSE`]): `verify` stops a run whose
    /// budget it cannot halve this way.
    InProcessStoppingAt(u64),
}

/// What the error of a [`Stepping::InProcessStoppingAt`] run says.
pub const STOPPED_ON_PURPOSE: &str = "verify: stopped on purpose";

/// In-process stepping that fails at round `stop_round`.
struct StopAt<F: Float> {
    inner: Box<dyn Stepper<F>>,
    stop_round: u64,
}

impl<F: Float> Stepper<F> for StopAt<F> {
    fn step_round(
        &mut self,
        cmd: &pireward::train::RoundCommand,
        actor: &pireward::nn::Mlp<F>,
        out: &mut pireward::train::RoundOutput,
    ) -> pireward::Result<()> {
        if cmd.round >= self.stop_round {
            return Err(pireward::Error::Stepper(format!("{STOPPED_ON_PURPOSE} at round {}", cmd.round)));
        }
        self.inner.step_round(cmd, actor, out)
    }
}

/// Train `spec` to its step budget (`train.env_steps`). `resume` continues from the directory's checkpoint;
/// without it a directory that already holds a run is refused. The learner's precision is
/// `ddpg.precision`'s.
pub fn run(spec: &RunSpec, resume: bool, progress: Progress, stepping: Stepping) -> Result<Summary> {
    match spec.cfg().ddpg.precision {
        Precision::F64 => run_as::<f64>(spec, resume, progress, stepping),
        Precision::F32 => run_as::<f32>(spec, resume, progress, stepping),
    }
}

/// [`run`] with a learner of precision `F`.
fn run_as<F: Float>(spec: &RunSpec, resume: bool, progress: Progress, stepping: Stepping) -> Result<Summary> {
    let started = Instant::now();
    let cfg = spec.cfg();
    let env = Env::from_config(cfg)?;
    let dir = spec.dir();
    let mut trainer = if resume {
        if !spec.checkpoint_path().exists() {
            bail!("--resume: {} holds no checkpoint.bin to resume from", dir.display());
        }
        spec.load_checkpoint::<F>()?
    } else {
        if spec.checkpoint_path().exists() || dir.join("config.toml").exists() {
            bail!("{} already holds a run; pass --resume to continue it, or choose another --out", dir.display());
        }
        fs::create_dir_all(dir).with_context(|| format!("cannot create run directory {}", dir.display()))?;
        Trainer::<F>::new(cfg, &env, spec.kind(), spec.seed())
    };
    if trainer.kind != spec.kind() || trainer.seed != spec.seed() {
        bail!(
            "checkpoint in {} is for reward {} seed {}, not {} seed {}",
            dir.display(),
            trainer.kind.name(),
            trainer.seed,
            spec.kind().name(),
            spec.seed()
        );
    }
    // Atomic, like summary.json: a planner reading the directory meanwhile sees all or nothing.
    checkpoint::write_atomic(&dir.join("config.toml"), crate::config::to_text(cfg).as_bytes())?;
    let mut stepper: Box<dyn Stepper<F>> = match stepping {
        Stepping::Workers(workers) => crate::mp::stepper(workers, cfg, dir, &env, &trainer)?,
        Stepping::InProcessStoppingAt(stop_round) => {
            Box::new(StopAt { inner: Box::new(trainer.local_stepper(cfg, &env)), stop_round })
        }
    };
    let updates_before = trainer.learner.updates;
    let label = format!("{} {} seed {}", cfg.env().name(), spec.kind().name(), spec.seed());

    let bar = (progress == Progress::Auto && std::io::stderr().is_terminal()).then(|| {
        let b = indicatif::ProgressBar::new(cfg.train.env_steps);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} steps {elapsed_precise} eta {eta} {msg}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        b.set_prefix(label.clone());
        b.set_position(trainer.env_steps.min(cfg.train.env_steps));
        b
    });
    let plain_lines = progress == Progress::Auto && bar.is_none();

    while !trainer.is_done(cfg) {
        let mut watched = Watched { inner: stepper.as_mut(), failed: false };
        let events = match trainer.run_round(cfg, &env, &mut watched) {
            Ok(e) => e,
            // The stepper runs before `run_round` changes anything, so the trainer still holds
            // the last completed round: that is the checkpoint to resume from.
            Err(e) if watched.failed => {
                spec.save_checkpoint(&trainer)?;
                drop(stepper);
                if let Some(b) = &bar {
                    b.abandon();
                }
                bail!(
                    "training {}: {e}; checkpoint of the last complete round ({} rounds, {} environment steps) written to {}; \
                     continue with --resume",
                    dir.display(),
                    trainer.round,
                    trainer.env_steps,
                    spec.checkpoint_path().display()
                );
            }
            Err(e) => return Err(e).with_context(|| format!("training {}", dir.display())),
        };
        if let Some(p) = &events.evaluation {
            if let Some(b) = &bar {
                b.set_message(format!(
                    "eval: reward {:.3} sse {:.2e}",
                    p.metrics.episodic_reward, p.metrics.steady_state_error
                ));
            }
            // The scheduler reads these lines from a child's stderr (`scheduler::parse_progress`).
            if plain_lines {
                eprintln!(
                    "{label}: step {}/{} episode {} reward {:.4} steady-state error {:.3e}",
                    p.env_steps,
                    cfg.train.env_steps,
                    p.episode,
                    p.metrics.episodic_reward,
                    p.metrics.steady_state_error
                );
            }
        }
        if let Some(b) = &bar {
            b.set_position(trainer.env_steps.min(cfg.train.env_steps));
        }
        if events.checkpoint_due {
            spec.save_checkpoint(&trainer)?;
        }
        if let Some(signal) = rundir::stop_requested() {
            spec.save_checkpoint(&trainer)?;
            if let Some(b) = &bar {
                b.abandon();
            }
            return Err(Interrupted {
                signal,
                round: trainer.round,
                env_steps: trainer.env_steps,
                episodes: trainer.episodes_done,
                checkpoint: spec.checkpoint_path().display().to_string(),
            }
            .into());
        }
    }
    if let Some(b) = &bar {
        b.finish();
    }
    stepper.finish();
    spec.save_checkpoint(&trainer)?;
    finish(spec, &env, &trainer, started.elapsed().as_secs_f64(), trainer.learner.updates - updates_before)
}

/// Evaluate the final (and best) policy and write the run's output files.
fn finish<F: Float>(
    spec: &RunSpec,
    env: &Env,
    trainer: &Trainer<F>,
    wall_seconds: f64,
    updates_now: u64,
) -> Result<Summary> {
    let cfg = spec.cfg();
    let dir = spec.dir();
    let (traj, metrics) = evaluate(cfg, env, spec.kind(), &trainer.learner.actor);
    crate::output::write_trajectory_csv(&dir.join("trajectory.csv"), env, &traj)?;
    if trainer.best.is_some() {
        let (best_traj, _) = evaluate(cfg, env, spec.kind(), &trainer.best_actor());
        crate::output::write_trajectory_csv(&dir.join("trajectory_best.csv"), env, &best_traj)?;
    }
    rundir::write_curve_csv(&dir.join("curve.csv"), &trainer.curve)?;
    let average = match trainer.average_actor() {
        Some(actor) => {
            let (avg_traj, m) = evaluate(cfg, env, spec.kind(), &actor);
            crate::output::write_trajectory_csv(&dir.join("trajectory_average.csv"), env, &avg_traj)?;
            Some(m)
        }
        None => None,
    };
    let summary = Summary {
        env: cfg.env().name().into(),
        reward: spec.kind().name().into(),
        learner: format!("{:?}", cfg.ddpg.learner).to_lowercase(),
        seed: spec.seed(),
        episodes: trainer.episodes_done,
        env_steps_budget: cfg.train.env_steps,
        env_steps: trainer.env_steps,
        updates: trainer.learner.updates,
        rounds: trainer.round,
        metrics,
        best_episode: trainer.best.as_ref().map(|b| b.episode),
        best: trainer.best.as_ref().map(|b| b.metrics),
        average,
        params_digest: trainer.params_digest(),
        curve_digest: trainer.curve_digest(),
        config_hash: spec.config_hash_hex(),
        wall_seconds,
        updates_per_second: if wall_seconds > 0.0 { updates_now as f64 / wall_seconds } else { 0.0 },
    };
    rundir::write_summary(dir, &summary)?;
    Ok(summary)
}

/// `pireward eval --run DIR`: the run's own config (DIR/config.toml) and its checkpoint.
pub fn eval_command(a: &EvalArgs) -> Result<()> {
    let dir = &a.run;
    let cfg = crate::config::read_run_config(dir)?;
    let path = rundir::checkpoint_path(dir);
    let bytes = fs::read(&path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    // The hash needs the reward and seed, which the checkpoint holds: read them without the
    // config check first, then decode against the hash they imply.
    let (kind, seed) = checkpoint::probe(&bytes, &path)?;
    let spec = RunSpec::new(cfg, kind, seed, dir.to_path_buf());
    match spec.cfg().ddpg.precision {
        Precision::F64 => eval_as::<f64>(a, &spec, &bytes),
        Precision::F32 => eval_as::<f32>(a, &spec, &bytes),
    }
}

/// [`eval_command`] for a checkpoint of precision `F`.
fn eval_as<F: Float>(a: &EvalArgs, spec: &RunSpec, bytes: &[u8]) -> Result<()> {
    let path = spec.checkpoint_path();
    let trainer = checkpoint::decode::<F>(bytes, &spec.config_hash(), &path)?;
    let env = Env::from_config(spec.cfg())?;
    let (actor, which) = if a.best {
        (trainer.best_actor(), "best")
    } else if a.target {
        (trainer.learner.actor_target.clone(), "target")
    } else if a.average {
        let actor = trainer.average_actor().ok_or_else(|| {
            anyhow::anyhow!(
                "{}: the run kept no average of the actor (train.actor_average_rate is 0 in its config.toml)",
                spec.dir().display()
            )
        })?;
        (actor, "average")
    } else {
        (trainer.learner.actor.clone(), "final")
    };
    let (_, m) = evaluate(spec.cfg(), &env, spec.kind(), &actor);
    let (env_name, reward) = (spec.cfg().env().name(), spec.kind().name());
    if a.json {
        let mut v = serde_json::json!({
            "env": env_name, "reward": reward, "seed": spec.seed(), "policy": which,
            "episodes": trainer.episodes_done, "env_steps": trainer.env_steps,
        });
        crate::output::add_metrics(&mut v, &m);
        println!("{v}");
    } else {
        println!(
            "{env_name} {reward} seed {} ({which} policy, {} environment steps): episodic reward {:.6}, steady-state error {:.3e} (tail {:.3e}), training return {:.6}, rate peak {:.4}, rate rms {:.4}",
            spec.seed(), trainer.env_steps, m.episodic_reward,
            m.steady_state_error, m.steady_state_error_tail, m.training_return, m.rate_peak, m.rate_rms
        );
    }
    Ok(())
}
