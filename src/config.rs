//! The resolved configuration of one model: environment, costs, reward variants, learner and
//! training budget. Plain data with serde derives; the harness parses TOML into it and the core
//! validates the ranges (`Config::validate`), naming the dotted key of any bad value.

use serde::{Deserialize, Serialize};

use crate::error::{config_err, Error, Result};

/// Which vehicle model a configuration describes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvKind {
    /// Adaptive cruise control (docs/spec.md §2).
    Acc,
    /// Lane change on the dynamic bicycle model (docs/spec.md §3).
    Lane,
}

impl EnvKind {
    /// Number of state components: ACC `(e, e_v, a_r)`, lane change `(y, φ, u, v, ω, δ_old)`.
    pub fn state_dim(self) -> usize {
        match self {
            EnvKind::Acc => 3,
            EnvKind::Lane => 6,
        }
    }

    /// The name as the `env` key and `--env` spell it.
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
    /// (docs/spec.md §1, the default).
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
///
/// The vehicle model is one [`Vehicle`] value, so a configuration cannot name one model and carry
/// the other's parameters (or none). On disk the model is still `env = "acc"` plus an `[acc]`
/// section: serde goes through the private `ConfigText` mirror, whose field order is the canonical
/// text's order, so the text (and every run directory's config hash over it) stays as it was.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ConfigText", into = "ConfigText")]
pub struct Config {
    /// Time grid, initial state, action bounds and observation scales (`[model]`).
    pub model: ModelConfig,
    /// The vehicle model and its own parameters (TOML: `env` and the `[acc]` or `[lane]` section).
    pub vehicle: Vehicle,
    /// The training envelope (`[envelope]`).
    pub envelope: EnvelopeConfig,
    /// Stage-cost weights and normalisers (`[cost]`).
    pub cost: CostConfig,
    /// PI1's parameters (`[pi1]`).
    pub pi1: Pi1Config,
    /// PI2's parameters (`[pi2]`).
    pub pi2: Pi2Config,
    /// What both PI variants share (`[pi]`): the PI-weight curriculum (docs/spec.md §8.1).
    pub pi: PiConfig,
    /// Learner hyper-parameters (`[ddpg]`).
    pub ddpg: DdpgConfig,
    /// The critic's loss and value normalisation (`[critic]`, docs/spec.md §8.1 b, c).
    pub critic: CriticConfig,
    /// Training budget and plumbing (`[train]`).
    pub train: TrainConfig,
    /// The rival method's parameters (`[iasa]`, docs/spec.md §12): read only by `--reward iasa`.
    pub iasa: IasaConfig,
}

/// Which vehicle model a configuration describes, with that model's parameters.
#[derive(Clone, Debug, PartialEq)]
pub enum Vehicle {
    /// Adaptive cruise control (docs/spec.md §2).
    Acc(AccParams),
    /// Lane change on the dynamic bicycle model (docs/spec.md §3).
    Lane(LaneParams),
}

impl Vehicle {
    /// The model's name as the `env` key spells it.
    pub fn kind(&self) -> EnvKind {
        match self {
            Vehicle::Acc(_) => EnvKind::Acc,
            Vehicle::Lane(_) => EnvKind::Lane,
        }
    }
}

/// The configuration as the TOML text spells it: `env` plus an optional section per model.
/// Only serde sees this; `Config` is what the code holds.
#[derive(Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ConfigText {
    env: EnvKind,
    model: ModelConfig,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    acc: Option<AccParams>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    lane: Option<LaneParams>,
    envelope: EnvelopeConfig,
    cost: CostConfig,
    pi1: Pi1Config,
    pi2: Pi2Config,
    // A section whose every key is off is left out of the canonical text, so the text (and the
    // config hash over it) of a configuration that uses no stabiliser is what it was before.
    #[serde(default, skip_serializing_if = "PiConfig::is_off")]
    pi: PiConfig,
    ddpg: DdpgConfig,
    #[serde(default, skip_serializing_if = "CriticConfig::is_off")]
    critic: CriticConfig,
    train: TrainConfig,
    // The rival method's section (docs/spec.md §12), left out of the canonical text at its
    // defaults; the config hash of a run of another method leaves it out whatever it holds
    // (`harness/src/rundir.rs::config_hash`), so no existing hash changes.
    #[serde(default, skip_serializing_if = "IasaConfig::is_default")]
    iasa: IasaConfig,
}

impl TryFrom<ConfigText> for Config {
    type Error = Error;

    fn try_from(t: ConfigText) -> Result<Config> {
        let vehicle = match (t.env, t.acc, t.lane) {
            (EnvKind::Acc, Some(p), None) => Vehicle::Acc(p),
            (EnvKind::Lane, None, Some(p)) => Vehicle::Lane(p),
            (EnvKind::Acc, None, _) => {
                return Err(config_err("acc", "section `[acc]` is required when `env` = \"acc\"", "no [acc]"))
            }
            (EnvKind::Lane, _, None) => {
                return Err(config_err("lane", "section `[lane]` is required when `env` = \"lane\"", "no [lane]"))
            }
            (EnvKind::Acc, Some(_), Some(_)) => {
                return Err(config_err("lane", "section `[lane]` is not allowed when `env` = \"acc\"", "[lane]"))
            }
            (EnvKind::Lane, Some(_), Some(_)) => {
                return Err(config_err("acc", "section `[acc]` is not allowed when `env` = \"lane\"", "[acc]"))
            }
        };
        Ok(Config {
            model: t.model,
            vehicle,
            envelope: t.envelope,
            cost: t.cost,
            pi1: t.pi1,
            pi2: t.pi2,
            pi: t.pi,
            ddpg: t.ddpg,
            critic: t.critic,
            train: t.train,
            iasa: t.iasa,
        })
    }
}

impl From<Config> for ConfigText {
    fn from(c: Config) -> ConfigText {
        let env = c.vehicle.kind();
        let (acc, lane) = match c.vehicle {
            Vehicle::Acc(p) => (Some(p), None),
            Vehicle::Lane(p) => (None, Some(p)),
        };
        ConfigText {
            env,
            model: c.model,
            acc,
            lane,
            envelope: c.envelope,
            cost: c.cost,
            pi1: c.pi1,
            pi2: c.pi2,
            pi: c.pi,
            ddpg: c.ddpg,
            critic: c.critic,
            train: c.train,
            iasa: c.iasa,
        }
    }
}

/// What both models share: time grid, initial state, action bounds, observation scales.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Step length \[s\].
    pub dt_s: f64,
    /// Episode length `T` in steps; 1 to [`limits::HORIZON`] (trajectories and the optimal
    /// baseline's programme grow with it).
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
    /// Beyond the paper (docs/spec.md §8.1 e), off by default: append `t/T` and `c_I/c_nmax` to
    /// the observation (two more actor and critic inputs). The paper's policy observes neither.
    #[serde(default, skip_serializing_if = "is_false")]
    pub observe_time_and_integral: bool,
}

fn is_false(v: &bool) -> bool {
    !*v
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// ACC vehicle parameters (docs/spec.md §2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccParams {
    /// Time headway `h` \[s\].
    pub headway_s: f64,
    /// Actuator lag `τ` \[s\].
    pub lag_s: f64,
}

/// Bicycle-model parameters (docs/spec.md §3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LaneParams {
    /// Mass `m` \[kg\].
    pub mass_kg: f64,
    /// Yaw moment of inertia `I_z` [kg·m²].
    pub yaw_inertia_kgm2: f64,
    /// Front cornering stiffness `k_f` [N/rad] (negative by the paper's sign convention).
    pub k_front: f64,
    /// Rear cornering stiffness `k_r` [N/rad].
    pub k_rear: f64,
    /// Distance from the centre of mass to the front axle `l_f` \[m\].
    pub l_front_m: f64,
    /// Distance from the centre of mass to the rear axle `l_r` \[m\].
    pub l_rear_m: f64,
    /// Steering memory time constant `τ` \[s\]; with `τ = dt` Euler makes `δ_old' = δ`.
    pub lag_s: f64,
}

/// The training envelope (docs/spec.md §8).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeConfig {
    /// Terminate a training episode when the state leaves the envelope.
    pub enabled: bool,
    /// Largest allowed `|s_i|` per state component; `inf` leaves a component unbounded.
    pub max_abs: Vec<f64>,
    /// The terminal penalty: "base" (docs/spec.md §8) or "variant".
    pub penalty: EnvelopePenalty,
    /// Clip the terminal penalty to at most this (docs/spec.md §8.1 d); 0 or `inf` = off (the
    /// default). A stabiliser: exit penalties reach 1e5–1e6 against per-step costs of 1e-4.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub penalty_cap: f64,
}

impl EnvelopeConfig {
    /// The cap in force, if any (`penalty_cap` 0 or `inf` is off).
    pub fn cap(&self) -> Option<f64> {
        (self.penalty_cap > 0.0 && self.penalty_cap.is_finite()).then_some(self.penalty_cap)
    }
}

/// What the terminal transition of an envelope exit is charged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvelopePenalty {
    /// `(T − t − 1)·C_base(s_{t+1}, u = 0, rate = 0)`, as docs/spec.md §8 prints it.
    Base,
    /// The variant's own cost of staying at `s_{t+1}` with `u = 0`, rate 0 for the rest of the
    /// episode: for qua and abs the same as `base`; for pi1/pi2 it includes the integral term,
    /// which keeps growing while the error stays (else leaving the envelope is cheaper than
    /// staying, and the PI variants learn to leave).
    Variant,
}

/// Stage-cost weights and normalisers (docs/spec.md §2 and §3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostConfig {
    /// `(w1, w2, w3)`: error, action, rate.
    pub weights: [f64; 3],
    /// Error normaliser (`e_nmax`, `y_nmax`) \[m\].
    pub err_nmax: f64,
    /// Action normaliser `u_n`.
    pub u_n: f64,
    /// Rate normaliser (`j_n` m/s³, `ρ_n` rad/s).
    pub rate_n: f64,
}

/// PI1: integral of `|err|` from `t_threshold` on (docs/spec.md §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pi1Config {
    /// Normaliser of the integral `c_I` \[m\].
    pub c_nmax: f64,
    /// First transition whose error enters the integral; must be < `model.horizon`.
    pub t_threshold: usize,
    /// Weight `ω4` of the integral term.
    pub omega4: f64,
}

/// PI2: sigmoid-weighted integral of `|err|` (docs/spec.md §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pi2Config {
    /// Normaliser of the integral `c_I` \[m\].
    pub c_nmax: f64,
    /// The sigmoid's `a` in `κ(k) = 1/(1 + a·exp(T/2 − k))`.
    pub a: f64,
    /// Weight `ω4` of the integral term.
    pub omega4: f64,
}

/// What both PI variants share (docs/spec.md §8.1).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PiConfig {
    /// PI-weight curriculum: `ω4` ramps linearly from 0 to its configured value over this
    /// fraction of the training budget (the schedules' progress), then stays; 0 = off (the
    /// default). The integral term matters only once the transient is learnt.
    #[serde(default)]
    pub omega4_ramp_fraction: f64,
}

impl PiConfig {
    /// Every key at its off value (the section is then left out of the canonical text).
    pub fn is_off(&self) -> bool {
        *self == PiConfig::default()
    }

    /// The factor on `ω4` at training progress `p ∈ [0, 1]`: `min(1, p/f)` with
    /// `f = omega4_ramp_fraction`, exactly 1 when the ramp is off.
    pub fn omega4_factor(&self, progress: f64) -> f64 {
        let f = self.omega4_ramp_fraction;
        if f > 0.0 {
            (progress / f).min(1.0)
        } else {
            1.0
        }
    }
}

/// Learner hyper-parameters (docs/spec.md §8).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DdpgConfig {
    /// "ddpg" or "td3".
    pub learner: LearnerKind,
    /// Hidden layer widths of actor and critic (ReLU): 1 to [`limits::HIDDEN_LAYERS`] layers,
    /// each 1 to [`limits::HIDDEN_WIDTH`] wide (the learner keeps about a dozen copies of every
    /// weight matrix: networks, targets, Adam moments, gradients).
    pub hidden: Vec<usize>,
    /// Adam learning rate of the actor.
    pub actor_lr: f64,
    /// Adam learning rate of the critic(s).
    pub critic_lr: f64,
    /// Discount `γ`.
    pub gamma: f64,
    /// Polyak coefficient of the target networks.
    pub tau_polyak: f64,
    /// Minibatch size; 1 to [`limits::BATCH_SIZE`] (a minibatch's activations are held per layer).
    pub batch_size: usize,
    /// Replay ring size in transitions; `batch_size` to [`limits::REPLAY_CAPACITY`] (the buffer
    /// grows to it, about 120 bytes a transition).
    pub replay_capacity: usize,
    /// Environment steps with uniformly random actions before learning starts; at most
    /// [`limits::WARMUP_STEPS`] (a step count, for a readable error on a typo).
    pub warmup_steps: u64,
    /// Standard deviation of the Gaussian exploration noise on `a`.
    pub noise_sigma: f64,
    /// Clip the global gradient norm of each network to this value; 0 turns clipping off.
    pub grad_clip_norm: f64,
    /// Multiply every reward seen by the learner by this factor (1 = off).
    pub reward_scale: f64,
    /// Learning rates decay linearly to `lr × lr_final_fraction` over the step budget `train.env_steps` (1 = off).
    pub lr_final_fraction: f64,
    /// Exploration noise decays linearly to `σ × noise_final_fraction` over the budget (1 = off).
    pub noise_final_fraction: f64,
    /// TD3: standard deviation of the target-policy smoothing noise.
    pub td3_target_noise: f64,
    /// TD3: clip of the target-policy smoothing noise.
    pub td3_noise_clip: f64,
    /// TD3: actor and targets update every this many critic updates; 1 to
    /// [`limits::TD3_POLICY_DELAY`].
    pub td3_policy_delay: u64,
    /// The learner's floating-point precision, "f64" (the default) or "f32" (docs/spec.md §9.1):
    /// networks, targets, Adam moments, the TD-target arithmetic and the replay's transitions;
    /// environments, rewards, metrics, evaluation and the optimal baseline stay f64. Left out of
    /// the canonical text (and so of the config hash) at "f64", so that every configuration
    /// written before the key existed keeps its hash; and never in a checkpoint's binary
    /// encoding (see [`Precision`]).
    #[serde(default, skip_serializing_if = "Precision::is_f64")]
    pub precision: Precision,
}

/// The learner's floating-point precision (`ddpg.precision`).
///
/// In text (TOML, JSON: human-readable formats) it is the string "f64" or "f32". In a binary
/// format (a checkpoint's postcard payload, inside the learner's `DdpgConfig`) it takes no bytes
/// at all: a learner's precision is its type (`Learner<f64>` or `Learner<f32>`), which sets the
/// field when it is decoded, and the f64 learner's encoding stays what it was before the key
/// existed, so every checkpoint written before still loads (checkpoint format 2 unchanged).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Precision {
    /// IEEE binary64 (the default).
    #[default]
    F64,
    /// IEEE binary32.
    F32,
}

impl Precision {
    /// Both, in the order `verify` and `bench` report them.
    pub const ALL: [Precision; 2] = [Precision::F64, Precision::F32];

    /// The name the key spells: "f64" or "f32".
    pub fn name(self) -> &'static str {
        match self {
            Precision::F64 => "f64",
            Precision::F32 => "f32",
        }
    }

    /// Whether this is the default (the key is then left out of the canonical text).
    pub fn is_f64(&self) -> bool {
        *self == Precision::F64
    }
}

impl Serialize for Precision {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        if s.is_human_readable() {
            s.serialize_str(self.name())
        } else {
            s.serialize_unit()
        }
    }
}

impl<'de> Deserialize<'de> for Precision {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Precision, D::Error> {
        use serde::de::Error as _;
        if d.is_human_readable() {
            let s = String::deserialize(d)?;
            match s.as_str() {
                "f64" => Ok(Precision::F64),
                "f32" => Ok(Precision::F32),
                other => Err(D::Error::unknown_variant(other, &["f64", "f32"])),
            }
        } else {
            // No bytes: the learner that holds this configuration sets it from its own type.
            <()>::deserialize(d)?;
            Ok(Precision::F64)
        }
    }
}

/// The critic's regression loss.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CriticLoss {
    /// `mean (Q − y)²` (docs/spec.md §8, the default).
    #[default]
    Mse,
    /// The Huber loss with threshold `critic.huber_delta`, scaled so that it equals the squared
    /// error below the threshold (docs/spec.md §8.1 c).
    Huber,
}

/// How the critic's targets are normalised.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ValueNorm {
    /// Raw targets (the default).
    #[default]
    Off,
    /// PopArt (van Hasselt et al. 2016): running target statistics, the critic's output layer
    /// rescaled so its unnormalised outputs are preserved (docs/spec.md §8.1 b).
    Popart,
}

/// The critic's loss and value normalisation (docs/spec.md §8.1 b, c): stabilisers, all off by
/// default. Not part of `[ddpg]` because `DdpgConfig` travels inside checkpoints, whose binary
/// encoding cannot leave a field out, while the canonical text must leave every off key out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticConfig {
    /// "mse" (the default) or "huber".
    #[serde(default)]
    pub loss: CriticLoss,
    /// Huber threshold `δ` on the residual `Q − y` (normalised units with PopArt); > 0, `inf` is
    /// the squared error. Default 1.
    #[serde(default = "CriticConfig::default_huber_delta")]
    pub huber_delta: f64,
    /// "off" (the default) or "popart".
    #[serde(default)]
    pub value_norm: ValueNorm,
    /// PopArt's step size `β` for the running moments of the targets, in (0, 1]. Default 1e-4.
    #[serde(default = "CriticConfig::default_popart_beta")]
    pub popart_beta: f64,
}

impl Default for CriticConfig {
    fn default() -> CriticConfig {
        CriticConfig {
            loss: CriticLoss::Mse,
            huber_delta: CriticConfig::default_huber_delta(),
            value_norm: ValueNorm::Off,
            popart_beta: CriticConfig::default_popart_beta(),
        }
    }
}

impl CriticConfig {
    fn default_huber_delta() -> f64 {
        1.0
    }

    fn default_popart_beta() -> f64 {
        1e-4
    }

    /// Every key at its default (the section is then left out of the canonical text).
    pub fn is_off(&self) -> bool {
        *self == CriticConfig::default()
    }
}

/// Integral-action state augmentation (IASA), the rival method of docs/spec.md §12 (Weber,
/// Schenke & Wallscheid, IEEE Access 11, 2023), run with `--reward iasa` on the quadratic task
/// reward. Defaults from the authors' public implementation, repository
/// `upb-lea/openmodelica-microgrid-gym`: the wrapper `experiments/P10/env/env_wrapper_P10.py`
/// (`FeatureWrapper`, `FeatureWrapper_pastVals`: integrator and anti-windup gains default to the
/// step `net.ts`, the penalties `−|a|^0.5·(1 − γ)/3`, the linear fade from `t_start_penalty` to the
/// end of `number_learing_steps`) and the best trial's hyper-parameters in
/// `experiments/P10/retrain_agent.py` (trial 956: `penalty_I_weight = 1.46321`,
/// `penalty_P_weight = 0.662572`, `t_start_penalty_I = t_start_penalty_P = 100000` of 200,000
/// learning steps, `number_past_vals = 18` for the "past" wrapper). Every key is read only by
/// IASA runs; the section is left out of the canonical text while every key is at its default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IasaConfig {
    /// `s_I ← s_I + g_I·a_I·Δt`: the integrator's gain on the step `Δt` (`model.dt_s`); the
    /// authors' default `integrator_weight = net.ts` is `g_I = 1`.
    #[serde(default = "IasaConfig::one")]
    pub integrator_gain: f64,
    /// Anti-windup `s_I ← s_I + g_A·(u_clip − u)·Δt` when the applied action is clipped; the
    /// authors' default `antiwindup_weight = net.ts` is `g_A = 1`.
    #[serde(default = "IasaConfig::one")]
    pub antiwindup_gain: f64,
    /// `w_I`, the weight of the integral action's penalty (trial 956: 1.46321).
    #[serde(default = "IasaConfig::default_w_i")]
    pub penalty_i_weight: f64,
    /// `w_P`, the weight of the proportional action's penalty (trial 956: 0.662572).
    #[serde(default = "IasaConfig::default_w_p")]
    pub penalty_p_weight: f64,
    /// The penalties `p = −|a|^e·(1 − γ)/d`: the exponent `e` (the authors' 0.5).
    #[serde(default = "IasaConfig::default_exponent")]
    pub penalty_exponent: f64,
    /// The divisor `d` (the authors' 3: their action has three phases, summed and divided by 3).
    #[serde(default = "IasaConfig::default_divisor")]
    pub penalty_divisor: f64,
    /// Where the penalties' weight factor `k` starts falling, as a fraction of the step budget
    /// (`train.env_steps`): `k = 1` before, then linear to 0 at the end of the budget (trial 956:
    /// 100,000 of 200,000 steps, 0.5). In `[0, 1]`; 1 keeps `k = 1` throughout.
    #[serde(default = "IasaConfig::default_start")]
    pub penalty_fade_start_fraction: f64,
    /// The "past" variant: also observe the tracked error of the last `n` steps (0 = the plain
    /// wrapper, the default; the authors' best "past" trial used 18). At most
    /// [`limits::IASA_PAST`].
    #[serde(default)]
    pub past_errors: usize,
}

impl Default for IasaConfig {
    fn default() -> IasaConfig {
        IasaConfig {
            integrator_gain: 1.0,
            antiwindup_gain: 1.0,
            penalty_i_weight: IasaConfig::default_w_i(),
            penalty_p_weight: IasaConfig::default_w_p(),
            penalty_exponent: IasaConfig::default_exponent(),
            penalty_divisor: IasaConfig::default_divisor(),
            penalty_fade_start_fraction: IasaConfig::default_start(),
            past_errors: 0,
        }
    }
}

impl IasaConfig {
    fn one() -> f64 {
        1.0
    }
    fn default_w_i() -> f64 {
        1.46321
    }
    fn default_w_p() -> f64 {
        0.662572
    }
    fn default_exponent() -> f64 {
        0.5
    }
    fn default_divisor() -> f64 {
        3.0
    }
    fn default_start() -> f64 {
        0.5
    }

    /// Every key at its default (the section is then left out of the canonical text).
    pub fn is_default(&self) -> bool {
        *self == IasaConfig::default()
    }

    /// The penalties' weight factor `k` at training progress `p ∈ [0, 1]` (docs/spec.md §12):
    /// 1 up to the start fraction `s`, then `(1 − p)/(1 − s)`, 0 at the end of the budget.
    pub fn fade(&self, progress: f64) -> f64 {
        let s = self.penalty_fade_start_fraction;
        if progress <= s {
            1.0
        } else {
            ((1.0 - progress) / (1.0 - s)).clamp(0.0, 1.0)
        }
    }

    /// Whether the fade is laid over the budget (a run with another budget is another run).
    pub fn follows_budget(&self) -> bool {
        self.penalty_fade_start_fraction < 1.0 && (self.penalty_i_weight > 0.0 || self.penalty_p_weight > 0.0)
    }
}

/// Training budget and plumbing (docs/spec.md §8 and §9).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The budget in environment steps, summed over the `n_envs` instances (warm-up steps count),
    /// like Stable-Baselines3's `total_timesteps`: every reward variant gets the same number of
    /// transitions however its episodes end; episodes are counted, not budgeted. Training runs
    /// whole rounds (`n_envs × steps_per_round` steps each) until the count reaches the budget,
    /// so it may overshoot by less than one round. 1 to [`limits::ENV_STEPS`].
    pub env_steps: u64,
    /// Evaluate the deterministic policy at the end of the first round whose cumulative step
    /// count crosses a multiple of this many environment steps; 1 to [`limits::EVERY`].
    pub eval_every_steps: u64,
    /// Environment instances stepped in lockstep; 1 to [`limits::N_ENVS`] (one runner each).
    pub n_envs: usize,
    /// Steps each environment takes per round; 1 to [`limits::STEPS_PER_ROUND`], and
    /// `n_envs × steps_per_round` at most [`limits::TRANSITIONS_PER_ROUND`] (a round buffers them).
    pub steps_per_round: usize,
    /// Gradient updates per round; 0 means `n_envs × steps_per_round`; at most
    /// [`limits::UPDATES_PER_ROUND`].
    pub updates_per_round: usize,
    /// Write a checkpoint at the end of the first round whose cumulative step count crosses a
    /// multiple of this many environment steps (0: only at the end); at most [`limits::EVERY`].
    pub checkpoint_every_steps: u64,
    /// Extra computation per environment step, in units of 1,000 `libm::sin` calls whose result
    /// is discarded: a benchmark aid that makes stepping expensive. 0 = off; at most
    /// [`limits::EXTRA_STEP_WORK`].
    pub extra_step_work: u64,
    /// Rate of an exponential average of the actor's parameters kept beside training and
    /// evaluated at the end as a third policy (summary.json `average`, `pireward eval
    /// --average`): after every update `avg ← (1 − r)·avg + r·actor`, element by element as the
    /// targets' Polyak averaging computes it, from the initial actor. It changes no bit of
    /// training. In [0, 1); 0 (the default) = off, and then left out of the canonical text, so
    /// that the config hash is what it was before the key existed (docs/recipe.md, session 8).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub actor_average_rate: f64,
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

/// Upper bounds on every size that allocates or sets a loop count (docs/spec.md §10). Each is
/// far above any setting the reproduction uses, and low enough that a run within all of them fits
/// in a few GB: a typo such as `model.horizon=99999999999` is refused with the key's name instead
/// of aborting on a failed allocation.
pub mod limits {
    /// `model.horizon`: trajectories and the optimal baseline's programme (≈ `(dim + 1)·T`
    /// variables) grow with `T`; the paper uses 600 and 150 steps.
    pub const HORIZON: usize = 100_000;
    /// `ddpg.hidden`: at most this many hidden layers (the paper uses 2).
    pub const HIDDEN_LAYERS: usize = 8;
    /// `ddpg.hidden[i]`: at most this many units per layer (the paper uses 64); a 1024-wide layer
    /// pair is 1M weights, and the learner keeps about a dozen copies of each network's weights.
    pub const HIDDEN_WIDTH: usize = 1024;
    /// `ddpg.batch_size`: the minibatch's activations are `batch × Σ widths` per network (the
    /// paper's 128 and the smoke configs' 32 are far below).
    pub const BATCH_SIZE: usize = 8192;
    /// `ddpg.replay_capacity`: the buffer grows to this many transitions, about 120 bytes each
    /// (≈ 1.2 GB at the bound); the configs use 10⁶, more than any run's step budget.
    pub const REPLAY_CAPACITY: usize = 10_000_000;
    /// `ddpg.warmup_steps`: a step count, compared with the run's step counter (default 1000).
    pub const WARMUP_STEPS: u64 = 1_000_000_000;
    /// `ddpg.td3_policy_delay`: critic updates per actor update (TD3 uses 2).
    pub const TD3_POLICY_DELAY: u64 = 1_000_000;
    /// `train.env_steps`: the learning curve and the per-episode records grow with it (the
    /// paper's 200 and 400 episodes are at most 120,000 and 60,000 steps).
    pub const ENV_STEPS: u64 = 10_000_000;
    /// `train.eval_every_steps` and `train.checkpoint_every_steps`: cadences in environment
    /// steps; a value above `train.env_steps` simply never fires, so the bound only keeps the
    /// number readable.
    pub const EVERY: u64 = ENV_STEPS;
    /// `train.n_envs`: one environment runner (state, reward accumulator, random stream) each;
    /// the multi-process benchmarks use at most 64.
    pub const N_ENVS: usize = 4096;
    /// `train.steps_per_round`: steps per environment per round.
    pub const STEPS_PER_ROUND: usize = 100_000;
    /// `n_envs × steps_per_round`: the transitions one round buffers (≈ 200 bytes each).
    pub const TRANSITIONS_PER_ROUND: usize = 1_000_000;
    /// `train.updates_per_round`: gradient updates per round (0 = one per transition).
    pub const UPDATES_PER_ROUND: usize = 1_000_000;
    /// `train.extra_step_work`: thousands of discarded `sin` calls per step (a benchmark aid).
    pub const EXTRA_STEP_WORK: u64 = 100_000;
    /// `iasa.past_errors`: past errors observed by IASA's "past" variant (each an observation
    /// component carried in every transition; the authors' best trial used 18).
    pub const IASA_PAST: usize = 20;
}

fn at_most(key: &str, v: u64, max: u64, why: &str) -> Result<()> {
    if v <= max {
        Ok(())
    } else {
        Err(config_err(key, format!("must be <= {max} ({why})"), v))
    }
}

fn in_range(key: &str, v: u64, min: u64, max: u64, why: &str) -> Result<()> {
    at_least(key, v, min)?;
    at_most(key, v, max, why)
}

impl Config {
    /// Which vehicle model this configuration describes.
    pub fn env(&self) -> EnvKind {
        self.vehicle.kind()
    }

    /// Number of state components of the configured model.
    pub fn state_dim(&self) -> usize {
        self.env().state_dim()
    }

    /// Number of observation components: the state's, plus `t/T` and `c_I/c_nmax` when
    /// `model.observe_time_and_integral` is on.
    pub fn obs_dim(&self) -> usize {
        self.state_dim() + if self.model.observe_time_and_integral { 2 } else { 0 }
    }

    /// Whether anything is laid over the training budget (a learning-rate or noise schedule, or
    /// the PI-weight curriculum): a run with another budget is then another run, so `--resume`
    /// may not extend it.
    pub fn schedules_follow_budget(&self) -> bool {
        self.ddpg.lr_final_fraction != 1.0
            || self.ddpg.noise_final_fraction != 1.0
            || self.pi.omega4_ramp_fraction > 0.0
    }

    /// `updates_per_round` with 0 resolved to `n_envs × steps_per_round`.
    pub fn updates_per_round(&self) -> usize {
        if self.train.updates_per_round == 0 {
            self.train.n_envs * self.train.steps_per_round
        } else {
            self.train.updates_per_round
        }
    }

    /// Check every range and every size bound ([`limits`]); the error names the dotted key.
    /// Sizes are checked before the relations between them, so an oversized value is refused under
    /// its own name (not as "replay_capacity must be >= batch_size").
    pub fn validate(&self) -> Result<()> {
        let m = &self.model;
        let dim = self.state_dim();
        positive("model.dt_s", m.dt_s)?;
        in_range("model.horizon", m.horizon as u64, 1, limits::HORIZON as u64, "trajectories grow with it")?;
        let env_name = self.env().name();
        let vec_len = |key: &str, v: &[f64]| -> Result<()> {
            if v.len() == dim {
                Ok(())
            } else {
                Err(config_err(
                    key,
                    format!("must have {dim} entries, one per state component of `{env_name}`"),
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
                "\"symmetric\" needs `model.u_min` <= 0 <= `model.u_max`; use \"affine\"",
                format!("[{}, {}]", m.u_min, m.u_max),
            ));
        }
        vec_len("model.obs_scale", &m.obs_scale)?;
        for (i, v) in m.obs_scale.iter().enumerate() {
            positive(&format!("model.obs_scale[{i}]"), *v)?;
        }
        match &self.vehicle {
            Vehicle::Acc(p) => {
                non_negative("acc.headway_s", p.headway_s)?;
                positive("acc.lag_s", p.lag_s)?;
            }
            Vehicle::Lane(p) => {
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
            return Err(config_err("pi1.t_threshold", "must be < `model.horizon`", self.pi1.t_threshold));
        }
        positive("pi2.c_nmax", self.pi2.c_nmax)?;
        positive("pi2.a", self.pi2.a)?;
        non_negative("pi2.omega4", self.pi2.omega4)?;
        in_unit("pi.omega4_ramp_fraction", self.pi.omega4_ramp_fraction, false)?;
        if self.envelope.penalty_cap.is_nan() || self.envelope.penalty_cap < 0.0 {
            return Err(config_err("envelope.penalty_cap", "must be >= 0 (0 or inf = off)", self.envelope.penalty_cap));
        }
        let d = &self.ddpg;
        if d.hidden.is_empty() || d.hidden.len() > limits::HIDDEN_LAYERS {
            return Err(config_err(
                "ddpg.hidden",
                format!("must list 1 to {} hidden layer widths", limits::HIDDEN_LAYERS),
                format!("{} layers", d.hidden.len()),
            ));
        }
        for (i, w) in d.hidden.iter().enumerate() {
            in_range(
                &format!("ddpg.hidden[{i}]"),
                *w as u64,
                1,
                limits::HIDDEN_WIDTH as u64,
                "the learner keeps about a dozen copies of each layer's weights",
            )?;
        }
        positive("ddpg.actor_lr", d.actor_lr)?;
        positive("ddpg.critic_lr", d.critic_lr)?;
        in_unit("ddpg.gamma", d.gamma, false)?;
        in_unit("ddpg.tau_polyak", d.tau_polyak, true)?;
        in_range(
            "ddpg.batch_size",
            d.batch_size as u64,
            1,
            limits::BATCH_SIZE as u64,
            "a minibatch is held in memory",
        )?;
        at_most(
            "ddpg.replay_capacity",
            d.replay_capacity as u64,
            limits::REPLAY_CAPACITY as u64,
            "the buffer grows to this many transitions",
        )?;
        if d.replay_capacity < d.batch_size {
            return Err(config_err(
                "ddpg.replay_capacity",
                format!("must be >= `ddpg.batch_size` ({})", d.batch_size),
                d.replay_capacity,
            ));
        }
        at_most("ddpg.warmup_steps", d.warmup_steps, limits::WARMUP_STEPS, "a step count")?;
        non_negative("ddpg.noise_sigma", d.noise_sigma)?;
        non_negative("ddpg.grad_clip_norm", d.grad_clip_norm)?;
        positive("ddpg.reward_scale", d.reward_scale)?;
        in_unit("ddpg.lr_final_fraction", d.lr_final_fraction, false)?;
        in_unit("ddpg.noise_final_fraction", d.noise_final_fraction, false)?;
        non_negative("ddpg.td3_target_noise", d.td3_target_noise)?;
        non_negative("ddpg.td3_noise_clip", d.td3_noise_clip)?;
        in_range("ddpg.td3_policy_delay", d.td3_policy_delay, 1, limits::TD3_POLICY_DELAY, "an update count")?;
        let c = &self.critic;
        if c.huber_delta.is_nan() || c.huber_delta <= 0.0 {
            return Err(config_err("critic.huber_delta", "must be > 0 (inf = the squared error)", c.huber_delta));
        }
        in_unit("critic.popart_beta", c.popart_beta, true)?;
        let t = &self.train;
        in_range("train.env_steps", t.env_steps, 1, limits::ENV_STEPS, "the learning curve grows with it")?;
        in_range("train.eval_every_steps", t.eval_every_steps, 1, limits::EVERY, "a cadence in environment steps")?;
        at_most(
            "train.checkpoint_every_steps",
            t.checkpoint_every_steps,
            limits::EVERY,
            "a cadence in environment steps",
        )?;
        in_range("train.n_envs", t.n_envs as u64, 1, limits::N_ENVS as u64, "one runner per environment")?;
        in_range(
            "train.steps_per_round",
            t.steps_per_round as u64,
            1,
            limits::STEPS_PER_ROUND as u64,
            "a round buffers its transitions",
        )?;
        if t.n_envs * t.steps_per_round > limits::TRANSITIONS_PER_ROUND {
            return Err(config_err(
                "train.steps_per_round",
                format!(
                    "`train.n_envs` × `train.steps_per_round` must be <= {} (a round buffers its transitions)",
                    limits::TRANSITIONS_PER_ROUND
                ),
                format!("{} × {}", t.n_envs, t.steps_per_round),
            ));
        }
        at_most(
            "train.updates_per_round",
            t.updates_per_round as u64,
            limits::UPDATES_PER_ROUND as u64,
            "an update count",
        )?;
        at_most("train.extra_step_work", t.extra_step_work, limits::EXTRA_STEP_WORK, "a benchmark aid")?;
        finite("train.actor_average_rate", t.actor_average_rate)?;
        if !(0.0..1.0).contains(&t.actor_average_rate) {
            return Err(config_err("train.actor_average_rate", "must be in [0, 1) (0 = off)", t.actor_average_rate));
        }
        let ia = &self.iasa;
        non_negative("iasa.integrator_gain", ia.integrator_gain)?;
        non_negative("iasa.antiwindup_gain", ia.antiwindup_gain)?;
        non_negative("iasa.penalty_i_weight", ia.penalty_i_weight)?;
        non_negative("iasa.penalty_p_weight", ia.penalty_p_weight)?;
        positive("iasa.penalty_exponent", ia.penalty_exponent)?;
        positive("iasa.penalty_divisor", ia.penalty_divisor)?;
        in_unit("iasa.penalty_fade_start_fraction", ia.penalty_fade_start_fraction, false)?;
        at_most(
            "iasa.past_errors",
            ia.past_errors as u64,
            limits::IASA_PAST as u64,
            "each is an observation component",
        )?;
        Ok(())
    }
}
