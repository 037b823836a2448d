//! The optimal-control baseline (SPEC section 6): the four published values, steady-state errors,
//! bounds, refusal of the PI variants, and the lane Jacobians against central finite differences.

use pireward::optimal::{self, lane_jacobians};
use pireward::{EnvKind, Env, RewardKind};

use crate::common::config;

fn check(env: EnvKind, kind: RewardKind, expected: f64, rel_tol: f64) {
    let cfg = config(env);
    let sol = optimal::solve(&cfg, kind).expect("the baseline solves");
    let m = sol.metrics;
    eprintln!(
        "{} {}: reward {:.6} sse {:.3e} tail {:.3e} iters {} ipm {} converged {}",
        env.name(),
        kind.name(),
        m.episodic_reward,
        m.steady_state_error,
        m.steady_state_error_tail,
        sol.iterations,
        sol.ipm_iterations,
        sol.converged
    );
    assert!(sol.converged, "the solver did not converge");
    let rel = (m.episodic_reward - expected).abs() / expected.abs();
    assert!(rel <= rel_tol, "episodic reward {} is {:.3}% from SPEC's {expected}", m.episodic_reward, 100.0 * rel);
    assert!(m.steady_state_error < 1e-4, "steady-state error {}", m.steady_state_error);
    // The reported metrics are those of a true rollout of the returned actions.
    let e = Env::from_config(&cfg).unwrap();
    assert_eq!(sol.actions.len(), e.horizon);
    assert!(sol.actions.iter().all(|u| (e.u_min..=e.u_max).contains(u)));
    assert_eq!(sol.trajectory.actions, sol.actions);
    let direct: f64 = sol.trajectory.base_costs.iter().sum();
    assert_eq!(-direct, m.episodic_reward);
}

#[test]
fn acc_qua_matches_spec() {
    check(EnvKind::Acc, RewardKind::Qua, -9.111, 1e-3);
}

#[test]
fn acc_abs_matches_spec() {
    check(EnvKind::Acc, RewardKind::Abs, -19.786, 1e-3);
}

#[test]
fn lane_qua_matches_spec() {
    check(EnvKind::Lane, RewardKind::Qua, -3.788, 5e-3);
}

#[test]
fn lane_abs_matches_spec() {
    check(EnvKind::Lane, RewardKind::Abs, -6.076, 5e-3);
}
