//! Integral-action state augmentation (IASA), the rival method of docs/spec.md §12 (Weber,
//! Schenke & Wallscheid, "Steady-state error compensation for reinforcement learning-based
//! control of power electronic systems", IEEE Access 11, 2023): the actor has two outputs
//! `[a_P, a_I]`, an integrator in the environment wrapper turns `a_I` into a state `s_I`, and the
//! applied action is `a_P + s_I` with anti-windup. The policy observes the error, the previous
//! `a_P` and `s_I`; training charges faded penalties on both action parts. Evaluation applies the
//! same wrapper and scores the plain quadratic cost, so IASA's metrics compare with the variants'.
//! Modelled on the authors' wrapper, `upb-lea/openmodelica-microgrid-gym`,
//! `experiments/P10/env/env_wrapper_P10.py` (`FeatureWrapper`, `FeatureWrapper_pastVals`).

use serde::{Deserialize, Serialize};

use crate::config::{limits, Config};
use crate::env::Env;
use crate::metrics::Trajectory;
use crate::nn::{Float, Mlp};
use crate::reward::Reward;

/// Most past errors the "past" variant observes (`iasa.past_errors`).
pub const MAX_PAST: usize = limits::IASA_PAST;

/// Observation components IASA always adds: the tracking error, the previous `a_P`, and `s_I`.
pub const EXTRA_OBS: usize = 3;

/// The actor's outputs under IASA: `[a_P, a_I]`.
pub const ACTIONS: usize = 2;

/// One environment instance's IASA state, zero at every episode start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct IasaState {
    /// The integrator `s_I` (normalised action units).
    pub s_i: f64,
    /// The proportional action `a_P` of the previous step (0 at the episode start).
    pub prev_a_p: f64,
    /// The scaled tracked error of the last steps, newest first (`past[0]` is the previous
    /// step's); zeros before the episode has that many steps, and beyond `iasa.past_errors`.
    pub past: [f64; MAX_PAST],
}

/// The wrapper's parameters, resolved from a configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct Iasa {
    /// `g_I·Δt`.
    integrator_step: f64,
    /// `g_A·Δt`.
    antiwindup_step: f64,
    w_i: f64,
    w_p: f64,
    exponent: f64,
    /// `(1 − γ)`, and the divisor `d` of `p = −|a|^e·(1 − γ)/d`.
    one_minus_gamma: f64,
    divisor: f64,
    /// `iasa.past_errors`.
    past: usize,
    /// The divisor of the observed error: the state's first observation scale.
    err_scale: f64,
}

impl Iasa {
    /// The wrapper `cfg` describes (`[iasa]`, `model.dt_s`, `ddpg.gamma`, `model.obs_scale[0]`).
    pub fn new(cfg: &Config) -> Iasa {
        let ia = &cfg.iasa;
        let dt = cfg.model.dt_s;
        Iasa {
            integrator_step: ia.integrator_gain * dt,
            antiwindup_step: ia.antiwindup_gain * dt,
            w_i: ia.penalty_i_weight,
            w_p: ia.penalty_p_weight,
            exponent: ia.penalty_exponent,
            one_minus_gamma: 1.0 - cfg.ddpg.gamma,
            divisor: ia.penalty_divisor,
            past: ia.past_errors,
            err_scale: cfg.model.obs_scale[0],
        }
    }

    /// Observation components IASA appends: [`EXTRA_OBS`] plus the past errors.
    pub fn extra_obs(&self) -> usize {
        EXTRA_OBS + self.past
    }

    /// Apply one actor output: integrate `a_I` (`s_I ← s_I + a_I·g_I·Δt`), form `u = a_P + s_I`,
    /// clip it to [−1, 1] and, when it was clipped, wind the integrator back
    /// (`s_I ← s_I + (u_clip − u)·g_A·Δt`). Returns the applied normalised action `u_clip`.
    pub fn apply(&self, st: &mut IasaState, a_p: f64, a_i: f64) -> f64 {
        st.s_i += a_i * self.integrator_step;
        let u = a_p + st.s_i;
        let clipped = u.clamp(-1.0, 1.0);
        if clipped != u {
            st.s_i += (clipped - u) * self.antiwindup_step;
        }
        clipped
    }

    /// After the step from a state with tracked error `err` taken with proportional action
    /// `a_p`: remember `a_p` and push the scaled error into the past errors.
    pub fn advance(&self, st: &mut IasaState, a_p: f64, err: f64) {
        st.prev_a_p = a_p;
        if self.past > 0 {
            st.past.copy_within(0..self.past - 1, 1);
            st.past[0] = err / self.err_scale;
        }
    }

    /// Write the appended observation (`extra_obs()` values): the tracking error
    /// `(0 − err)/obs_scale[0]` (setpoint minus measurement, as the authors' wrapper), the
    /// previous `a_P`, `s_I`, then the past errors, newest first.
    pub fn observe(&self, st: &IasaState, err: f64, out: &mut [f64]) {
        out[0] = -err / self.err_scale;
        out[1] = st.prev_a_p;
        out[2] = st.s_i;
        out[EXTRA_OBS..EXTRA_OBS + self.past].copy_from_slice(&st.past[..self.past]);
    }

    /// A penalty `p = −|a|^e·(1 − γ)/d` (the authors' `−|a|^0.5·(1 − γ)/3`), evaluated in that
    /// order.
    pub fn penalty(&self, a: f64) -> f64 {
        -libm::pow(a.abs(), self.exponent) * self.one_minus_gamma / self.divisor
    }

    /// The training reward `r′ = (r + w_I·k·p_I + w_P·k·p_P)/(1 + w_I·k + w_P·k)` for the task
    /// reward `r` and the fade factor `k`; summed left to right. With `k = 0` it is `r` exactly.
    pub fn shaped_reward(&self, r: f64, a_p: f64, a_i: f64, k: f64) -> f64 {
        let (lam_i, lam_p) = (self.w_i * k, self.w_p * k);
        (r + lam_i * self.penalty(a_i) + lam_p * self.penalty(a_p)) / (1.0 + lam_i + lam_p)
    }
}

/// One deterministic evaluation episode of an IASA actor: the wrapper applied as in training
/// (integrator, clip, anti-windup, observation), no noise, no penalties, full horizon; the
/// rewards are the quadratic task reward's (so `training_return` equals `episodic_reward`).
pub fn rollout<F: Float>(env: &Env, iasa: &Iasa, reward: &mut Reward, actor: &Mlp<F>) -> Trajectory {
    reward.reset();
    let t_len = env.horizon;
    let mut traj = Trajectory::for_horizon(t_len);
    let base = env.obs_dim();
    let mut obs = vec![0.0; base + iasa.extra_obs()];
    let mut st = IasaState::default();
    let mut s = env.initial_state;
    traj.states.push(s);
    for t in 0..t_len {
        let err = env.error(&s);
        env.observe(&s, t, reward.integral_observation(), &mut obs[..base]);
        iasa.observe(&st, err, &mut obs[base..]);
        let out = actor.forward_one_outputs(&obs);
        let (a_p, a_i) = (out[0], out[1]);
        let u = env.action_from_policy(iasa.apply(&mut st, a_p, a_i));
        let rate = env.rate(&s, u);
        let r = reward.step(t, err, env.stage_cost(err, u, rate));
        iasa.advance(&mut st, a_p, err);
        s = env.step(&s, u);
        traj.push_step(s, u, rate, &r);
    }
    traj
}
