//! Running one training run into a run directory: fresh or resumed from its checkpoint,
//! checkpoints every `checkpoint_every` episodes and on Ctrl-C, then the outputs
//! (`config.toml`, `summary.json`, `curve.csv`, `trajectory.csv`, `checkpoint.bin`).

use std::fs;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use pireward::train::{evaluate, RoundEvents, Stepper, Trainer};
use pireward::{Config, Env, Metrics, RewardKind};
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::checkpoint;

/// Set by the SIGINT handler; the training loop checks it between rounds.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_sigint(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Route SIGINT to the flag: the current round finishes, a checkpoint is written, exit 130.
pub fn install_sigint_handler() {
    let handler: extern "C" fn(libc::c_int) = on_sigint;
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, handler as libc::sighandler_t);
    }
}

pub fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

/// The error a run returns when Ctrl-C stopped it; `main` maps it to exit code 130.
#[derive(Debug, thiserror::Error)]
#[error(
    "interrupted after round {round} ({episodes} episodes); checkpoint written to {checkpoint}; continue with --resume"
)]
pub struct Interrupted {
    pub round: u64,
    pub episodes: u64,
    pub checkpoint: String,
}

/// Everything that defines one run.
#[derive(Clone, Debug)]
pub struct RunSpec {
    pub cfg: Config,
    pub kind: RewardKind,
    pub seed: u64,
    pub out: PathBuf,
}

impl RunSpec {
    /// SHA-256 over what a run is a function of: the canonical config text, the reward variant
    /// and the seed. The episode budget is left out (so `--resume` may extend a run) unless a
    /// learning-rate or noise schedule or the PI-weight curriculum is on: they are laid over the
    /// budget, so a run with another budget is another run.
    pub fn config_hash(&self) -> [u8; 32] {
        let mut c = self.cfg.clone();
        if !c.schedules_follow_budget() {
            c.train.episodes = 0;
        }
        let mut h = Sha256::new();
        h.update(crate::config::to_text(&c).as_bytes());
        h.update(self.kind.name().as_bytes());
        h.update(self.seed.to_le_bytes());
        h.finalize().into()
    }
}

/// A per-round progress callback.
pub type RoundCallback = Box<dyn FnMut(&Trainer, &RoundEvents)>;

/// How a run reports progress.
#[allow(dead_code)] // `Silent` and `Callback` are for library callers (sweeps), not `pireward train`
pub enum Progress {
    /// An indicatif bar on stderr (when stderr is a terminal), else plain lines.
    Auto,
    /// Nothing (the caller shows its own progress).
    Silent,
    /// Call back after every round.
    Callback(RoundCallback),
}

/// `summary.json`.
#[derive(Clone, Debug, Serialize, serde::Deserialize, PartialEq)]
pub struct Summary {
    pub env: String,
    pub reward: String,
    pub learner: String,
    pub seed: u64,
    pub episodes: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub rounds: u64,
    /// Metrics of the final policy's deterministic evaluation.
    pub steady_state_error: f64,
    pub steady_state_error_tail: f64,
    pub episodic_reward: f64,
    pub training_return: f64,
    pub rate_peak: f64,
    pub rate_rms: f64,
    /// The best evaluated policy (by base episodic reward), if any evaluation ran.
    pub best_episode: Option<u64>,
    pub best: Option<Metrics>,
    pub params_digest: String,
    pub curve_digest: String,
    pub config_hash: String,
    /// Wall time of this invocation (the only non-deterministic fields, with the next).
    pub wall_seconds: f64,
    pub updates_per_second: f64,
}

/// Write `curve.csv`: one row per evaluation.
pub fn write_curve_csv(path: &Path, trainer: &Trainer) -> Result<()> {
    let mut s = String::from(
        "episode,env_steps,steady_state_error,steady_state_error_tail,episodic_reward,training_return,rate_peak,rate_rms\n",
    );
    for p in &trainer.curve {
        let m = &p.metrics;
        s.push_str(&format!(
            "{},{},{:e},{:e},{:e},{:e},{:e},{:e}\n",
            p.episode,
            p.env_steps,
            m.steady_state_error,
            m.steady_state_error_tail,
            m.episodic_reward,
            m.training_return,
            m.rate_peak,
            m.rate_rms
        ));
    }
    fs::write(path, s).with_context(|| format!("cannot write {}", path.display()))
}

pub fn checkpoint_path(dir: &Path) -> PathBuf {
    dir.join("checkpoint.bin")
}

/// Load a run directory's checkpoint for `spec` (the hash must match).
pub fn load_checkpoint(spec: &RunSpec) -> Result<Trainer> {
    let path = checkpoint_path(&spec.out);
    let bytes = fs::read(&path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    checkpoint::decode(&bytes, &spec.config_hash(), &path)
}

fn save_checkpoint(spec: &RunSpec, trainer: &Trainer) -> Result<()> {
    let bytes = checkpoint::encode(trainer, &spec.config_hash())?;
    checkpoint::write_atomic(&checkpoint_path(&spec.out), &bytes)
}

/// Records whether the stepper itself failed (as opposed to the learner's own checks).
struct Watched<'a> {
    inner: &'a mut dyn Stepper,
    failed: bool,
}

impl Stepper for Watched<'_> {
    fn step_round(
        &mut self,
        cmd: &pireward::train::RoundCommand,
        actor: &pireward::nn::Mlp,
        out: &mut pireward::train::RoundOutput,
    ) -> pireward::Result<()> {
        let r = self.inner.step_round(cmd, actor, out);
        self.failed = r.is_err();
        r
    }
}

/// Something that makes the stepper of a run (in-process, or worker processes).
pub type StepperFactory<'a> = &'a mut dyn FnMut(&RunSpec, &Env, &Trainer) -> Result<Box<dyn Stepper>>;

/// Train `spec` to its episode budget. `resume` continues from the directory's checkpoint;
/// without it a directory that already holds a run is refused.
pub fn run(spec: &RunSpec, resume: bool, progress: Progress, make_stepper: StepperFactory) -> Result<Summary> {
    let started = Instant::now();
    let cfg = &spec.cfg;
    let env = Env::from_config(cfg)?;
    let dir = &spec.out;
    let mut trainer = if resume {
        if !checkpoint_path(dir).exists() {
            bail!("--resume: {} holds no checkpoint.bin to resume from", dir.display());
        }
        load_checkpoint(spec)?
    } else {
        if checkpoint_path(dir).exists() || dir.join("config.toml").exists() {
            bail!("{} already holds a run; pass --resume to continue it, or choose another --out", dir.display());
        }
        fs::create_dir_all(dir).with_context(|| format!("cannot create run directory {}", dir.display()))?;
        Trainer::new(cfg, &env, spec.kind, spec.seed)
    };
    if trainer.kind != spec.kind || trainer.seed != spec.seed {
        bail!(
            "checkpoint in {} is for reward {} seed {}, not {} seed {}",
            dir.display(),
            trainer.kind.name(),
            trainer.seed,
            spec.kind.name(),
            spec.seed
        );
    }
    fs::write(dir.join("config.toml"), crate::config::to_text(cfg))
        .with_context(|| format!("cannot write {}/config.toml", dir.display()))?;
    let mut stepper = make_stepper(spec, &env, &trainer)?;
    let updates_before = trainer.learner.updates;

    let bar = match progress {
        Progress::Auto if std::io::stderr().is_terminal() => {
            let b = indicatif::ProgressBar::new(cfg.train.episodes);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix} [{bar:30}] {pos}/{len} episodes {elapsed_precise} eta {eta} {msg}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            b.set_prefix(format!("{} {} seed {}", cfg.env().name(), spec.kind.name(), spec.seed));
            b.set_position(trainer.episodes_done);
            Some(b)
        }
        _ => None,
    };
    let plain_lines = matches!(progress, Progress::Auto) && bar.is_none();
    let mut callback = match progress {
        Progress::Callback(f) => Some(f),
        _ => None,
    };

    while !trainer.is_done(cfg) {
        let mut watched = Watched { inner: stepper.as_mut(), failed: false };
        let events = match trainer.run_round(cfg, &env, &mut watched) {
            Ok(e) => e,
            // The stepper runs before `run_round` changes anything, so the trainer still holds
            // the last completed round: that is the checkpoint to resume from.
            Err(e) if watched.failed => {
                save_checkpoint(spec, &trainer)?;
                drop(stepper);
                if let Some(b) = &bar {
                    b.abandon();
                }
                bail!(
                    "training {}: {e}; checkpoint of the last complete round ({} rounds, {} episodes) written to {}; \
                     continue with --resume",
                    dir.display(),
                    trainer.round,
                    trainer.episodes_done,
                    checkpoint_path(dir).display()
                );
            }
            Err(e) => return Err(e).with_context(|| format!("training {}", dir.display())),
        };
        if let Some(b) = &bar {
            b.set_position(trainer.episodes_done.min(cfg.train.episodes));
            if let Some(p) = &events.evaluation {
                b.set_message(format!(
                    "eval: reward {:.3} sse {:.2e}",
                    p.metrics.episodic_reward, p.metrics.steady_state_error
                ));
            }
        }
        if plain_lines {
            if let Some(p) = &events.evaluation {
                eprintln!(
                    "{} {} seed {}: episode {}/{} reward {:.4} steady-state error {:.3e}",
                    cfg.env().name(),
                    spec.kind.name(),
                    spec.seed,
                    p.episode,
                    cfg.train.episodes,
                    p.metrics.episodic_reward,
                    p.metrics.steady_state_error
                );
            }
        }
        if let Some(f) = callback.as_mut() {
            f(&trainer, &events);
        }
        if events.checkpoint_due {
            save_checkpoint(spec, &trainer)?;
        }
        if interrupted() {
            save_checkpoint(spec, &trainer)?;
            if let Some(b) = &bar {
                b.abandon();
            }
            return Err(Interrupted {
                round: trainer.round,
                episodes: trainer.episodes_done,
                checkpoint: checkpoint_path(dir).display().to_string(),
            }
            .into());
        }
    }
    if let Some(b) = &bar {
        b.finish();
    }
    stepper.finish();
    save_checkpoint(spec, &trainer)?;
    finish(spec, &env, &trainer, started.elapsed().as_secs_f64(), trainer.learner.updates - updates_before)
}

/// Evaluate the final (and best) policy and write the run's output files.
fn finish(spec: &RunSpec, env: &Env, trainer: &Trainer, wall_seconds: f64, updates_now: u64) -> Result<Summary> {
    let cfg = &spec.cfg;
    let dir = &spec.out;
    let (traj, m) = evaluate(cfg, env, spec.kind, &trainer.learner.actor);
    crate::output::write_trajectory_csv(&dir.join("trajectory.csv"), env, &traj)?;
    if trainer.best.is_some() {
        let (best_traj, _) = evaluate(cfg, env, spec.kind, &trainer.best_actor());
        crate::output::write_trajectory_csv(&dir.join("trajectory_best.csv"), env, &best_traj)?;
    }
    write_curve_csv(&dir.join("curve.csv"), trainer)?;
    let summary = Summary {
        env: cfg.env().name().into(),
        reward: spec.kind.name().into(),
        learner: format!("{:?}", cfg.ddpg.learner).to_lowercase(),
        seed: spec.seed,
        episodes: trainer.episodes_done,
        env_steps: trainer.env_steps,
        updates: trainer.learner.updates,
        rounds: trainer.round,
        steady_state_error: m.steady_state_error,
        steady_state_error_tail: m.steady_state_error_tail,
        episodic_reward: m.episodic_reward,
        training_return: m.training_return,
        rate_peak: m.rate_peak,
        rate_rms: m.rate_rms,
        best_episode: trainer.best.as_ref().map(|b| b.episode),
        best: trainer.best.as_ref().map(|b| b.metrics),
        params_digest: trainer.params_digest(),
        curve_digest: trainer.curve_digest(),
        config_hash: checkpoint::hex(&spec.config_hash()),
        wall_seconds,
        updates_per_second: if wall_seconds > 0.0 { updates_now as f64 / wall_seconds } else { 0.0 },
    };
    let json = serde_json::to_string_pretty(&summary).expect("a summary serialises");
    fs::write(dir.join("summary.json"), json + "\n")
        .with_context(|| format!("cannot write {}/summary.json", dir.display()))?;
    Ok(summary)
}

/// The in-process stepper factory.
pub fn local_stepper(spec: &RunSpec, env: &Env, trainer: &Trainer) -> Result<Box<dyn Stepper>> {
    Ok(Box::new(trainer.local_stepper(&spec.cfg, env)))
}

/// `pireward eval --run DIR`: the run's own config (DIR/config.toml) and its checkpoint.
pub fn eval_command(dir: &Path, best: bool, json: bool) -> Result<()> {
    let cfg_path = dir.join("config.toml");
    let text = fs::read_to_string(&cfg_path)
        .with_context(|| format!("cannot read {} (is {} a run directory?)", cfg_path.display(), dir.display()))?;
    let cfg = crate::config::parse(&text, &cfg_path.display().to_string())?;
    let path = checkpoint_path(dir);
    let bytes = fs::read(&path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    // The hash needs the reward and seed, which the checkpoint holds: decode without the
    // config check first, then verify against the hash they imply.
    let probe = checkpoint::decode_unchecked(&bytes, &path)?;
    let spec = RunSpec { cfg, kind: probe.kind, seed: probe.seed, out: dir.to_path_buf() };
    let trainer = checkpoint::decode(&bytes, &spec.config_hash(), &path)?;
    let env = Env::from_config(&spec.cfg)?;
    let actor = if best { trainer.best_actor() } else { trainer.learner.actor.clone() };
    let (_, m) = evaluate(&spec.cfg, &env, spec.kind, &actor);
    let which = if best { "best" } else { "final" };
    if json {
        let v = serde_json::json!({
            "env": spec.cfg.env().name(), "reward": spec.kind.name(), "seed": spec.seed, "policy": which,
            "episodes": trainer.episodes_done, "steady_state_error": m.steady_state_error,
            "steady_state_error_tail": m.steady_state_error_tail, "episodic_reward": m.episodic_reward,
            "training_return": m.training_return, "rate_peak": m.rate_peak, "rate_rms": m.rate_rms,
        });
        println!("{v}");
    } else {
        println!(
            "{} {} seed {} ({which} policy, {} episodes): episodic reward {:.6}, steady-state error {:.3e} (tail {:.3e}), training return {:.6}, rate peak {:.4}, rate rms {:.4}",
            spec.cfg.env().name(), spec.kind.name(), spec.seed, trainer.episodes_done, m.episodic_reward,
            m.steady_state_error, m.steady_state_error_tail, m.training_return, m.rate_peak, m.rate_rms
        );
    }
    Ok(())
}
