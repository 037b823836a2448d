//! The resolved configuration of one model: environment, costs, reward variants, learner and
//! training budget. Plain data with serde derives; the harness parses TOML into it and the core
//! validates the ranges (`Config::validate`), naming the dotted key of any bad value.

use serde::{Deserialize, Serialize};

use crate::error::{config_err, Result};

/// Which vehicle model a configuration describes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvKind {
    /// Adaptive cruise control (SPEC section 2).
    Acc,
    /// Lane change on the dynamic bicycle model (SPEC section 3).
    Lane,
}

impl EnvKind {
    pub fn name(self) -> &'static str {
        match self {
            EnvKind::Acc => "acc",
            EnvKind::Lane => "lane",
        }
    }
}

/// How the actor's output `a` in [-1, 1] becomes a physical action.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionMap {
    /// `u = clip(u_n·a, u_min, u_max)` with `u_n = max(|u_min|, |u_max|)`: `a = 0` means `u = 0`
    /// (SPEC section 1, the default).
    Symmetric,
    /// `u = u_min + (a + 1)/2·(u_max − u_min)`: the affine map onto the bounds.
    Affine,
}

/// Which learner trains the actor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LearnerKind {
    /// DDPG (Lillicrap et al. 2016), the reproduction's reference learner.
    Ddpg,
    /// TD3's additions (Fujimoto et al. 2018): twin critics, target smoothing, delayed actor.
    Td3,
}

/// One full configuration (`configs/acc.toml`, `configs/lane.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The vehicle model: "acc" or "lane".
    pub env: EnvKind,
    pub model: ModelConfig,
    /// ACC parameters; present exactly when `env = "acc"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub acc: Option<AccParams>,
    /// Lane-change parameters; present exactly when `env = "lane"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lane: Option<LaneParams>,
    pub envelope: EnvelopeConfig,
    pub cost: CostConfig,
    pub pi1: Pi1Config,
    pub pi2: Pi2Config,
    pub ddpg: DdpgConfig,
    pub train: TrainConfig,
}

/// What both models share: time grid, initial state, action bounds, observation scales.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Step length [s].
    pub dt_s: f64,
    /// Episode length `T` in steps.
    pub horizon: usize,
    /// `s_0`, one value per state component (SI units, radians).
    pub initial_state: Vec<f64>,
    /// Lower action bound (ACC m/s², lane change rad).
    pub u_min: f64,
    /// Upper action bound (ACC m/s², lane change rad).
    pub u_max: f64,
    /// "symmetric" (default) or "affine".
    pub action_map: ActionMap,
    /// The policy sees `state / obs_scale`, component by component.
    pub obs_scale: Vec<f64>,
}

/// ACC vehicle parameters (SPEC section 2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccParams {
    /// Time headway `h` [s].
    pub headway_s: f64,
    /// Actuator lag `τ` [s].
    pub lag_s: f64,
}

/// Bicycle-model parameters (SPEC section 3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LaneParams {
    /// Mass `m` [kg].
    pub mass_kg: f64,
    /// Yaw moment of inertia `I_z` [kg·m²].
    pub yaw_inertia_kgm2: f64,
    /// Front cornering stiffness `k_f` [N/rad] (negative by the paper's sign convention).
    pub k_front: f64,
    /// Rear cornering stiffness `k_r` [N/rad].
    pub k_rear: f64,
    /// Distance from the centre of mass to the front axle `l_f` [m].
    pub l_front_m: f64,
    /// Distance from the centre of mass to the rear axle `l_r` [m].
    pub l_rear_m: f64,
    /// Steering memory time constant `τ` [s]; with `τ = dt` Euler makes `δ_old' = δ`.
    pub lag_s: f64,
}

/// The training envelope (SPEC section 8).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeConfig {
    /// Terminate a training episode when the state leaves the envelope.
    pub enabled: bool,
    /// Largest allowed `|s_i|` per state component; `inf` leaves a component unbounded.
    pub max_abs: Vec<f64>,
    /// The terminal penalty: "base" (SPEC §8) or "variant".
    pub penalty: EnvelopePenalty,
}

/// What the terminal transition of an envelope exit is charged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvelopePenalty {
    /// `(T − t − 1)·C_base(s_{t+1}, u = 0, rate = 0)`, as SPEC §8 prints it.
    Base,
    /// The variant's own cost of staying at `s_{t+1}` with `u = 0`, rate 0 for the rest of the
    /// episode: for qua and abs the same as `base`; for pi1/pi2 it includes the integral term,
    /// which keeps growing while the error stays (else leaving the envelope is cheaper than
    /// staying, and the PI variants learn to leave).
    Variant,
}

/// Stage-cost weights and normalisers (SPEC sections 2 and 3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostConfig {
    /// `(w1, w2, w3)`: error, action, rate.
    pub weights: [f64; 3],
    /// Error normaliser (`e_nmax`, `y_nmax`) [m].
    pub err_nmax: f64,
    /// Action normaliser `u_n`.
    pub u_n: f64,
    /// Rate normaliser (`j_n` m/s³, `ρ_n` rad/s).
    pub rate_n: f64,
}

/// PI1: integral of `|err|` from `t_threshold` on (SPEC section 4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pi1Config {
    pub c_nmax: f64,
    pub t_threshold: usize,
    pub omega4: f64,
}

/// PI2: sigmoid-weighted integral of `|err|` (SPEC section 4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pi2Config {
    pub c_nmax: f64,
    /// The sigmoid's `a` in `κ(k) = 1/(1 + a·exp(T/2 − k))`.
    pub a: f64,
    pub omega4: f64,
}

/// Learner hyper-parameters (SPEC section 8).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DdpgConfig {
    /// "ddpg" or "td3".
    pub learner: LearnerKind,
    /// Hidden layer widths of actor and critic (ReLU).
    pub hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    /// Discount `γ`.
    pub gamma: f64,
    /// Polyak coefficient of the target networks.
    pub tau_polyak: f64,
    pub batch_size: usize,
    pub replay_capacity: usize,
    /// Environment steps with uniformly random actions before learning starts.
    pub warmup_steps: u64,
    /// Standard deviation of the Gaussian exploration noise on `a`.
    pub noise_sigma: f64,
    /// Clip the global gradient norm of each network to this value; 0 turns clipping off.
    pub grad_clip_norm: f64,
    /// Multiply every reward seen by the learner by this factor (1 = off).
    pub reward_scale: f64,
    /// Learning rates decay linearly to `lr × lr_final_fraction` over the episode budget (1 = off).
    pub lr_final_fraction: f64,
    /// Exploration noise decays linearly to `σ × noise_final_fraction` over the budget (1 = off).
    pub noise_final_fraction: f64,
    /// TD3: standard deviation of the target-policy smoothing noise.
    pub td3_target_noise: f64,
    /// TD3: clip of the target-policy smoothing noise.
    pub td3_noise_clip: f64,
    /// TD3: actor and targets update every this many critic updates.
    pub td3_policy_delay: u64,
}

/// Training budget and plumbing (SPEC sections 8 and 9).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Episode budget (warm-up episodes count).
    pub episodes: u64,
    /// Evaluate the deterministic policy every this many finished episodes.
    pub eval_every: u64,
    /// Environment instances stepped in lockstep.
    pub n_envs: usize,
    /// Steps each environment takes per round.
    pub steps_per_round: usize,
    /// Gradient updates per round; 0 means `n_envs × steps_per_round`.
    pub updates_per_round: usize,
    /// Write a checkpoint every this many finished episodes (0: only at the end).
    pub checkpoint_every: u64,
    /// Extra computation per environment step, in units of 1,000 `libm::sin` calls whose result
    /// is discarded: a benchmark aid that makes stepping expensive. 0 = off.
    pub extra_step_work: u64,
}

fn finite(key: &str, v: f64) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(config_err(key, "must be a finite number", v))
    }
}

fn positive(key: &str, v: f64) -> Result<()> {
    finite(key, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(config_err(key, "must be > 0", v))
    }
}

fn non_negative(key: &str, v: f64) -> Result<()> {
    finite(key, v)?;
    if v >= 0.0 {
        Ok(())
    } else {
        Err(config_err(key, "must be >= 0", v))
    }
}

fn in_unit(key: &str, v: f64, lo_open: bool) -> Result<()> {
    finite(key, v)?;
    let ok = if lo_open { v > 0.0 && v <= 1.0 } else { (0.0..=1.0).contains(&v) };
    if ok {
        Ok(())
    } else {
        Err(config_err(key, if lo_open { "must be in (0, 1]" } else { "must be in [0, 1]" }, v))
    }
}

fn at_least(key: &str, v: u64, min: u64) -> Result<()> {
    if v >= min {
        Ok(())
    } else {
        Err(config_err(key, format!("must be >= {min}"), v))
    }
}

impl DdpgConfig {
    /// Layer widths of the actor: observation, the hidden layers, one action.
    pub fn actor_sizes(&self, obs_dim: usize) -> Vec<usize> {
        [&[obs_dim][..], &self.hidden, &[1]].concat()
    }

    /// Layer widths of the critic: observation and action, the hidden layers, one value.
    pub fn critic_sizes(&self, obs_dim: usize) -> Vec<usize> {
        [&[obs_dim + 1][..], &self.hidden, &[1]].concat()
    }
}

impl Config {
    /// Number of state components of the configured model.
    pub fn state_dim(&self) -> usize {
        match self.env {
            EnvKind::Acc => 3,
            EnvKind::Lane => 6,
        }
    }

    /// `updates_per_round` with 0 resolved to `n_envs × steps_per_round`.
    pub fn updates_per_round(&self) -> usize {
        if self.train.updates_per_round == 0 {
            self.train.n_envs * self.train.steps_per_round
        } else {
            self.train.updates_per_round
        }
    }

    /// Check every range; the error names the dotted key.
    pub fn validate(&self) -> Result<()> {
        let m = &self.model;
        let dim = self.state_dim();
        positive("model.dt_s", m.dt_s)?;
        at_least("model.horizon", m.horizon as u64, 1)?;
        let vec_len = |key: &str, v: &[f64]| -> Result<()> {
            if v.len() == dim {
                Ok(())
            } else {
                Err(config_err(
                    key,
                    format!("must have {dim} entries, one per state component of `{}`", self.env.name()),
                    format!("{} entries", v.len()),
                ))
            }
        };
        vec_len("model.initial_state", &m.initial_state)?;
        for (i, v) in m.initial_state.iter().enumerate() {
            finite(&format!("model.initial_state[{i}]"), *v)?;
        }
        finite("model.u_min", m.u_min)?;
        finite("model.u_max", m.u_max)?;
        if m.u_min >= m.u_max {
            return Err(config_err("model.u_min", "must be < model.u_max", format!("{} >= {}", m.u_min, m.u_max)));
        }
        if m.action_map == ActionMap::Symmetric && !(m.u_min <= 0.0 && m.u_max >= 0.0) {
            return Err(config_err(
                "model.action_map",
                "\"symmetric\" needs u_min <= 0 <= u_max; use \"affine\"",
                format!("[{}, {}]", m.u_min, m.u_max),
            ));
        }
        vec_len("model.obs_scale", &m.obs_scale)?;
        for (i, v) in m.obs_scale.iter().enumerate() {
            positive(&format!("model.obs_scale[{i}]"), *v)?;
        }
        match self.env {
            EnvKind::Acc => {
                let p = self
                    .acc
                    .as_ref()
                    .ok_or_else(|| config_err("acc", "section [acc] is required when env = \"acc\"", "nothing"))?;
                if self.lane.is_some() {
                    return Err(config_err("lane", "section [lane] is not allowed when env = \"acc\"", "[lane]"));
                }
                non_negative("acc.headway_s", p.headway_s)?;
                positive("acc.lag_s", p.lag_s)?;
            }
            EnvKind::Lane => {
                let p = self
                    .lane
                    .as_ref()
                    .ok_or_else(|| config_err("lane", "section [lane] is required when env = \"lane\"", "nothing"))?;
                if self.acc.is_some() {
                    return Err(config_err("acc", "section [acc] is not allowed when env = \"lane\"", "[acc]"));
                }
                positive("lane.mass_kg", p.mass_kg)?;
                positive("lane.yaw_inertia_kgm2", p.yaw_inertia_kgm2)?;
                finite("lane.k_front", p.k_front)?;
                finite("lane.k_rear", p.k_rear)?;
                positive("lane.l_front_m", p.l_front_m)?;
                positive("lane.l_rear_m", p.l_rear_m)?;
                positive("lane.lag_s", p.lag_s)?;
                if m.initial_state[2] <= 0.0 {
                    return Err(config_err(
                        "model.initial_state[2]",
                        "the longitudinal speed must be > 0 (the tyre model divides by it)",
                        m.initial_state[2],
                    ));
                }
            }
        }
        vec_len("envelope.max_abs", &self.envelope.max_abs)?;
        for (i, v) in self.envelope.max_abs.iter().enumerate() {
            if v.is_nan() || *v <= 0.0 {
                return Err(config_err(&format!("envelope.max_abs[{i}]"), "must be > 0 (inf = unbounded)", v));
            }
        }
        let c = &self.cost;
        for (i, w) in c.weights.iter().enumerate() {
            non_negative(&format!("cost.weights[{i}]"), *w)?;
        }
        positive("cost.err_nmax", c.err_nmax)?;
        positive("cost.u_n", c.u_n)?;
        positive("cost.rate_n", c.rate_n)?;
        positive("pi1.c_nmax", self.pi1.c_nmax)?;
        non_negative("pi1.omega4", self.pi1.omega4)?;
        if self.pi1.t_threshold >= m.horizon {
            return Err(config_err("pi1.t_threshold", "must be < model.horizon", self.pi1.t_threshold));
        }
        positive("pi2.c_nmax", self.pi2.c_nmax)?;
        positive("pi2.a", self.pi2.a)?;
        non_negative("pi2.omega4", self.pi2.omega4)?;
        let d = &self.ddpg;
        if d.hidden.is_empty() || d.hidden.contains(&0) {
            return Err(config_err(
                "ddpg.hidden",
                "must list at least one layer width, each >= 1",
                format!("{:?}", d.hidden),
            ));
        }
        positive("ddpg.actor_lr", d.actor_lr)?;
        positive("ddpg.critic_lr", d.critic_lr)?;
        in_unit("ddpg.gamma", d.gamma, false)?;
        in_unit("ddpg.tau_polyak", d.tau_polyak, true)?;
        at_least("ddpg.batch_size", d.batch_size as u64, 1)?;
        at_least("ddpg.replay_capacity", d.replay_capacity as u64, d.batch_size as u64)?;
        non_negative("ddpg.noise_sigma", d.noise_sigma)?;
        non_negative("ddpg.grad_clip_norm", d.grad_clip_norm)?;
        positive("ddpg.reward_scale", d.reward_scale)?;
        in_unit("ddpg.lr_final_fraction", d.lr_final_fraction, false)?;
        in_unit("ddpg.noise_final_fraction", d.noise_final_fraction, false)?;
        non_negative("ddpg.td3_target_noise", d.td3_target_noise)?;
        non_negative("ddpg.td3_noise_clip", d.td3_noise_clip)?;
        at_least("ddpg.td3_policy_delay", d.td3_policy_delay, 1)?;
        let t = &self.train;
        at_least("train.episodes", t.episodes, 1)?;
        at_least("train.eval_every", t.eval_every, 1)?;
        at_least("train.n_envs", t.n_envs as u64, 1)?;
        at_least("train.steps_per_round", t.steps_per_round as u64, 1)?;
        Ok(())
    }
}
