//! The worker process of multi-process training, `pireward train-worker` (hidden): joins the
//! learner's run, builds a `LocalStepper` for its share of the environments from the snapshots
//! of the first round, and answers every round's command and parameters with its batch, stepping
//! with its copy of the actor in the learner's precision (`ddpg.precision`, from the run's
//! config). The fault flags exist for the tests (harness/tests/mp.rs).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use pireward::config::Precision;
use pireward::nn::{Float, Mlp, OutputActivation};
use pireward::reward::RewardKind;
use pireward::rng::Stream;
use pireward::train::{EnvSnapshot, LocalStepper, RoundOutput, Stepper};
use pireward::Env;

use super::wire::{Record, WireCommand};
use super::{actor_sizes, handshake_hash};
use crate::shm::{self, WorkerLink};

fn parse_reward(s: &str) -> std::result::Result<RewardKind, String> {
    RewardKind::parse(s).ok_or_else(|| {
        let names: Vec<&str> = RewardKind::ALL.iter().map(|k| k.name()).collect();
        format!("unknown reward {s:?}; one of {}", names.join(", "))
    })
}

/// `pireward train-worker` (hidden): the arguments the learner starts a worker with.
#[derive(clap::Args, Debug)]
pub struct TrainWorkerArgs {
    #[arg(long)]
    run_id: String,
    #[arg(long)]
    worker: u32,
    /// The run's configuration (the run directory's config.toml).
    #[arg(long, value_name = "FILE")]
    config_file: PathBuf,
    #[arg(long, value_parser = parse_reward)]
    reward: RewardKind,
    #[arg(long)]
    seed: u64,
    /// Environments `A..B` this worker steps.
    #[arg(long, value_name = "A..B")]
    env_range: String,
    #[arg(long, default_value_t = 20_000)]
    open_timeout_ms: u64,
    /// (test) Announce this binary version instead of the real one.
    #[arg(long)]
    fake_version: Option<String>,
    /// (test) Announce this config hash instead of the real one.
    #[arg(long)]
    fake_config_hash: Option<u64>,
    /// (test) SIGKILL itself on receiving the params of this round.
    #[arg(long)]
    fault_kill_at_round: Option<u64>,
    /// (test) Stop answering (sleep forever) on receiving the params of this round.
    #[arg(long)]
    fault_hang_at_round: Option<u64>,
}

fn parse_range(s: &str) -> Result<(usize, usize)> {
    let (a, b) = s.split_once("..").ok_or_else(|| anyhow!("--env-range {s:?}: expected A..B"))?;
    let a: usize = a.trim().parse().with_context(|| format!("--env-range {s:?}"))?;
    let b: usize = b.trim().parse().with_context(|| format!("--env-range {s:?}"))?;
    if a >= b {
        bail!("--env-range {s:?} is empty");
    }
    Ok((a, b))
}

/// The worker's main loop: handshake, then per round receive params, step, send the batch, until
/// the learner shuts the run down (exit 0) or dies (error, exit 1).
pub fn run_worker(a: TrainWorkerArgs) -> Result<()> {
    // The learner handles SIGINT and SIGTERM (it finishes the round, checkpoints, then shuts the
    // workers down), so a signal to the whole process group (a terminal's Ctrl-C, a cluster's
    // SIGTERM) must not cut a worker's round short: the worker only notes it.
    let noted = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, std::sync::Arc::clone(&noted))
            .map_err(|e| anyhow!("worker: cannot install the handler of signal {sig}: {e}"))?;
    }
    let w = a.worker;
    let path = a.config_file.display().to_string();
    let text = std::fs::read_to_string(&a.config_file).with_context(|| format!("worker {w}: cannot read {path}"))?;
    let cfg = &crate::config::parse(&text, &path)?;
    let (kind, seed) = (a.reward, a.seed);
    let env = Env::from_config(cfg)?;
    let (ea, eb) = parse_range(&a.env_range)?;
    if eb > cfg.train.n_envs {
        bail!("worker {w}: --env-range {ea}..{eb} exceeds the {} environments", cfg.train.n_envs);
    }
    let hash = a.fake_config_hash.unwrap_or_else(|| handshake_hash(cfg, kind, seed));
    let version = a.fake_version.clone().unwrap_or_else(shm::binary_version);
    let mut link = WorkerLink::<WireCommand, Record>::open(
        &a.run_id,
        w,
        hash,
        Duration::from_millis(a.open_timeout_ms),
        &version,
    )?;
    let sizes = actor_sizes(cfg, &env, kind);
    let n_params = Mlp::param_count(&sizes);
    // Parameters are overwritten every round; the init stream is irrelevant.
    let mut actor = Actor::new(cfg.ddpg.precision, sizes);
    let spr = cfg.train.steps_per_round;
    let n_local = eb - ea;
    let mut stepper: Option<LocalStepper> = None;
    let (mut params, mut state) = (Vec::new(), Vec::new());
    let mut out = RoundOutput::default();
    let mut expect: Option<u64> = None;
    while let Some(start) = link.recv_round(Duration::from_secs(86_400), &mut params, &mut state)? {
        let round = start.round;
        if a.fault_kill_at_round == Some(round) {
            eprintln!("pireward worker {w}: test fault: SIGKILL in round {round}");
            // SAFETY: sending a signal to this very process.
            unsafe {
                libc::kill(libc::getpid(), libc::SIGKILL);
            }
        }
        if a.fault_hang_at_round == Some(round) {
            eprintln!("pireward worker {w}: test fault: hanging in round {round}");
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        if expect.is_some_and(|r| r != round) {
            bail!("worker {w}: params for round {round}, expected round {}", expect.unwrap_or(0));
        }
        let cmd = start.command.decode().with_context(|| format!("worker {w}, round {round}: the command"))?;
        if cmd.round != round {
            bail!("worker {w}: the command of round {round} is for round {}", cmd.round);
        }
        if params.len() != n_params {
            bail!("worker {w}, round {round}: {} parameters for an actor of {n_params}", params.len());
        }
        actor.set_params(&params);
        if !state.is_empty() {
            let mut mine: Vec<EnvSnapshot> = Vec::with_capacity(n_local);
            for r in &state {
                let s = r.decode_snapshot().with_context(|| format!("worker {w}, round {round}: the state"))?;
                if (ea..eb).contains(&s.env_index) {
                    mine.push(s);
                }
            }
            if mine.len() != n_local || mine.iter().enumerate().any(|(k, s)| s.env_index != ea + k) {
                bail!("worker {w}, round {round}: the snapshots do not cover environments {ea}..{eb} in order");
            }
            stepper = Some(LocalStepper::from_snapshots(cfg, &env, kind, seed, &mine));
        }
        let st = stepper
            .as_mut()
            .ok_or_else(|| anyhow!("worker {w}, round {round}: the first params carried no environment snapshots"))?;
        match &actor {
            Actor::F64(a) => st.step_round(&cmd, a, &mut out)?,
            Actor::F32(a) => st.step_round(&cmd, a, &mut out)?,
        }
        link.send_batch_with(round, ea as u32, eb as u32, n_local * (spr + 1), |i| {
            let (e, j) = (i / (spr + 1), i % (spr + 1));
            if j < spr {
                Record::transition(&out.transitions[e * spr + j])
            } else {
                Record::snapshot(&out.snapshots[e])
            }
        })?;
        expect = Some(round + 1);
    }
    Ok(())
}

/// The worker's copy of the learner's actor, in the learner's precision (`ddpg.precision`).
enum Actor {
    F64(Mlp<f64>),
    F32(Mlp<f32>),
}

impl Actor {
    fn new(precision: Precision, sizes: Vec<usize>) -> Actor {
        let mut rng = Stream::new(0, 0);
        match precision {
            Precision::F64 => Actor::F64(Mlp::new(sizes, OutputActivation::Tanh, &mut rng)),
            Precision::F32 => Actor::F32(Mlp::new(sizes, OutputActivation::Tanh, &mut rng)),
        }
    }

    /// The parameters from the wire (f64; for an f32 learner each is an f32 widened, so the
    /// narrowing here is exact).
    fn set_params(&mut self, params: &[f64]) {
        fn set<F: Float>(a: &mut Mlp<F>, params: &[f64]) {
            for (d, &v) in a.params.iter_mut().zip(params) {
                *d = F::from_f64(v);
            }
        }
        match self {
            Actor::F64(a) => set(a, params),
            Actor::F32(a) => set(a, params),
        }
    }
}
