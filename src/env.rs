//! The two vehicle models as discrete-time environments: ACC by exact zero-order hold
//! (docs/spec.md §2) and the lane change by forward Euler on the dynamic bicycle model (§3).
//! An [`Env`] is immutable; the state is a plain array that the caller carries.

use crate::config::{ActionMap, Config, EnvKind, LaneParams, Vehicle};
use crate::error::Result;

/// Largest state dimension of any model; unused trailing components stay 0.
pub const MAX_STATE: usize = 6;

/// Largest observation dimension: the state plus `t/T` and `c_I/c_nmax`
/// (`model.observe_time_and_integral`), plus IASA's error, previous `a_P`, `s_I` and past errors
/// (docs/spec.md §12).
pub const MAX_OBS: usize = MAX_STATE + 2 + crate::iasa::EXTRA_OBS + crate::iasa::MAX_PAST;

/// A state vector; the first `Env::dim()` components are meaningful.
pub type State = [f64; MAX_STATE];

/// The model-specific part of an environment.
#[derive(Clone, Debug, PartialEq)]
pub enum Dynamics {
    /// ACC with the precomputed `α = exp(−dt/τ)`.
    Acc {
        /// Time headway `h` \[s\].
        headway_s: f64,
        /// Actuator lag `τ` \[s\].
        lag_s: f64,
        /// `exp(−dt/τ)`.
        alpha: f64,
    },
    /// The bicycle model's parameters; [`LaneParams::derivative`] is its right-hand side.
    Lane(LaneParams),
}

/// One environment: dynamics, time grid, bounds, costs and observation scaling.
#[derive(Clone, Debug, PartialEq)]
pub struct Env {
    /// The model and its parameters.
    pub dynamics: Dynamics,
    /// Step length \[s\].
    pub dt_s: f64,
    /// Steps per episode `T`.
    pub horizon: usize,
    /// `s_0`, padded with zeros.
    pub initial_state: State,
    /// Lower action bound.
    pub u_min: f64,
    /// Upper action bound.
    pub u_max: f64,
    /// How the actor's output becomes an action.
    pub action_map: ActionMap,
    /// Per-component observation divisors, padded with ones.
    pub obs_scale: State,
    /// Append `t/T` and `c_I/c_nmax` to the observation (beyond the paper, docs/spec.md §8.1 e).
    pub observe_time_and_integral: bool,
    /// `Some(max_abs)` when the training envelope is on.
    pub envelope: Option<State>,
    /// Stage-cost weights `(w1, w2, w3)`.
    pub weights: [f64; 3],
    /// Error normaliser.
    pub err_nmax: f64,
    /// Action normaliser.
    pub u_n: f64,
    /// Rate normaliser.
    pub rate_n: f64,
}

/// The two stage costs of one transition.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageCost {
    /// `C_qua`.
    pub qua: f64,
    /// `C_abs`.
    pub abs: f64,
}

fn pad(v: &[f64]) -> State {
    let mut s = [0.0; MAX_STATE];
    s[..v.len()].copy_from_slice(v);
    s
}

impl Env {
    /// Build the environment a validated configuration describes.
    pub fn from_config(cfg: &Config) -> Result<Env> {
        cfg.validate()?;
        let m = &cfg.model;
        let dynamics = match &cfg.vehicle {
            Vehicle::Acc(p) => {
                Dynamics::Acc { headway_s: p.headway_s, lag_s: p.lag_s, alpha: libm::exp(-m.dt_s / p.lag_s) }
            }
            Vehicle::Lane(p) => Dynamics::Lane(p.clone()),
        };
        let mut obs_scale = [1.0; MAX_STATE];
        obs_scale[..m.obs_scale.len()].copy_from_slice(&m.obs_scale);
        Ok(Env {
            dynamics,
            dt_s: m.dt_s,
            horizon: m.horizon,
            initial_state: pad(&m.initial_state),
            u_min: m.u_min,
            u_max: m.u_max,
            action_map: m.action_map,
            obs_scale,
            observe_time_and_integral: m.observe_time_and_integral,
            envelope: if cfg.envelope.enabled {
                let mut b = [f64::INFINITY; MAX_STATE];
                b[..cfg.envelope.max_abs.len()].copy_from_slice(&cfg.envelope.max_abs);
                Some(b)
            } else {
                None
            },
            weights: cfg.cost.weights,
            err_nmax: cfg.cost.err_nmax,
            u_n: cfg.cost.u_n,
            rate_n: cfg.cost.rate_n,
        })
    }

    /// Which vehicle model this environment steps.
    pub fn kind(&self) -> EnvKind {
        match self.dynamics {
            Dynamics::Acc { .. } => EnvKind::Acc,
            Dynamics::Lane(_) => EnvKind::Lane,
        }
    }

    /// Number of meaningful state components.
    pub fn dim(&self) -> usize {
        self.kind().state_dim()
    }

    /// Number of observation components (the actor's input size): [`Env::dim`], plus two with
    /// `model.observe_time_and_integral`.
    pub fn obs_dim(&self) -> usize {
        self.dim() + if self.observe_time_and_integral { 2 } else { 0 }
    }

    /// Map the actor's output `a` (clipped to [-1, 1]) onto a physical action within the bounds.
    pub fn action_from_policy(&self, a: f64) -> f64 {
        let a = a.clamp(-1.0, 1.0);
        let u = match self.action_map {
            ActionMap::Symmetric => self.u_min.abs().max(self.u_max.abs()) * a,
            ActionMap::Affine => self.u_min + 0.5 * (a + 1.0) * (self.u_max - self.u_min),
        };
        u.clamp(self.u_min, self.u_max)
    }

    /// The tracked error of a state: spacing error `e` (ACC) or lateral offset `y` (lane change).
    pub fn error(&self, s: &State) -> f64 {
        s[0]
    }

    /// The rate term of a transition: jerk `(u − a_r)/τ` (ACC, m/s³) or wheel-angle rate
    /// `(δ − δ_old)/τ` (lane change, rad/s).
    pub fn rate(&self, s: &State, u: f64) -> f64 {
        match self.dynamics {
            Dynamics::Acc { lag_s, .. } => (u - s[2]) / lag_s,
            Dynamics::Lane(LaneParams { lag_s, .. }) => (u - s[5]) / lag_s,
        }
    }

    /// Both stage costs from the pre-step state's error, the action and the rate.
    pub fn stage_cost(&self, err: f64, u: f64, rate: f64) -> StageCost {
        let [w1, w2, w3] = self.weights;
        let (ze, zu, zr) = (err / self.err_nmax, u / self.u_n, rate / self.rate_n);
        StageCost {
            qua: w1 * (ze * ze) + w2 * (zu * zu) + w3 * (zr * zr),
            abs: w1 * ze.abs() + w2 * zu.abs() + w3 * zr.abs(),
        }
    }

    /// One step of the discrete dynamics with the action held over the step.
    pub fn step(&self, s: &State, u: f64) -> State {
        let dt = self.dt_s;
        let mut n = [0.0; MAX_STATE];
        match &self.dynamics {
            &Dynamics::Acc { headway_s: h, lag_s: tau, alpha } => {
                let (e, ev, a) = (s[0], s[1], s[2]);
                let one_m = 1.0 - alpha;
                n[2] = alpha * a + one_m * u;
                n[1] = ev - u * dt - (a - u) * tau * one_m;
                n[0] = e + ev * dt
                    - u * dt * dt / 2.0
                    - (a - u) * tau * (dt - tau * one_m)
                    - h * (u * dt + (a - u) * tau * one_m);
            }
            Dynamics::Lane(p) => {
                let f = p.derivative(s, u);
                for i in 0..6 {
                    n[i] = s[i] + dt * f[i];
                }
            }
        }
        n
    }

    /// The policy's observation of state `s` after `t` steps of the episode, with the reward's
    /// scaled accumulator `integral_obs = c_I/c_nmax` ([`crate::Reward::integral_observation`]):
    /// the state divided by the configured scales, then (only with
    /// `model.observe_time_and_integral`) `t/T` and `integral_obs`. Writes `obs_dim()` values.
    pub fn observe(&self, s: &State, t: usize, integral_obs: f64, out: &mut [f64]) {
        let d = self.dim();
        for i in 0..d {
            out[i] = s[i] / self.obs_scale[i];
        }
        if self.observe_time_and_integral {
            out[d] = t as f64 / self.horizon as f64;
            out[d + 1] = integral_obs;
        }
    }

    /// Whether a state lies outside the training envelope (never true when it is off).
    #[allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x <= b)` deliberately counts NaN as outside
    pub fn outside_envelope(&self, s: &State) -> bool {
        match &self.envelope {
            None => false,
            Some(b) => (0..self.dim()).any(|i| !(s[i].abs() <= b[i])),
        }
    }
}

impl LaneParams {
    /// The bicycle model's continuous-time right-hand side `f(s, δ)` (docs/spec.md §3).
    pub fn derivative(&self, s: &State, delta: f64) -> State {
        let &LaneParams {
            mass_kg: m,
            yaw_inertia_kgm2: iz,
            k_front: kf,
            k_rear: kr,
            l_front_m: lf,
            l_rear_m: lr,
            lag_s: tau,
        } = self;
        let (phi, u, v, w, d_old) = (s[1], s[2], s[3], s[4], s[5]);
        let fy1 = kf * ((v + lf * w) / u - delta);
        let fy2 = kr * (v - lr * w) / u;
        let (sd, cd) = (libm::sin(delta), libm::cos(delta));
        let mut f = [0.0; MAX_STATE];
        f[0] = v * libm::cos(phi) + u * libm::sin(phi);
        f[1] = w;
        f[2] = v * w - fy1 * sd / m;
        f[3] = -u * w + (fy1 * cd + fy2) / m;
        f[4] = (lf * fy1 * cd - lr * fy2) / iz;
        f[5] = (delta - d_old) / tau;
        f
    }
}
