//! The four reward variants (docs/spec.md §4). A [`Reward`] owns its per-episode state (the
//! integral accumulator `c_I`), is reset at every episode start, and turns one transition's
//! stage costs into the learner's reward and the episode's base cost.

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::env::StageCost;

/// Which reward the learner sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Hash, PartialOrd, Ord)]
#[serde(rename_all = "lowercase")]
pub enum RewardKind {
    /// Quadratic cost `C_qua`.
    Qua,
    /// Absolute-value cost `C_abs`.
    Abs,
    /// `C_qua` plus the thresholded integral term.
    Pi1,
    /// `C_qua` plus the sigmoid-weighted integral term.
    Pi2,
    /// Not a reward variant but the rival method (docs/spec.md §12): integral-action state
    /// augmentation on the quadratic task reward. Its reward here is qua's; the IASA wrapper
    /// ([`crate::iasa`]) adds its faded action penalties in training.
    Iasa,
}

impl RewardKind {
    /// Every variant, in the paper's table order.
    pub const ALL: [RewardKind; 4] = [RewardKind::Qua, RewardKind::Pi1, RewardKind::Pi2, RewardKind::Abs];

    /// Every method the reproduction runs: the four variants, then the rival IASA.
    pub const METHODS: [RewardKind; 5] =
        [RewardKind::Qua, RewardKind::Pi1, RewardKind::Pi2, RewardKind::Abs, RewardKind::Iasa];

    /// The variants with an integral term in the reward: the ones the PI-weight curriculum
    /// (`[pi]`) acts on, and the candidates the report holds against qua ("lower error at little
    /// reward cost"). A new variant of that kind is added here (docs/extending.md).
    pub const INTEGRAL: [RewardKind; 2] = [RewardKind::Pi1, RewardKind::Pi2];

    /// Whether this variant has an integral term ([`RewardKind::INTEGRAL`]).
    pub fn has_integral(self) -> bool {
        RewardKind::INTEGRAL.contains(&self)
    }

    /// The name as `--reward` and the reports spell it.
    pub fn name(self) -> &'static str {
        match self {
            RewardKind::Qua => "qua",
            RewardKind::Abs => "abs",
            RewardKind::Pi1 => "pi1",
            RewardKind::Pi2 => "pi2",
            RewardKind::Iasa => "iasa",
        }
    }

    /// The method a name spells, if any (the four variants and `iasa`).
    pub fn parse(s: &str) -> Option<RewardKind> {
        RewardKind::METHODS.into_iter().find(|k| k.name() == s)
    }

    /// Whether this is the rival method IASA (docs/spec.md §12) rather than a reward variant.
    pub fn is_iasa(self) -> bool {
        self == RewardKind::Iasa
    }

    /// The cost an episode of this variant is scored with: `C_abs` for `abs`, else `C_qua`.
    pub fn base_cost(self, c: StageCost) -> f64 {
        match self {
            RewardKind::Abs => c.abs,
            _ => c.qua,
        }
    }
}

/// A reward variant with its parameters and per-episode accumulator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Reward {
    /// Which variant.
    pub kind: RewardKind,
    /// `(c_nmax, ω4)` of the active PI term (unused for qua/abs); `omega4` is the weight in
    /// force, `omega4_configured` times the curriculum's factor (docs/spec.md §8.1 a).
    c_nmax: f64,
    omega4: f64,
    omega4_configured: f64,
    t_threshold: usize,
    /// `T/2 + ln a`, the sigmoid's centre for PI2.
    pi2_centre: f64,
    /// The integral accumulator `c_I`, reset per episode.
    c_integral: f64,
}

/// What one transition contributes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepReward {
    /// The learner's reward `−C_t` of the variant (PI term included).
    pub reward: f64,
    /// The variant's base cost `C_base,t` (positive).
    pub base_cost: f64,
}

/// PI2's weight `κ(k) = 1/(1 + a·exp(T/2 − k)) = σ(k − T/2 − ln a)`, in the overflow-safe form.
pub fn pi2_kappa(k: usize, horizon: usize, a: f64) -> f64 {
    sigmoid(k as f64 - (horizon as f64 / 2.0 + libm::log(a)))
}

/// `σ(z) = 1/(1 + exp(−z))`, never overflowing.
fn sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        1.0 / (1.0 + libm::exp(-z))
    } else {
        let ez = libm::exp(z);
        ez / (1.0 + ez)
    }
}

impl Reward {
    /// The variant `kind` with `cfg`'s parameters and an empty accumulator.
    pub fn new(kind: RewardKind, cfg: &Config) -> Reward {
        let (c_nmax, omega4) = match kind {
            RewardKind::Pi1 => (cfg.pi1.c_nmax, cfg.pi1.omega4),
            RewardKind::Pi2 => (cfg.pi2.c_nmax, cfg.pi2.omega4),
            _ => (1.0, 0.0),
        };
        Reward {
            kind,
            c_nmax,
            omega4,
            omega4_configured: omega4,
            t_threshold: cfg.pi1.t_threshold,
            pi2_centre: cfg.model.horizon as f64 / 2.0 + libm::log(cfg.pi2.a),
            c_integral: 0.0,
        }
    }

    /// Start a new episode: the accumulator returns to 0.
    pub fn reset(&mut self) {
        self.c_integral = 0.0;
    }

    /// What staying at a state with error `err` and stage costs `cost` for `steps` more steps,
    /// starting at transition `t`, would cost under this variant (positive); the accumulator
    /// itself is left unchanged.
    pub fn cost_of_staying(&self, t: usize, err: f64, cost: StageCost, steps: usize) -> f64 {
        match self.kind {
            // The same expression as docs/spec.md's base penalty, so "variant" and "base" agree to the bit.
            RewardKind::Qua | RewardKind::Abs | RewardKind::Iasa => steps as f64 * self.kind.base_cost(cost),
            RewardKind::Pi1 | RewardKind::Pi2 => {
                let mut r = self.clone();
                (t..t + steps).map(|k| -r.step(k, err, cost).reward).sum()
            }
        }
    }

    /// Set the weight in force to `factor × ω4` (the PI-weight curriculum, docs/spec.md §8.1 a;
    /// factor 1 is the configured weight, bit for bit). Lasts until the next call: it is not
    /// per-episode state and is not reset by [`Reward::reset`].
    pub fn set_omega4_factor(&mut self, factor: f64) {
        self.omega4 = self.omega4_configured * factor;
    }

    /// The weight `ω4` in force (0 for qua and abs).
    pub fn omega4(&self) -> f64 {
        self.omega4
    }

    /// The accumulator as the policy may observe it, `c_I/c_nmax` (0 for qua and abs, which
    /// have none), for `model.observe_time_and_integral`.
    pub fn integral_observation(&self) -> f64 {
        self.c_integral / self.c_nmax
    }

    /// Restore the accumulator (from an environment snapshot).
    pub fn set_integral(&mut self, c_integral: f64) {
        self.c_integral = c_integral;
    }

    /// The current accumulator `c_I`.
    pub fn integral(&self) -> f64 {
        self.c_integral
    }

    /// The reward of transition `t` whose pre-step error is `err`.
    pub fn step(&mut self, t: usize, err: f64, cost: StageCost) -> StepReward {
        let base_cost = self.kind.base_cost(cost);
        let total = match self.kind {
            RewardKind::Qua | RewardKind::Abs | RewardKind::Iasa => base_cost,
            RewardKind::Pi1 => {
                if t >= self.t_threshold {
                    self.c_integral += err.abs();
                }
                let z = self.c_integral / self.c_nmax;
                cost.qua + self.omega4 * (z * z)
            }
            RewardKind::Pi2 => {
                let kappa = sigmoid(t as f64 - self.pi2_centre);
                self.c_integral += kappa * err.abs();
                let z = self.c_integral / self.c_nmax;
                cost.qua + self.omega4 * (z * z)
            }
        };
        StepReward { reward: -total, base_cost }
    }
}
