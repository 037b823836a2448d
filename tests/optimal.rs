//! The optimal-control baseline (docs/spec.md §6): the four published values, steady-state errors,
//! bounds, the optimum under each PI objective, and the lane Jacobians against central finite
//! differences.

use pireward::config::Vehicle;
use pireward::optimal::{self, lane_jacobians};
use pireward::{rollout_actions, Env, EnvKind, Reward, RewardKind};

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
    assert!(
        rel <= rel_tol,
        "episodic reward {} is {:.3}% from docs/spec.md's {expected}",
        m.episodic_reward,
        100.0 * rel
    );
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

/// The optimum under each PI objective (rows "IPO-pi1", "IPO-pi2"): what the integral term costs
/// at the optimum. An independent calculation (the issue that asked for these rows) gives, in base
/// (quadratic) reward, ACC pi1 −9.1176 (0.07 % above IPO-qua) with |e_T| ≈ 1e-9 and lane pi1
/// −3.7968; both must match within 0.1 %. PI2 has no independent value: it must score at least as
/// well on its own objective as IPO-qua's actions do, and its base reward cannot beat IPO-qua's.
#[test]
fn the_pi_objectives_have_their_own_optimum() {
    for (env, kind, expected) in [
        (EnvKind::Acc, RewardKind::Pi1, Some(-9.1176)),
        (EnvKind::Lane, RewardKind::Pi1, Some(-3.7968)),
        (EnvKind::Acc, RewardKind::Pi2, None),
        (EnvKind::Lane, RewardKind::Pi2, None),
    ] {
        let cfg = config(env);
        let sol = optimal::solve(&cfg, kind).expect("the PI optimum solves");
        let qua = optimal::solve(&cfg, RewardKind::Qua).unwrap();
        let m = sol.metrics;
        eprintln!(
            "IPO-{} {}: base reward {:.6} (IPO-qua {:.6}), PI objective {:.6}, sse {:.3e}, iters {}",
            kind.name(),
            env.name(),
            m.episodic_reward,
            qua.metrics.episodic_reward,
            m.training_return,
            m.steady_state_error,
            sol.iterations
        );
        assert!(sol.converged, "IPO-{} {} did not converge", kind.name(), env.name());
        if let Some(want) = expected {
            let rel = (m.episodic_reward - want).abs() / want.abs();
            assert!(
                rel <= 1e-3,
                "IPO-{} {}: base reward {} is {:.3} % from {want}",
                kind.name(),
                env.name(),
                m.episodic_reward,
                100.0 * rel
            );
        }
        // Optimality on its own objective: qua's actions do no better under the PI reward.
        let e = Env::from_config(&cfg).unwrap();
        let mut r = Reward::new(kind, &cfg);
        let qua_under_pi: f64 = rollout_actions(&e, &mut r, &qua.actions).unwrap().rewards.iter().sum();
        assert!(
            m.training_return >= qua_under_pi - 1e-6 * qua_under_pi.abs(),
            "{} < {qua_under_pi}",
            m.training_return
        );
        assert!(m.episodic_reward <= qua.metrics.episodic_reward + 1e-6, "a PI optimum beat IPO-qua on the base cost");
        assert!(m.steady_state_error < 1e-4, "steady-state error {}", m.steady_state_error);
    }
}

#[test]
fn acc_qua_optimum_is_not_improved_by_perturbations() {
    let cfg = config(EnvKind::Acc);
    let env = Env::from_config(&cfg).unwrap();
    let sol = optimal::solve(&cfg, RewardKind::Qua).unwrap();
    let best = sol.metrics.episodic_reward;
    let mut reward = Reward::new(RewardKind::Qua, &cfg);
    // Deterministic perturbations: single-step bumps and smooth waves.
    for k in 0..40 {
        let mut u = sol.actions.clone();
        for (t, x) in u.iter_mut().enumerate() {
            let bump = if t == 15 * k { 1e-3 } else { 0.0 };
            let wave = 1e-3 * ((t as f64) * 0.05 * (k + 1) as f64).sin();
            *x = (*x + bump + if k % 2 == 0 { wave } else { -wave }).clamp(env.u_min, env.u_max);
        }
        let r = rollout_actions(&env, &mut reward, &u).unwrap().metrics(&env).episodic_reward;
        assert!(r <= best + 1e-9, "perturbation {k} improved the optimum: {r} > {best}");
    }
}

#[test]
fn lane_jacobians_match_finite_differences() {
    let Vehicle::Lane(p) = config(EnvKind::Lane).vehicle else {
        panic!("configs/lane.toml describes the lane change");
    };
    let points: [([f64; 6], f64); 4] = [
        ([4.0, 0.0, 30.0, 0.0, 0.0, 0.0], 0.0),
        ([3.0, 0.05, 29.0, 0.3, -0.2, 0.01], 0.04),
        ([-1.0, -0.2, 31.5, -0.6, 0.4, -0.07], -0.08),
        ([0.5, 0.3, 25.0, 1.2, 0.6, 0.08], 0.087),
    ];
    for (s, d) in points {
        let (js, jd) = lane_jacobians(&p, &s, d);
        for j in 0..7 {
            let x = if j < 6 { s[j] } else { d };
            let h = 1e-6 * x.abs().max(1.0);
            let (mut sp, mut sm, mut dp, mut dm) = (s, s, d, d);
            if j < 6 {
                sp[j] += h;
                sm[j] -= h;
            } else {
                dp += h;
                dm -= h;
            }
            let (fp, fm) = (p.derivative(&sp, dp), p.derivative(&sm, dm));
            for i in 0..6 {
                let fd = (fp[i] - fm[i]) / (2.0 * h);
                let an = if j < 6 { js[i][j] } else { jd[i] };
                let tol = 1e-6 * an.abs().max(1.0);
                assert!(
                    (fd - an).abs() <= tol,
                    "at {s:?}, δ {d}: ∂f{i}/∂x{j}: analytic {an} vs finite difference {fd}"
                );
            }
        }
    }
}
