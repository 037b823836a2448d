//! The optimal-control baseline of docs/spec.md §6 (the paper's "IPO" rows): minimise
//! `Σ_{t=0}^{T−1} C_base,t` over `u_0 … u_{T−1}` subject to the environment's own discrete
//! dynamics, the fixed `s_0` and the action bounds, on the `clarabel` interior-point solver.
//!
//! Every problem is posed in the sparse form: the variables are `u_t` and `s_{t+1}` for
//! `t = 0 … T−1` (plus epigraph variables for `abs`), the dynamics are equality constraints
//! (`ZeroCone`), the bounds are inequalities (`NonnegativeCone`). The stage cost of transition `t`
//! uses the pre-step state `s_t` (docs/spec.md §1), so `s_0` contributes constants and `s_T` does not
//! enter the objective.
//!
//! - ACC: the exact-ZOH map is linear, so `qua` is one convex QP and `abs` one LP (epigraph
//!   variables for `|e_t|`, `|u_t|`, `|j_t|`). The linear model is read off [`Env::step`] itself
//!   (its columns are `step(e_i, 0)` and `step(0, 1)`), so the solver optimises exactly the
//!   environment's dynamics; `iterations` counts interior-point iterations.
//! - Lane change: sequential convex programming. Around the current trajectory `(s̄, ū)` the Euler
//!   map is linearised with the analytic Jacobians of [`LaneParams::derivative`]
//!   ([`lane_jacobians`]); the convex subproblem (QP for `qua`, LP for `abs`) adds a trust region
//!   `|u_t − ū_t| ≤ Δ`. A candidate is accepted only when the true nonlinear cost (a rollout of
//!   [`Env::step`] through [`rollout_actions`]) drops. The trust region shrinks on rejection or a
//!   poor ratio of actual to predicted decrease and grows when the model predicts well at the
//!   trust-region edge. The iteration stops, converged, when the decrease the linearised model
//!   predicts is at most `tolerance · max(1, J)` ([`ScpOptions`]); since the convex model agrees
//!   with the true cost to first order, that is first-order stationarity. `iterations` counts SCP
//!   iterations (subproblems solved).
//!
//! The returned actions are clamped to the bounds (an interior point sits within ~1e-9 of an
//! active bound, possibly on the wrong side); the trajectory and metrics always come from a true
//! rollout of those actions.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, SupportedConeT,
    ZeroConeT,
};

use crate::config::{Config, LaneParams};
use crate::env::{Dynamics, Env, State, MAX_STATE};
use crate::error::{Error, Result};
use crate::metrics::{rollout_actions, Metrics, Trajectory};
use crate::reward::{Reward, RewardKind};

/// A square matrix on the padded state space.
pub type StateMatrix = [[f64; MAX_STATE]; MAX_STATE];

/// Knobs of the sequential convex programme (the lane change; ignored by the convex ACC problems).
#[derive(Clone, Debug, PartialEq)]
pub struct ScpOptions {
    /// Give up (with `converged = false`) after this many subproblems.
    pub max_iterations: usize,
    /// Stop, converged, once the linearised model predicts a decrease of at most
    /// `tolerance · max(1, J)` for the current true cost `J`.
    pub tolerance: f64,
    /// Initial trust-region radius on the action sequence (action units; lane change: rad).
    pub initial_trust_region: f64,
    /// Stop, not converged, when the trust region shrinks below this radius.
    pub min_trust_region: f64,
}

impl Default for ScpOptions {
    fn default() -> Self {
        ScpOptions { max_iterations: 200, tolerance: 1e-9, initial_trust_region: 0.05, min_trust_region: 1e-12 }
    }
}

/// The solved baseline.
#[derive(Clone, Debug, PartialEq)]
pub struct OptimalSolution {
    /// The cost that was minimised: `qua` or `abs` (the paper's IPO rows), `pi1` or `pi2` (the
    /// PI-augmented cost itself).
    pub reward: RewardKind,
    /// The optimal physical actions `u_0 … u_{T−1}`, within the bounds.
    pub actions: Vec<f64>,
    /// A true rollout of `actions` through [`Env::step`].
    pub trajectory: Trajectory,
    /// The metrics of `trajectory` (docs/spec.md §5).
    pub metrics: Metrics,
    /// Interior-point iterations (ACC) or SCP iterations, i.e. subproblems solved (lane change).
    pub iterations: usize,
    /// Interior-point iterations summed over every subproblem.
    pub ipm_iterations: usize,
    /// ACC: the solver reported an optimal point. Lane change: the SCP stopping test was met
    /// (rather than the iteration limit or the minimum trust region).
    pub converged: bool,
}

/// Solve the baseline with the default [`ScpOptions`].
pub fn solve(cfg: &Config, kind: RewardKind) -> Result<OptimalSolution> {
    solve_with(cfg, kind, &ScpOptions::default())
}

/// Solve the baseline of `cfg`'s model for the cost `kind`: `qua` and `abs` are the paper's IPO
/// rows; `pi1` and `pi2` minimise the PI-augmented cost itself (rows "IPO-pi1", "IPO-pi2"), which
/// shows what the integral term costs at the optimum. The PI problems stay convex in the sparse
/// form: epigraph variables `z_k ≥ |err_k|`, accumulators `c_t = c_{t−1} + κ_t·z_t`, and the cost
/// `ω4·(c_t/c_nmax)²` — a convex quadratic in variables it only pushes down, so the epigraph is
/// tight at the optimum.
pub fn solve_with(cfg: &Config, kind: RewardKind, opts: &ScpOptions) -> Result<OptimalSolution> {
    let env = Env::from_config(cfg)?;
    let mut reward = Reward::new(kind, cfg);
    let pi = PiObjective::new(cfg, &env, kind);
    let (actions, iterations, ipm_iterations, converged) = match &env.dynamics {
        Dynamics::Acc { .. } => {
            let lin = acc_linear_model(&env);
            let tr = Trust { centre: &[], radius: f64::INFINITY };
            let sol = solve_convex(&env, kind, pi.as_ref(), &lin, &tr)?;
            let n = sol.iterations;
            (sol.actions, n, n, true)
        }
        Dynamics::Lane(p) => scp(&env, p, kind, pi.as_ref(), &mut reward, opts)?,
    };
    let trajectory = rollout_actions(&env, &mut reward, &actions)?;
    let metrics = trajectory.metrics(&env);
    Ok(OptimalSolution { reward: kind, actions, trajectory, metrics, iterations, ipm_iterations, converged })
}

/// Analytic Jacobians of the bicycle model's right-hand side `f(s, δ)` ([`LaneParams::derivative`]):
/// `(∂f/∂s, ∂f/∂δ)`, with `jac_s[i][j] = ∂f_i/∂s_j`.
pub fn lane_jacobians(p: &LaneParams, s: &State, delta: f64) -> (StateMatrix, State) {
    let &LaneParams {
        mass_kg: m,
        yaw_inertia_kgm2: iz,
        k_front: kf,
        k_rear: kr,
        l_front_m: lf,
        l_rear_m: lr,
        lag_s: tau,
    } = p;
    let (phi, u, v, w) = (s[1], s[2], s[3], s[4]);
    let (sp, cp) = (libm::sin(phi), libm::cos(phi));
    let (sd, cd) = (libm::sin(delta), libm::cos(delta));
    // Tyre forces and their partial derivatives with respect to (u, v, ω, δ).
    let fy1 = kf * ((v + lf * w) / u - delta);
    let fy1_u = -kf * (v + lf * w) / (u * u);
    let fy1_v = kf / u;
    let fy1_w = kf * lf / u;
    let fy1_d = -kf;
    let fy2_u = -kr * (v - lr * w) / (u * u);
    let fy2_v = kr / u;
    let fy2_w = -kr * lr / u;

    let mut js = [[0.0; MAX_STATE]; MAX_STATE];
    let mut jd = [0.0; MAX_STATE];
    // ẏ = v cos φ + u sin φ
    js[0][1] = -v * sp + u * cp;
    js[0][2] = sp;
    js[0][3] = cp;
    // φ̇ = ω
    js[1][4] = 1.0;
    // u̇ = v ω − F_Y1 sin δ / m
    js[2][2] = -fy1_u * sd / m;
    js[2][3] = w - fy1_v * sd / m;
    js[2][4] = v - fy1_w * sd / m;
    jd[2] = -(fy1_d * sd + fy1 * cd) / m;
    // v̇ = −u ω + (F_Y1 cos δ + F_Y2) / m
    js[3][2] = -w + (fy1_u * cd + fy2_u) / m;
    js[3][3] = (fy1_v * cd + fy2_v) / m;
    js[3][4] = -u + (fy1_w * cd + fy2_w) / m;
    jd[3] = (fy1_d * cd - fy1 * sd) / m;
    // ω̇ = (l_f F_Y1 cos δ − l_r F_Y2) / I_z
    js[4][2] = (lf * fy1_u * cd - lr * fy2_u) / iz;
    js[4][3] = (lf * fy1_v * cd - lr * fy2_v) / iz;
    js[4][4] = (lf * fy1_w * cd - lr * fy2_w) / iz;
    jd[4] = lf * (fy1_d * cd - fy1 * sd) / iz;
    // δ̇_old = (δ − δ_old) / τ
    js[5][5] = -1.0 / tau;
    jd[5] = 1.0 / tau;
    (js, jd)
}

/// A time-varying affine model `s_{t+1} = A_t s_t + B_t u_t + c_t`, `t = 0 … T−1`.
struct LinearModel {
    a: Vec<StateMatrix>,
    b: Vec<State>,
    c: Vec<State>,
}

impl LinearModel {
    fn next(&self, t: usize, s: &State, u: f64, n: usize) -> State {
        let mut out = [0.0; MAX_STATE];
        for (i, o) in out.iter_mut().enumerate().take(n) {
            let mut acc = self.c[t][i] + self.b[t][i] * u;
            for (a, x) in self.a[t][i].iter().zip(s).take(n) {
                acc += a * x;
            }
            *o = acc;
        }
        out
    }
}

/// ACC's exact-ZOH map is linear: read its matrices off [`Env::step`] at unit vectors.
fn acc_linear_model(env: &Env) -> LinearModel {
    let n = env.dim();
    let zero = [0.0; MAX_STATE];
    let mut a = [[0.0; MAX_STATE]; MAX_STATE];
    for j in 0..n {
        let mut e = zero;
        e[j] = 1.0;
        let col = env.step(&e, 0.0);
        for i in 0..n {
            a[i][j] = col[i];
        }
    }
    let b = env.step(&zero, 1.0);
    let t = env.horizon;
    LinearModel { a: vec![a; t], b: vec![b; t], c: vec![zero; t] }
}

/// Linearise the lane change's Euler map `s + dt·f(s, δ)` around `(states[t], actions[t])`.
fn lane_linear_model(env: &Env, p: &LaneParams, states: &[State], actions: &[f64]) -> LinearModel {
    let n = env.dim();
    let dt = env.dt_s;
    let mut lin = LinearModel { a: Vec::new(), b: Vec::new(), c: Vec::new() };
    for (s, &u) in states.iter().zip(actions) {
        let (js, jd) = lane_jacobians(p, s, u);
        let mut a = [[0.0; MAX_STATE]; MAX_STATE];
        let mut b = [0.0; MAX_STATE];
        let mut c = env.step(s, u);
        for i in 0..n {
            for j in 0..n {
                a[i][j] = if i == j { 1.0 } else { 0.0 } + dt * js[i][j];
                c[i] -= a[i][j] * s[j];
            }
            b[i] = dt * jd[i];
            c[i] -= b[i] * u;
        }
        lin.a.push(a);
        lin.b.push(b);
        lin.c.push(c);
    }
    lin
}

/// The minimised cost of an action sequence under a linear model, from the configured `s_0`: the
/// base cost for qua/abs, the PI-augmented cost (a fresh accumulator) for pi1/pi2.
fn model_cost(env: &Env, reward: &Reward, lin: &LinearModel, actions: &[f64]) -> f64 {
    let mut r = reward.clone();
    r.reset();
    let mut s = env.initial_state;
    let mut total = 0.0;
    for (t, &u) in actions.iter().enumerate() {
        let err = env.error(&s);
        total -= r.step(t, err, env.stage_cost(err, u, env.rate(&s, u))).reward;
        s = lin.next(t, &s, u, env.dim());
    }
    total
}

/// The true minimised cost of a rollout (`−Σ rewards`: for qua/abs exactly `Σ base costs`).
fn objective(traj: &Trajectory) -> f64 {
    -traj.rewards.iter().sum::<f64>()
}

/// The integral term of a PI variant as the solver sees it: `ω4·(c_t/c_nmax)²` with
/// `c_t = Σ_{k ≤ t} κ_k·|err_k|` (docs/spec.md §4): `κ_k = [k ≥ t_threshold]` for PI1 and the
/// sigmoid weight for PI2.
struct PiObjective {
    kappa: Vec<f64>,
    /// `ω4 / c_nmax²`.
    weight: f64,
}

impl PiObjective {
    fn new(cfg: &Config, env: &Env, kind: RewardKind) -> Option<PiObjective> {
        let horizon = env.horizon;
        let (kappa, c_nmax, omega4): (Vec<f64>, f64, f64) = match kind {
            RewardKind::Qua | RewardKind::Abs | RewardKind::Iasa => return None,
            RewardKind::Pi1 => (
                (0..horizon).map(|k| if k >= cfg.pi1.t_threshold { 1.0 } else { 0.0 }).collect(),
                cfg.pi1.c_nmax,
                cfg.pi1.omega4,
            ),
            RewardKind::Pi2 => (
                (0..horizon).map(|k| crate::reward::pi2_kappa(k, horizon, cfg.pi2.a)).collect(),
                cfg.pi2.c_nmax,
                cfg.pi2.omega4,
            ),
        };
        Some(PiObjective { kappa, weight: omega4 / (c_nmax * c_nmax) })
    }
}

/// A trust region `|u_t − centre_t| ≤ radius` (no centre: no trust region).
struct Trust<'a> {
    centre: &'a [f64],
    radius: f64,
}

/// An affine expression `Σ coeff·x_var + constant` in the decision variables.
struct Affine {
    terms: Vec<(usize, f64)>,
    constant: f64,
}

/// Coefficients of an affine function of `(s, u)` read off at unit vectors: `(∂/∂s, ∂/∂u, value at 0)`.
fn affine_coefficients(n: usize, f: impl Fn(&State, f64) -> f64) -> (State, f64, f64) {
    let zero = [0.0; MAX_STATE];
    let f0 = f(&zero, 0.0);
    let mut ds = [0.0; MAX_STATE];
    for (j, d) in ds.iter_mut().enumerate().take(n) {
        let mut e = zero;
        e[j] = 1.0;
        *d = f(&e, 0.0) - f0;
    }
    (ds, f(&zero, 1.0) - f0, f0)
}

/// Inequality rows `z ≥ e` and `z ≥ −e` (as `±e − z ≤ 0` in clarabel's `Ax + s = b`, `s ≥ 0`
/// form) for epigraph variables `z ≥ |e|`, in triplet form.
#[derive(Default)]
struct Epigraph {
    rows: Vec<usize>,
    cols: Vec<usize>,
    values: Vec<f64>,
    rhs: Vec<f64>,
}

impl Epigraph {
    /// The two rows bounding variable `z` below by `|e|`.
    fn push(&mut self, e: &Affine, z: usize) {
        for sign in [1.0, -1.0] {
            let row = self.rhs.len();
            for &(v, c) in &e.terms {
                self.rows.push(row);
                self.cols.push(v);
                self.values.push(sign * c);
            }
            self.rows.push(row);
            self.cols.push(z);
            self.values.push(-1.0);
            self.rhs.push(-sign * e.constant);
        }
    }
}

struct ConvexSolution {
    actions: Vec<f64>,
    iterations: usize,
}

/// Solve the convex problem "minimise the base cost under `lin`, the bounds and `trust`".
fn solve_convex(
    env: &Env,
    kind: RewardKind,
    pi_term: Option<&PiObjective>,
    lin: &LinearModel,
    trust: &Trust,
) -> Result<ConvexSolution> {
    let n = env.dim();
    let horizon = env.horizon;
    let stride = n + 1;
    let u_var = |t: usize| t * stride;
    let s_var = |t: usize, i: usize| (t - 1) * stride + 1 + i; // s_t for t >= 1
    let n_core = horizon * stride;
    let abs = kind == RewardKind::Abs;
    // PI: z_t ≥ |err_t| at n_core + t, the accumulator c_t at n_core + horizon + t.
    let z_var = |t: usize| n_core + t;
    let c_var = |t: usize| n_core + horizon + t;
    let n_var = if abs {
        n_core + 3 * horizon
    } else if pi_term.is_some() {
        n_core + 2 * horizon
    } else {
        n_core
    };

    // The three cost channels: (affine coefficients, weight, normaliser).
    let err_coef = affine_coefficients(n, |s, _| env.error(s));
    let rate_coef = affine_coefficients(n, |s, u| env.rate(s, u));
    let act_coef = affine_coefficients(n, |_, u| u);
    let [w1, w2, w3] = env.weights;
    let channels = [(err_coef, w1, env.err_nmax), (act_coef, w2, env.u_n), (rate_coef, w3, env.rate_n)];

    let s0 = env.initial_state;
    let expr = |t: usize, (ds, du, c0): &(State, f64, f64)| -> Affine {
        let mut e = Affine { terms: Vec::new(), constant: *c0 };
        for (i, &d) in ds.iter().enumerate().take(n) {
            if d != 0.0 {
                if t == 0 {
                    e.constant += d * s0[i];
                } else {
                    e.terms.push((s_var(t, i), d));
                }
            }
        }
        if *du != 0.0 {
            e.terms.push((u_var(t), *du));
        }
        e
    };

    let mut q = vec![0.0; n_var];
    let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
    // Epigraph rows (abs and PI), numbered from 0 here and placed after all other rows below.
    let mut epi = Epigraph::default();

    for t in 0..horizon {
        for (k, (coef, w, scale)) in channels.iter().enumerate() {
            let e = expr(t, coef);
            if abs {
                // w·|e|/scale via z ≥ e and z ≥ −e.
                let z = n_core + 3 * t + k;
                q[z] += w / scale;
                epi.push(&e, z);
            } else {
                // w·(e/scale)² = ½ xᵀ(2k aaᵀ)x + 2k c aᵀx + k c², k = w/scale².
                let kq = w / (scale * scale);
                for &(vi, ci) in &e.terms {
                    q[vi] += 2.0 * kq * e.constant * ci;
                    for &(vj, cj) in &e.terms {
                        if vi <= vj {
                            pi.push(vi);
                            pj.push(vj);
                            pv.push(2.0 * kq * ci * cj);
                        }
                    }
                }
            }
        }
    }

    // PI: the cost ω4·(c_t/c_nmax)² on the accumulator, and the epigraph rows z_t ≥ ±err_t.
    if let Some(term) = pi_term {
        for t in 0..horizon {
            pi.push(c_var(t));
            pj.push(c_var(t));
            pv.push(2.0 * term.weight);
            epi.push(&expr(t, &err_coef), z_var(t));
        }
    }

    // Constraint rows: first the dynamics (zero cone), then the inequalities (nonnegative cone).
    let (mut ai, mut aj, mut av) = (Vec::new(), Vec::new(), Vec::new());
    let mut rhs = Vec::new();
    // Dynamics: s_{t+1} − A_t s_t − B_t u_t = c_t (s_0 moves to the right-hand side).
    for t in 0..horizon {
        for i in 0..n {
            let row = rhs.len();
            let mut b = lin.c[t][i];
            ai.push(row);
            aj.push(s_var(t + 1, i));
            av.push(1.0);
            for (j, &a) in lin.a[t][i].iter().enumerate().take(n) {
                if a != 0.0 {
                    if t == 0 {
                        b += a * s0[j];
                    } else {
                        ai.push(row);
                        aj.push(s_var(t, j));
                        av.push(-a);
                    }
                }
            }
            if lin.b[t][i] != 0.0 {
                ai.push(row);
                aj.push(u_var(t));
                av.push(-lin.b[t][i]);
            }
            rhs.push(b);
        }
    }
    // PI accumulators: c_t − c_{t−1} − κ_t·z_t = 0 (c_{−1} = 0).
    if let Some(term) = pi_term {
        for t in 0..horizon {
            let row = rhs.len();
            ai.push(row);
            aj.push(c_var(t));
            av.push(1.0);
            if t > 0 {
                ai.push(row);
                aj.push(c_var(t - 1));
                av.push(-1.0);
            }
            if term.kappa[t] != 0.0 {
                ai.push(row);
                aj.push(z_var(t));
                av.push(-term.kappa[t]);
            }
            rhs.push(0.0);
        }
    }
    let n_eq = rhs.len();
    // Bounds, intersected with the trust region: lo_t ≤ u_t ≤ hi_t.
    for t in 0..horizon {
        let (mut lo, mut hi) = (env.u_min, env.u_max);
        if !trust.centre.is_empty() {
            lo = lo.max(trust.centre[t] - trust.radius);
            hi = hi.min(trust.centre[t] + trust.radius);
        }
        for (sign, bound) in [(1.0, hi), (-1.0, -lo)] {
            let row = rhs.len();
            ai.push(row);
            aj.push(u_var(t));
            av.push(sign);
            rhs.push(bound);
        }
    }
    let shift = rhs.len();
    ai.extend(epi.rows.iter().map(|r| r + shift));
    aj.extend(epi.cols);
    av.extend(epi.values);
    rhs.extend(epi.rhs);

    let m = rhs.len();
    let p = if abs { CscMatrix::zeros((n_var, n_var)) } else { CscMatrix::new_from_triplets(n_var, n_var, pi, pj, pv) };
    let a = CscMatrix::new_from_triplets(m, n_var, ai, aj, av);
    let cones: Vec<SupportedConeT<f64>> = vec![ZeroConeT(n_eq), NonnegativeConeT(m - n_eq)];
    let mut solver = DefaultSolver::new(&p, &q, &a, &rhs, &cones, settings()?);
    solver.solve();
    let sol = &solver.solution;
    if sol.status != SolverStatus::Solved {
        return Err(Error::Solver(format!(
            "clarabel stopped with status {:?} after {} iterations ({} {}, {} steps)",
            sol.status,
            sol.iterations,
            env.kind().name(),
            kind.name(),
            horizon
        )));
    }
    let actions = (0..horizon).map(|t| sol.x[u_var(t)].clamp(env.u_min, env.u_max)).collect::<Vec<_>>();
    if actions.iter().any(|u| !u.is_finite()) {
        return Err(Error::Solver("clarabel returned a non-finite action".into()));
    }
    Ok(ConvexSolution { actions, iterations: sol.iterations as usize })
}

fn settings() -> Result<DefaultSettings<f64>> {
    DefaultSettingsBuilder::default()
        .verbose(false)
        .max_iter(200)
        .build()
        .map_err(|e| Error::Solver(format!("solver settings: {e}")))
}

/// Sequential convex programming for the lane change (see the module documentation).
/// Returns `(actions, SCP iterations, IPM iterations, converged)`.
fn scp(
    env: &Env,
    p: &LaneParams,
    kind: RewardKind,
    pi: Option<&PiObjective>,
    reward: &mut Reward,
    opts: &ScpOptions,
) -> Result<(Vec<f64>, usize, usize, bool)> {
    let span = env.u_max - env.u_min;
    let mut actions = vec![0.0_f64.clamp(env.u_min, env.u_max); env.horizon];
    let mut traj = rollout_actions(env, reward, &actions)?;
    let mut cost = objective(&traj);
    let mut radius = opts.initial_trust_region.min(span);
    let (mut iterations, mut ipm) = (0, 0);
    let mut converged = false;
    while iterations < opts.max_iterations {
        let lin = lane_linear_model(env, p, &traj.states, &actions);
        let trust = Trust { centre: &actions, radius };
        let sol = solve_convex(env, kind, pi, &lin, &trust)?;
        iterations += 1;
        ipm += sol.iterations;
        // The model is exact at the centre, so the predicted decrease is model(ū) − model(u*).
        let predicted = model_cost(env, reward, &lin, &actions) - model_cost(env, reward, &lin, &sol.actions);
        if predicted <= opts.tolerance * cost.max(1.0) {
            converged = true;
            break;
        }
        let cand = rollout_actions(env, reward, &sol.actions)?;
        let cand_cost = objective(&cand);
        let actual = cost - cand_cost;
        let step = actions.iter().zip(&sol.actions).fold(0.0_f64, |m, (a, b)| m.max((a - b).abs()));
        let ratio = actual / predicted;
        if actual > 0.0 {
            actions = sol.actions;
            traj = cand;
            cost = cand_cost;
            if ratio > 0.75 && step >= 0.99 * radius {
                radius = (2.0 * radius).min(span);
            } else if ratio < 0.25 {
                radius = 0.5 * step.min(radius);
            }
        } else {
            radius = 0.25 * step.min(radius);
        }
        if radius < opts.min_trust_region {
            break;
        }
    }
    Ok((actions, iterations, ipm, converged))
}
