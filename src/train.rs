//! Training in lockstep rounds (docs/spec.md §9). In round `k` the actor of parameter version `k`
//! steps every environment instance `steps_per_round` times; the learner takes the transitions
//! in environment-index order, runs its updates, and version `k + 1` exists. Stepping sits behind
//! the [`Stepper`] seam, so in-process stepping ([`LocalStepper`]) and worker processes (the
//! harness) produce the same transitions bit for bit.
//!
//! [`Trainer`] is generic over the learner's precision `F` (`ddpg.precision`, docs/spec.md
//! §9.1); whoever runs training dispatches on the key once, at the top of its training loop
//! (`Trainer::<f64>` or `Trainer::<f32>`). Environments, rewards, transitions, metrics and
//! evaluation are f64 in both.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::{Config, EnvelopePenalty};
use crate::ddpg::Learner;
use crate::env::{Env, State, MAX_OBS, MAX_STATE};
use crate::error::{Error, Result};
use crate::iasa::{self, Iasa, IasaState};
use crate::metrics::{rollout, Metrics, Trajectory};
use crate::nn::{Float, Mlp};
use crate::reward::{Reward, RewardKind, StepReward};
use crate::rng::{Stream, STREAM_ENV_BASE};

/// What the learner tells the steppers at the start of a round.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RoundCommand {
    /// The round's index from 0: the version of the actor that steps it (labels errors).
    pub round: u64,
    /// Uniformly random actions, no noise (the warm-up).
    pub warmup: bool,
    /// Standard deviation of the exploration noise this round.
    pub noise_sigma: f64,
    /// The PI-weight curriculum's factor on `ω4` this round (docs/spec.md §8.1 a); exactly 1
    /// when `pi.omega4_ramp_fraction` is off. Sent with the round so that worker processes
    /// charge the same weight as in-process stepping.
    pub omega4_factor: f64,
    /// IASA's penalty fade factor `k` this round (docs/spec.md §12); 1 for the reward variants,
    /// which do not read it.
    pub iasa_fade: f64,
}

/// One environment step as the learner receives it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Transition {
    /// The first `Env::obs_dim()` components are meaningful; the rest stay 0.
    pub obs: [f64; MAX_OBS],
    /// The observation of the state the step led to (before any episode reset), laid out as
    /// `obs`.
    pub next_obs: [f64; MAX_OBS],
    /// The executed actor-space action in [-1, 1] (noise included); IASA's `a_P`.
    pub action: f64,
    /// IASA's second actor output `a_I` in [-1, 1] (noise included); 0 for the reward variants.
    pub action_i: f64,
    /// The variant's reward, the envelope penalty included.
    pub reward: f64,
    /// The step's base cost `C_base,t` (positive; neither the PI term nor the envelope penalty).
    pub base_cost: f64,
    /// The envelope ended the episode (no bootstrap).
    pub terminal: bool,
    /// This step ended the episode (time limit or envelope).
    pub episode_end: bool,
    /// Where `episode_end`: the episode's summed reward and its length in steps (else 0).
    pub episode_return: f64,
    /// See `episode_return`.
    pub episode_len: usize,
    /// The instance that took the step.
    pub env_index: usize,
}

/// The whole state of one environment instance between rounds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EnvSnapshot {
    /// The instance's index (its stream is `STREAM_ENV_BASE + env_index`).
    pub env_index: usize,
    /// The state the next step starts from.
    pub state: [f64; MAX_STATE],
    /// Steps taken in the current episode.
    pub t: usize,
    /// The reward's integral accumulator `c_I` (0 for qua, abs and IASA).
    pub c_integral: f64,
    /// The current episode's summed reward so far.
    pub episode_return: f64,
    /// ChaCha word position of the instance's stream.
    #[serde(with = "word_pos_halves")]
    pub rng_word_pos: u128,
    /// IASA's integrator, previous `a_P` and past errors (zero for the reward variants). Not in
    /// the serde form, so the checkpoint of a reward variant keeps its layout: an IASA
    /// checkpoint appends these after the trainer (`Trainer::iasa_states`, the harness's
    /// `checkpoint.rs`).
    #[serde(skip)]
    pub iasa: IasaState,
}

/// A checkpoint stores the word position as two `u64`s (low, high), as checkpoint format 1
/// always has: checkpoints written before the field became one `u128` still load.
mod word_pos_halves {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &u128, s: S) -> Result<S::Ok, S::Error> {
        (*v as u64, (*v >> 64) as u64).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<u128, D::Error> {
        let (lo, hi) = <(u64, u64)>::deserialize(d)?;
        Ok((hi as u128) << 64 | lo as u128)
    }
}

/// One environment instance: its state, reward accumulator and random stream.
#[derive(Clone, Debug)]
pub struct EnvRunner {
    env: Env,
    reward: Reward,
    index: usize,
    rng: Stream,
    state: State,
    t: usize,
    episode_return: f64,
    extra_step_work: u64,
    penalty: EnvelopePenalty,
    /// `envelope.penalty_cap` in force, if any.
    penalty_cap: Option<f64>,
    /// The IASA wrapper, for `--reward iasa`, and its state.
    iasa: Option<Iasa>,
    iasa_state: IasaState,
}

/// The size of the policy's observation for `kind`: the environment's ([`Env::obs_dim`]), plus
/// IASA's appended components for `iasa`.
pub fn policy_obs_dim(cfg: &Config, env: &Env, kind: RewardKind) -> usize {
    env.obs_dim() + if kind.is_iasa() { Iasa::new(cfg).extra_obs() } else { 0 }
}

/// The actor's outputs for `kind`: two (`[a_P, a_I]`) for IASA, else one.
pub fn action_dim(kind: RewardKind) -> usize {
    if kind.is_iasa() {
        iasa::ACTIONS
    } else {
        1
    }
}

impl EnvRunner {
    /// Instance `index` of a run, at the start of its first episode.
    pub fn new(cfg: &Config, env: &Env, kind: RewardKind, seed: u64, index: usize) -> EnvRunner {
        EnvRunner {
            env: env.clone(),
            reward: Reward::new(kind, cfg),
            index,
            rng: Stream::new(seed, STREAM_ENV_BASE + index as u64),
            state: env.initial_state,
            t: 0,
            episode_return: 0.0,
            extra_step_work: cfg.train.extra_step_work,
            penalty: cfg.envelope.penalty,
            penalty_cap: cfg.envelope.cap(),
            iasa: kind.is_iasa().then(|| Iasa::new(cfg)),
            iasa_state: IasaState::default(),
        }
    }

    /// Instance `snap.env_index` restored from a snapshot.
    pub fn from_snapshot(cfg: &Config, env: &Env, kind: RewardKind, seed: u64, snap: &EnvSnapshot) -> EnvRunner {
        let mut r = EnvRunner::new(cfg, env, kind, seed, snap.env_index);
        r.state = snap.state;
        r.t = snap.t;
        r.reward.set_integral(snap.c_integral);
        r.episode_return = snap.episode_return;
        r.iasa_state = snap.iasa;
        let mut st = r.rng.state();
        st.word_pos = snap.rng_word_pos;
        r.rng = Stream::restore(st);
        r
    }

    /// The instance's whole state, from which [`EnvRunner::from_snapshot`] restores it.
    pub fn snapshot(&self) -> EnvSnapshot {
        EnvSnapshot {
            env_index: self.index,
            state: self.state,
            t: self.t,
            c_integral: self.reward.integral(),
            episode_return: self.episode_return,
            rng_word_pos: self.rng.word_pos(),
            iasa: self.iasa_state,
        }
    }

    /// One step with the actor (or a random warm-up action); resets itself after an episode end.
    pub fn step<F: Float>(&mut self, cmd: &RoundCommand, actor: &Mlp<F>, obs: &mut [f64; MAX_OBS]) -> Transition {
        if self.iasa.is_some() {
            return self.step_iasa(cmd, actor, obs);
        }
        let env = &self.env;
        let d = env.obs_dim();
        self.reward.set_omega4_factor(cmd.omega4_factor);
        env.observe(&self.state, self.t, self.reward.integral_observation(), &mut obs[..d]);
        let a = if cmd.warmup {
            self.rng.uniform_in(-1.0, 1.0)
        } else {
            let mean = actor.forward_one(&obs[..d]);
            (mean + cmd.noise_sigma * self.rng.normal()).clamp(-1.0, 1.0)
        };
        let u = env.action_from_policy(a);
        let err = env.error(&self.state);
        let rate = env.rate(&self.state, u);
        let step_reward = self.reward.step(self.t, err, env.stage_cost(err, u, rate));
        let tr = Transition { obs: *obs, action: a, ..Transition::default() };
        self.finish_step(u, step_reward, tr, |reward| reward)
    }

    /// The charge for leaving the envelope into `next`: the cost of staying at the exit state
    /// for the rest of the episode (docs/spec.md §8), so that leaving the envelope is never
    /// rewarded. Call after the step's `t` has advanced.
    fn exit_penalty(&self, next: &State) -> f64 {
        let env = &self.env;
        let remaining = env.horizon - self.t;
        let stay = env.stage_cost(env.error(next), 0.0, 0.0);
        let penalty = match self.penalty {
            EnvelopePenalty::Base => remaining as f64 * self.reward.kind.base_cost(stay),
            EnvelopePenalty::Variant => self.reward.cost_of_staying(self.t, env.error(next), stay, remaining),
        };
        capped_penalty(penalty, self.penalty_cap)
    }

    /// [`EnvRunner::step`] under IASA (docs/spec.md §12): two actor outputs `[a_P, a_I]` (warm-up
    /// draws and noise for `a_P` first, then `a_I`, from the instance's one stream), the wrapper's
    /// integrator and anti-windup before the action map, the observation extended by the
    /// wrapper's components, and the training reward with the faded action penalties (factor
    /// `cmd.iasa_fade`) laid over the quadratic task reward, exit penalty included.
    fn step_iasa<F: Float>(&mut self, cmd: &RoundCommand, actor: &Mlp<F>, obs: &mut [f64; MAX_OBS]) -> Transition {
        let iasa = self.iasa.clone().expect("an IASA runner");
        let env = &self.env;
        let base = env.obs_dim();
        let d = base + iasa.extra_obs();
        let err = env.error(&self.state);
        env.observe(&self.state, self.t, self.reward.integral_observation(), &mut obs[..base]);
        iasa.observe(&self.iasa_state, err, &mut obs[base..d]);
        let (a_p, a_i) = if cmd.warmup {
            let a_p = self.rng.uniform_in(-1.0, 1.0);
            (a_p, self.rng.uniform_in(-1.0, 1.0))
        } else {
            let mean = actor.forward_one_outputs(&obs[..d]);
            let a_p = (mean[0] + cmd.noise_sigma * self.rng.normal()).clamp(-1.0, 1.0);
            (a_p, (mean[1] + cmd.noise_sigma * self.rng.normal()).clamp(-1.0, 1.0))
        };
        let u = env.action_from_policy(iasa.apply(&mut self.iasa_state, a_p, a_i));
        let rate = env.rate(&self.state, u);
        let step_reward = self.reward.step(self.t, err, env.stage_cost(err, u, rate));
        iasa.advance(&mut self.iasa_state, a_p, err);
        let tr = Transition { obs: *obs, action: a_p, action_i: a_i, ..Transition::default() };
        self.finish_step(u, step_reward, tr, |task| iasa.shaped_reward(task, a_p, a_i, cmd.iasa_fade))
    }

    /// The tail [`EnvRunner::step`] and [`EnvRunner::step_iasa`] share, once the physical action
    /// `u` is chosen and charged (`step_reward`): step the dynamics, end the episode at the
    /// envelope (charging [`EnvRunner::exit_penalty`]) or at the time limit, turn the task reward
    /// into the training reward (`shape`: the identity for the reward variants, IASA's faded
    /// action penalties), and complete `tr` (whose observation and actions the caller set) with
    /// the reward, the flags and the next observation, IASA's components included; at an
    /// episode end, record the episode and reset every per-episode state.
    fn finish_step(
        &mut self,
        u: f64,
        step_reward: StepReward,
        mut tr: Transition,
        shape: impl FnOnce(f64) -> f64,
    ) -> Transition {
        let env = &self.env;
        let next = env.step(&self.state, u);
        burn(self.extra_step_work);
        self.t += 1;
        let terminal = env.outside_envelope(&next);
        let truncated = self.t >= env.horizon;
        let mut task = step_reward.reward;
        if terminal {
            task -= self.exit_penalty(&next);
        }
        let reward = shape(task);
        self.episode_return += reward;
        tr.reward = reward;
        tr.base_cost = step_reward.base_cost;
        tr.terminal = terminal;
        tr.episode_end = terminal || truncated;
        tr.env_index = self.index;
        let base = env.obs_dim();
        env.observe(&next, self.t, self.reward.integral_observation(), &mut tr.next_obs[..base]);
        if let Some(iasa) = &self.iasa {
            iasa.observe(&self.iasa_state, env.error(&next), &mut tr.next_obs[base..base + iasa.extra_obs()]);
        }
        if terminal || truncated {
            tr.episode_return = self.episode_return;
            tr.episode_len = self.t;
            self.state = env.initial_state;
            self.t = 0;
            self.episode_return = 0.0;
            self.reward.reset();
            // Already the default for the reward variants, which never change it.
            self.iasa_state = IasaState::default();
        } else {
            self.state = next;
        }
        tr
    }
}

/// The envelope-exit penalty clipped to `cap` (docs/spec.md §8.1 d); unchanged without a cap.
/// A NaN penalty stays NaN (the round's finiteness check then names it) rather than becoming
/// the cap, as `f64::min` would make it.
pub fn capped_penalty(penalty: f64, cap: Option<f64>) -> f64 {
    match cap {
        Some(c) if penalty > c => c,
        _ => penalty,
    }
}

/// A benchmark aid: computation whose result is discarded but cannot be optimised away.
fn burn(units: u64) {
    let mut acc = 0.0;
    for i in 0..units * 1000 {
        acc += libm::sin(i as f64 * 1e-3);
    }
    std::hint::black_box(acc);
}

/// What one round of stepping returns, in environment-index order.
#[derive(Clone, Debug, Default)]
pub struct RoundOutput {
    /// Environment 0's steps, then environment 1's, …
    pub transitions: Vec<Transition>,
    /// Every instance's state after its steps.
    pub snapshots: Vec<EnvSnapshot>,
}

/// The seam between the learner and whoever steps the environments, for a learner of
/// precision `F`.
pub trait Stepper<F: Float = f64> {
    /// Step every environment `steps_per_round` times with the actor of this round.
    fn step_round(&mut self, cmd: &RoundCommand, actor: &Mlp<F>, out: &mut RoundOutput) -> Result<()>;

    /// No more rounds will follow: a stepper may start releasing its resources (worker processes)
    /// while the caller writes its outputs. Nothing to do by default.
    fn finish(&mut self) {}
}

/// Steps a contiguous range of environment instances in this process.
#[derive(Clone, Debug)]
pub struct LocalStepper {
    /// The instances, in index order.
    pub runners: Vec<EnvRunner>,
    /// Steps of each instance per round (`train.steps_per_round`).
    pub steps_per_round: usize,
}

impl LocalStepper {
    /// Runners for `snapshots` (one per instance, in index order).
    pub fn from_snapshots(
        cfg: &Config,
        env: &Env,
        kind: RewardKind,
        seed: u64,
        snapshots: &[EnvSnapshot],
    ) -> LocalStepper {
        LocalStepper {
            runners: snapshots.iter().map(|s| EnvRunner::from_snapshot(cfg, env, kind, seed, s)).collect(),
            steps_per_round: cfg.train.steps_per_round,
        }
    }
}

impl<F: Float> Stepper<F> for LocalStepper {
    fn step_round(&mut self, cmd: &RoundCommand, actor: &Mlp<F>, out: &mut RoundOutput) -> Result<()> {
        out.transitions.clear();
        out.snapshots.clear();
        let mut obs = [0.0; MAX_OBS];
        for r in &mut self.runners {
            for _ in 0..self.steps_per_round {
                out.transitions.push(r.step(cmd, actor, &mut obs));
            }
            out.snapshots.push(r.snapshot());
        }
        Ok(())
    }
}

/// One row of the learning curve.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Training episodes finished when the evaluation ran.
    pub episode: u64,
    /// Environment steps taken when the evaluation ran (all instances together).
    pub env_steps: u64,
    /// The evaluation episode's metrics.
    pub metrics: Metrics,
}

/// The best evaluated actor so far (by base episodic reward only), its parameters in the
/// learner's precision.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "F: Float")]
pub struct BestPolicy<F: Float = f64> {
    /// Training episodes finished when it was evaluated.
    pub episode: u64,
    /// Its evaluation's metrics.
    pub metrics: Metrics,
    /// The actor's parameter vector ([`crate::nn::Mlp::params`]).
    pub actor_params: Vec<F>,
}

/// What happened in one round, for the harness.
#[derive(Clone, Debug, Default)]
pub struct RoundEvents {
    /// Training episodes that ended this round: (return, length).
    pub episodes_ended: Vec<(f64, u64)>,
    /// The evaluation run at the end of the round, if one was due.
    pub evaluation: Option<CurvePoint>,
    /// A checkpoint is due (every `checkpoint_every_steps` environment steps).
    pub checkpoint_due: bool,
}

/// A whole training run's state: the learner plus counters, curve and environment snapshots.
/// Serialisable as a unit: this is what a checkpoint holds.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(bound = "F: Float")]
pub struct Trainer<F: Float = f64> {
    /// The method trained (a reward variant or IASA).
    pub kind: RewardKind,
    /// The run's seed, from which every stream derives.
    pub seed: u64,
    /// Networks, optimisers, replay and the learner's streams.
    pub learner: Learner<F>,
    /// Rounds completed (= the actor's parameter version).
    pub round: u64,
    /// Environment steps taken, all instances together (the budget `train.env_steps` counts these).
    pub env_steps: u64,
    /// Training episodes finished, all instances together.
    pub episodes_done: u64,
    /// The learning curve: one point per evaluation, in order.
    pub curve: Vec<CurvePoint>,
    /// The best evaluated actor so far (`None` before the first evaluation).
    pub best: Option<BestPolicy<F>>,
    /// Every instance's state after the last round, in index order.
    pub env_snapshots: Vec<EnvSnapshot>,
    #[serde(skip)]
    scratch: RoundOutput,
    /// The exponential average of the actor's parameters (`train.actor_average_rate` > 0, else
    /// `None`), in the learner's order and precision. Not in the payload's `Trainer` encoding:
    /// a checkpoint appends it after everything else, so that every other checkpoint keeps its
    /// bytes (harness `checkpoint.rs`).
    #[serde(skip)]
    pub actor_average: Option<Vec<F>>,
}

impl<F: Float> Trainer<F> {
    /// A fresh run of `kind` with `seed`, its learner in precision `F` (the caller has
    /// dispatched on `cfg.ddpg.precision`).
    pub fn new(cfg: &Config, env: &Env, kind: RewardKind, seed: u64) -> Trainer<F> {
        let env_snapshots = (0..cfg.train.n_envs).map(|i| EnvRunner::new(cfg, env, kind, seed, i).snapshot()).collect();
        let obs_dim = policy_obs_dim(cfg, env, kind);
        Trainer {
            kind,
            seed,
            learner: Learner::with_action_dim(&cfg.ddpg, obs_dim, action_dim(kind), seed)
                .with_critic_config(&cfg.critic),
            round: 0,
            env_steps: 0,
            episodes_done: 0,
            curve: Vec::new(),
            best: None,
            env_snapshots,
            scratch: RoundOutput::default(),
            actor_average: None,
        }
        .with_fresh_average(cfg)
    }

    /// Start the actor's average at the current actor if `train.actor_average_rate` is on.
    fn with_fresh_average(mut self, cfg: &Config) -> Trainer<F> {
        self.actor_average =
            (cfg.train.actor_average_rate > 0.0).then(|| self.learner.actor.params.as_slice().to_vec());
        self
    }

    /// Warm start (beyond the paper, docs/spec.md §8.1 f): take the networks of another run's
    /// learner — actor, critic(s) and their targets, bit for bit, and PopArt's statistics when
    /// both use it (the critic's outputs are in their units) — and keep everything else fresh:
    /// empty replay, zero Adam moments and step counters, this run's own streams, counters,
    /// curve and best policy. The shapes (observation size, hidden layers, learner kind) and the
    /// value normalisation must agree; the error names what differs. The source may be of the
    /// other precision: its parameters are converted (exactly from f32 to f64, rounded to nearest
    /// from f64 to f32).
    pub fn warm_start_from<G: Float>(&mut self, source: &Learner<G>) -> Result<()> {
        let l = &mut self.learner;
        let shape = |what: &str, a: &[usize], b: &[usize]| -> Result<()> {
            if a == b {
                Ok(())
            } else {
                Err(Error::Shape { op: "warm start", expected: format!("{what} {a:?}"), got: format!("{b:?}") })
            }
        };
        shape("actor sizes", &l.actor.sizes, &source.actor.sizes)?;
        shape("critic sizes", &l.critic.net.sizes, &source.critic.net.sizes)?;
        if l.critic2.is_some() != source.critic2.is_some() {
            return Err(Error::Shape {
                op: "warm start",
                expected: format!("ddpg.learner = {:?}", l.cfg.learner),
                got: format!("a {:?} learner", source.cfg.learner),
            });
        }
        if l.popart.is_some() != source.popart.is_some() {
            return Err(Error::Shape {
                op: "warm start",
                expected: format!("critic.value_norm = {:?}", l.critic_cfg.value_norm),
                got: format!("a learner with critic.value_norm = {:?}", source.critic_cfg.value_norm),
            });
        }
        l.actor = source.actor.to_precision();
        l.actor_target = source.actor_target.to_precision();
        l.critic.net = source.critic.net.to_precision();
        l.critic.target = source.critic.target.to_precision();
        if let (Some(c2), Some(s2)) = (&mut l.critic2, &source.critic2) {
            c2.net = s2.net.to_precision();
            c2.target = s2.target.to_precision();
        }
        if let (Some(p), Some(sp)) = (&mut l.popart, &source.popart) {
            // This run's step size, the source's statistics.
            (p.mean, p.second_moment, p.started) = (sp.mean, sp.second_moment, sp.started);
        }
        // The average starts again, at the taken actor.
        if let Some(avg) = &mut self.actor_average {
            avg.copy_from_slice(self.learner.actor.params.as_slice());
        }
        Ok(())
    }

    /// The in-process stepper for this run's environments at their current state.
    pub fn local_stepper(&self, cfg: &Config, env: &Env) -> LocalStepper {
        LocalStepper::from_snapshots(cfg, env, self.kind, self.seed, &self.env_snapshots)
    }

    /// The step budget is reached: training runs whole rounds until `env_steps` is at least
    /// `train.env_steps` (the last round may overshoot by less than one round's steps).
    pub fn is_done(&self, cfg: &Config) -> bool {
        self.env_steps >= cfg.train.env_steps
    }

    /// Fraction of the step budget used, `min(1, env_steps / train.env_steps)`: the one measure of
    /// training progress every schedule reads (through [`Trainer::schedule_factor`]).
    fn progress(&self, cfg: &Config) -> f64 {
        (self.env_steps as f64 / cfg.train.env_steps as f64).min(1.0)
    }

    /// The schedules' factor: linear from 1 at step 0 to `final_fraction` at the end of the step
    /// budget (`train.env_steps`), constant after. Learning rates use `ddpg.lr_final_fraction`,
    /// the exploration noise `ddpg.noise_final_fraction`.
    pub fn schedule_factor(&self, cfg: &Config, final_fraction: f64) -> f64 {
        1.0 - (1.0 - final_fraction) * self.progress(cfg)
    }

    /// The command of the next round.
    pub fn next_command(&self, cfg: &Config) -> RoundCommand {
        RoundCommand {
            round: self.round,
            warmup: self.env_steps < cfg.ddpg.warmup_steps,
            noise_sigma: cfg.ddpg.noise_sigma * self.schedule_factor(cfg, cfg.ddpg.noise_final_fraction),
            omega4_factor: self.omega4_factor(cfg),
            iasa_fade: self.iasa_fade(cfg),
        }
    }

    /// IASA's penalty fade factor this round (docs/spec.md §12): `iasa.fade` over the schedules'
    /// progress; exactly 1 for the reward variants (which ignore it).
    pub fn iasa_fade(&self, cfg: &Config) -> f64 {
        if self.kind.is_iasa() {
            cfg.iasa.fade(self.progress(cfg))
        } else {
            1.0
        }
    }

    /// Every instance's IASA state, in index order (what an IASA checkpoint appends).
    pub fn iasa_states(&self) -> Vec<IasaState> {
        self.env_snapshots.iter().map(|s| s.iasa).collect()
    }

    /// Restore the instances' IASA states (from a checkpoint); the count must match.
    pub fn set_iasa_states(&mut self, states: &[IasaState]) -> Result<()> {
        if states.len() != self.env_snapshots.len() {
            return Err(Error::Shape {
                op: "IASA states",
                expected: format!("{} (one per environment)", self.env_snapshots.len()),
                got: states.len().to_string(),
            });
        }
        for (s, st) in self.env_snapshots.iter_mut().zip(states) {
            s.iasa = *st;
        }
        Ok(())
    }

    /// The PI-weight curriculum's factor this round (docs/spec.md §8.1 a): `min(1, p/f)` over the
    /// schedules' progress `p` (the one [`Trainer::schedule_factor`] uses), exactly 1 when off.
    pub fn omega4_factor(&self, cfg: &Config) -> f64 {
        cfg.pi.omega4_factor(self.progress(cfg))
    }

    /// Run one round: step through `stepper`, store the transitions in environment order,
    /// update, and evaluate when an evaluation is due.
    pub fn run_round(&mut self, cfg: &Config, env: &Env, stepper: &mut dyn Stepper<F>) -> Result<RoundEvents> {
        let cmd = self.next_command(cfg);
        let mut out = std::mem::take(&mut self.scratch);
        stepper.step_round(&cmd, &self.learner.actor, &mut out)?;
        let n_envs = cfg.train.n_envs;
        let expected = n_envs * cfg.train.steps_per_round;
        if out.transitions.len() != expected || out.snapshots.len() != n_envs {
            return Err(Error::Shape {
                op: "round output",
                expected: format!("{expected} transitions and {n_envs} snapshots"),
                got: format!("{} transitions and {} snapshots", out.transitions.len(), out.snapshots.len()),
            });
        }
        let mut events = RoundEvents::default();
        let steps_before = self.env_steps;
        let d = self.learner.obs_dim;
        let two = self.learner.action_dim() == 2;
        for tr in &out.transitions {
            let finite = tr.obs.iter().chain(&tr.next_obs).all(|v| v.is_finite())
                && tr.reward.is_finite()
                && tr.action.is_finite()
                && tr.action_i.is_finite();
            if !finite {
                return Err(Error::NonFinite {
                    round: self.round,
                    what: format!("the observation or reward of environment {}", tr.env_index),
                });
            }
            let actions = [tr.action, tr.action_i];
            let actions = if two { &actions[..] } else { &actions[..1] };
            self.learner.replay.push_actions(&tr.obs[..d], actions, tr.reward, &tr.next_obs[..d], tr.terminal);
            self.env_steps += 1;
            if tr.episode_end {
                self.episodes_done += 1;
                events.episodes_ended.push((tr.episode_return, tr.episode_len as u64));
            }
        }
        self.env_snapshots.clone_from(&out.snapshots);
        self.scratch = out;
        if !cmd.warmup && self.learner.can_update() {
            let lr_factor = self.schedule_factor(cfg, cfg.ddpg.lr_final_fraction);
            for _ in 0..cfg.updates_per_round() {
                self.learner.update(cfg.ddpg.actor_lr * lr_factor, cfg.ddpg.critic_lr * lr_factor, self.round)?;
                if let Some(avg) = &mut self.actor_average {
                    crate::nn::polyak(avg, self.learner.actor.params.as_slice(), cfg.train.actor_average_rate);
                }
            }
        }
        self.round += 1;
        // Cadences count environment steps; a round adds `n_envs × steps_per_round` of them, so a
        // cadence fires at the end of the first round whose cumulative count crosses a multiple.
        let crossed = |every: u64| every > 0 && self.env_steps / every > steps_before / every;
        if crossed(cfg.train.eval_every_steps) {
            let point = self.evaluate_point(cfg, env);
            self.curve.push(point);
            let better = self.best.as_ref().is_none_or(|b| point.metrics.episodic_reward > b.metrics.episodic_reward);
            if better {
                self.best = Some(BestPolicy {
                    episode: point.episode,
                    metrics: point.metrics,
                    actor_params: self.learner.actor.params.as_slice().to_vec(),
                });
            }
            events.evaluation = Some(point);
        }
        events.checkpoint_due = crossed(cfg.train.checkpoint_every_steps);
        Ok(events)
    }

    fn evaluate_point(&self, cfg: &Config, env: &Env) -> CurvePoint {
        let (_, metrics) = evaluate(cfg, env, self.kind, &self.learner.actor);
        CurvePoint { episode: self.episodes_done, env_steps: self.env_steps, metrics }
    }

    /// The actor with the averaged parameters (`None` if `train.actor_average_rate` is off).
    pub fn average_actor(&self) -> Option<Mlp<F>> {
        self.actor_average.as_ref().map(|avg| {
            let mut a = self.learner.actor.clone();
            a.params.as_mut_slice().copy_from_slice(avg);
            a
        })
    }

    /// The best actor seen by evaluation (or the current one before any evaluation).
    pub fn best_actor(&self) -> Mlp<F> {
        let mut a = self.learner.actor.clone();
        if let Some(b) = &self.best {
            a.params.as_mut_slice().copy_from_slice(&b.actor_params);
        }
        a
    }

    /// Lower-case hex SHA-256 of the learner's parameter vectors (order: actor, critic, actor
    /// target, critic target, then TD3's second critic and its target), each value as its
    /// little-endian bytes (8 for f64, 4 for f32).
    pub fn params_digest(&self) -> String {
        let mut h = Sha256::new();
        for v in self.learner.param_vectors() {
            for x in v {
                h.update(x.to_le_bytes());
            }
        }
        hex(&h.finalize())
    }

    /// Lower-case hex SHA-256 of the learning curve: per point, `episode` and `env_steps` as u64
    /// little-endian, then the first [`Metrics::DIGESTED`] metrics in their declaration order as
    /// f64 little-endian.
    pub fn curve_digest(&self) -> String {
        curve_digest(&self.curve)
    }
}

/// See [`Trainer::curve_digest`].
pub fn curve_digest(curve: &[CurvePoint]) -> String {
    let mut h = Sha256::new();
    for p in curve {
        h.update(p.episode.to_le_bytes());
        h.update(p.env_steps.to_le_bytes());
        for x in p.metrics.digested_values() {
            h.update(x.to_le_bytes());
        }
    }
    hex(&h.finalize())
}

/// Lower-case hex of `bytes` (digests, config hashes): the one spelling the harness uses too.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// One deterministic evaluation episode of `actor` (no noise, full horizon), in f64 whatever the
/// actor's precision (observations rounded to it, actions widened back).
pub fn evaluate<F: Float>(cfg: &Config, env: &Env, kind: RewardKind, actor: &Mlp<F>) -> (Trajectory, Metrics) {
    let mut reward = Reward::new(kind, cfg);
    if kind.is_iasa() {
        // The wrapper applied as in training, scored on the plain quadratic cost (§12).
        let traj = iasa::rollout(env, &Iasa::new(cfg), &mut reward, actor);
        let m = traj.metrics(env);
        return (traj, m);
    }
    let traj = rollout(env, kind, &mut reward, |obs| env.action_from_policy(actor.forward_one(obs)));
    let m = traj.metrics(env);
    (traj, m)
}
