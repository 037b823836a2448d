//! Trajectories and their metrics (docs/spec.md §5), and the rollout that produces them: a policy
//! or a fixed action sequence run through an environment for the full horizon.

use serde::{Deserialize, Serialize};

use crate::env::{Env, State};
use crate::error::{Error, Result};
use crate::reward::{Reward, RewardKind};

/// One full evaluation episode: `T + 1` states and `T` of everything else.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// `s_0 … s_T`: the initial state, then the state each step led to.
    pub states: Vec<State>,
    /// Physical actions after the bounds.
    pub actions: Vec<f64>,
    /// The rate term of each step ([`Env::rate`]: jerk in m/s³ for ACC, wheel-angle rate in
    /// rad/s for the lane change).
    pub rates: Vec<f64>,
    /// The variant's base cost per step.
    pub base_costs: Vec<f64>,
    /// The variant's own reward per step (PI term included).
    pub rewards: Vec<f64>,
}

/// The per-episode metrics of docs/spec.md §5.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// `|err_T|`, the error of the final state.
    pub steady_state_error: f64,
    /// Mean `|err_t|` over the last `T/10` states, ending with `s_T`.
    pub steady_state_error_tail: f64,
    /// `−Σ C_base,t`.
    pub episodic_reward: f64,
    /// `Σ r_t` with the variant's own reward.
    pub training_return: f64,
    /// `max |rate|` (ACC m/s³, lane change rad/s).
    pub rate_peak: f64,
    /// Root mean square of the rate.
    pub rate_rms: f64,
    /// `max |rate_t|` over `t ≥ ⌊T/10⌋`: the peak after the initial transient (docs/spec.md §5;
    /// `rate_peak` is the first step's jerk on every ACC policy). Absent from files written
    /// before it existed: read as NaN.
    #[serde(default = "nan")]
    pub rate_peak_after_transient: f64,
    /// `Σ_t |rate_{t+1} − rate_t|`, the rate's total variation: how much it fluctuates.
    #[serde(default = "nan")]
    pub rate_total_variation: f64,
}

fn nan() -> f64 {
    f64::NAN
}

impl Metrics {
    /// The metric names in declaration order: the field names, the columns of `curve.csv` and
    /// `summary.json`. Every list of the metrics (harness reports, sweeps, summaries) derives
    /// from this one.
    pub const NAMES: [&'static str; Metrics::COUNT] = [
        "steady_state_error",
        "steady_state_error_tail",
        "episodic_reward",
        "training_return",
        "rate_peak",
        "rate_rms",
        "rate_peak_after_transient",
        "rate_total_variation",
    ];

    /// How many metrics there are.
    pub const COUNT: usize = 8;

    /// How many leading metrics the curve digest hashes: the original six. The later ones are
    /// functions of the same evaluation trajectory as the six, which is itself a function of the
    /// parameters the params digest pins, so leaving them out of the curve digest loses no
    /// coverage and keeps every pinned digest where it was when they were added (issue 13).
    pub const DIGESTED: usize = 6;

    /// Every metric NaN: the stand-in where a policy was never evaluated.
    pub const NAN: Metrics = Metrics::from_values([f64::NAN; Metrics::COUNT]);

    /// The values in the order of [`Metrics::NAMES`].
    pub const fn values(&self) -> [f64; Metrics::COUNT] {
        [
            self.steady_state_error,
            self.steady_state_error_tail,
            self.episodic_reward,
            self.training_return,
            self.rate_peak,
            self.rate_rms,
            self.rate_peak_after_transient,
            self.rate_total_variation,
        ]
    }

    /// The values the curve digest hashes, in order (see [`Metrics::DIGESTED`]).
    pub fn digested_values(&self) -> [f64; Metrics::DIGESTED] {
        let v = self.values();
        std::array::from_fn(|i| v[i])
    }

    /// The inverse of [`Metrics::values`].
    pub const fn from_values(v: [f64; Metrics::COUNT]) -> Metrics {
        Metrics {
            steady_state_error: v[0],
            steady_state_error_tail: v[1],
            episodic_reward: v[2],
            training_return: v[3],
            rate_peak: v[4],
            rate_rms: v[5],
            rate_peak_after_transient: v[6],
            rate_total_variation: v[7],
        }
    }
}

impl Trajectory {
    /// Record one step: the state it led to, the applied action, its rate and the step's costs.
    pub fn push_step(&mut self, next: State, u: f64, rate: f64, r: &crate::reward::StepReward) {
        self.states.push(next);
        self.actions.push(u);
        self.rates.push(rate);
        self.base_costs.push(r.base_cost);
        self.rewards.push(r.reward);
    }

    /// An empty trajectory with room for a `horizon`-step episode (its states one more).
    pub fn for_horizon(horizon: usize) -> Trajectory {
        Trajectory {
            states: Vec::with_capacity(horizon + 1),
            actions: Vec::with_capacity(horizon),
            rates: Vec::with_capacity(horizon),
            base_costs: Vec::with_capacity(horizon),
            rewards: Vec::with_capacity(horizon),
        }
    }

    /// The metrics of docs/spec.md §5 of this episode in `env` (whose error and horizon define
    /// the steady-state tail and the transient).
    pub fn metrics(&self, env: &Env) -> Metrics {
        let n = self.states.len();
        let tail = (env.horizon / 10).max(1).min(n);
        // The transient is the first ⌊T/10⌋ steps, the same tenth the steady-state tail uses
        // at the other end (ACC: T = 600, steps 0…59; lane change: T = 150, steps 0…14).
        let transient = (env.horizon / 10).min(self.rates.len());
        let tail_sum: f64 = self.states[n - tail..].iter().map(|s| env.error(s).abs()).sum();
        let rate_sq: f64 = self.rates.iter().map(|r| r * r).sum();
        Metrics {
            steady_state_error: env.error(&self.states[n - 1]).abs(),
            steady_state_error_tail: tail_sum / tail as f64,
            episodic_reward: -self.base_costs.iter().sum::<f64>(),
            training_return: self.rewards.iter().sum(),
            rate_peak: self.rates.iter().fold(0.0, |m, r| m.max(r.abs())),
            rate_rms: if self.rates.is_empty() { 0.0 } else { (rate_sq / self.rates.len() as f64).sqrt() },
            rate_peak_after_transient: self.rates[transient..].iter().fold(0.0, |m, r| m.max(r.abs())),
            rate_total_variation: self.rates.windows(2).map(|w| (w[1] - w[0]).abs()).sum(),
        }
    }
}

/// Run `policy` (observation → physical action, clipped to the bounds) for the full horizon from
/// the configured initial state. Evaluation episodes never stop early.
pub fn rollout(env: &Env, kind: RewardKind, reward: &mut Reward, mut policy: impl FnMut(&[f64]) -> f64) -> Trajectory {
    debug_assert_eq!(reward.kind, kind);
    reward.reset();
    let t_len = env.horizon;
    let mut traj = Trajectory::for_horizon(t_len);
    let mut s = env.initial_state;
    let mut obs = vec![0.0; env.obs_dim()];
    traj.states.push(s);
    for t in 0..t_len {
        env.observe(&s, t, reward.integral_observation(), &mut obs);
        let u = policy(&obs).clamp(env.u_min, env.u_max);
        let rate = env.rate(&s, u);
        let r = reward.step(t, env.error(&s), env.stage_cost(env.error(&s), u, rate));
        s = env.step(&s, u);
        traj.push_step(s, u, rate, &r);
    }
    traj
}

/// Replay a fixed sequence of physical actions; it must have exactly `T` finite entries within
/// the bounds (an index `i` is reported as line `i + 1`).
pub fn rollout_actions(env: &Env, reward: &mut Reward, actions: &[f64]) -> Result<Trajectory> {
    if actions.len() != env.horizon {
        // The first offending entry: the first missing one, or the first one past the horizon.
        let index = actions.len().min(env.horizon);
        return Err(Error::Actions {
            index,
            line: index + 1,
            message: format!("expected exactly {} actions (the horizon), got {}", env.horizon, actions.len()),
        });
    }
    for (i, &u) in actions.iter().enumerate() {
        if !u.is_finite() || u < env.u_min || u > env.u_max {
            return Err(Error::Actions {
                index: i,
                line: i + 1,
                message: format!("{u} is outside the action bounds [{}, {}]", env.u_min, env.u_max),
            });
        }
    }
    let mut t = 0;
    Ok(rollout(env, reward.kind, reward, |_| {
        let u = actions[t];
        t += 1;
        u
    }))
}
