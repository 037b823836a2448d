//! The discrete dynamics against independent calculations: ACC's closed-form zero-order hold
//! against nalgebra's matrix exponential of the augmented system, and one lane-change Euler step
//! against the bicycle model written out by hand here.

use nalgebra::{Matrix4, Vector4};
use pireward::config::Vehicle;
use pireward::{Env, EnvKind, State};

use crate::common::config;

fn state(v: &[f64]) -> State {
    let mut s = [0.0; 6];
    s[..v.len()].copy_from_slice(v);
    s
}

#[test]
fn acc_step_is_the_exact_zero_order_hold() {
    let cfg = config(EnvKind::Acc);
    let env = Env::from_config(&cfg).unwrap();
    let Vehicle::Acc(p) = &cfg.vehicle else {
        panic!("configs/acc.toml describes ACC");
    };
    let (h, tau, dt) = (p.headway_s, p.lag_s, cfg.model.dt_s);
    // d/dt (e, e_v, a_r, u) = M (e, e_v, a_r, u), u held constant over the step.
    #[rustfmt::skip]
    let m = Matrix4::new(
        0.0, 1.0, -h,         0.0,
        0.0, 0.0, -1.0,       0.0,
        0.0, 0.0, -1.0 / tau, 1.0 / tau,
        0.0, 0.0, 0.0,        0.0,
    );
    let phi = (m * dt).exp();
    let cases: [([f64; 3], f64); 6] = [
        ([5.0, 5.0, 0.0], 0.0),
        ([5.0, 5.0, 0.0], 2.0),
        ([-3.5, 1.25, -2.0], -3.0),
        ([12.0, -4.0, 1.5], 0.7),
        ([0.0, 0.0, 0.0], -1.3),
        ([-20.0, 9.0, 2.0], -2.25),
    ];
    for (s, u) in cases {
        let want = phi * Vector4::new(s[0], s[1], s[2], u);
        let got = env.step(&state(&s), u);
        for i in 0..3 {
            assert!(
                (got[i] - want[i]).abs() <= 1e-12,
                "state {s:?}, u {u}: component {i}: step {} vs expm {}",
                got[i],
                want[i]
            );
        }
        assert!((want[3] - u).abs() <= 1e-12, "the held input must stay constant");
    }
}

#[test]
fn lane_step_is_forward_euler_on_the_bicycle_model() {
    let cfg = config(EnvKind::Lane);
    let env = Env::from_config(&cfg).unwrap();
    let dt = 0.1;
    let (m, iz, kf, kr, lf, lr, tau) = (1470.0, 2400.0, -100000.0, -100000.0, 1.085, 2.503, 0.1);
    let cases: [([f64; 6], f64); 4] = [
        ([4.0, 0.0, 30.0, 0.0, 0.0, 0.0], 0.0),
        ([4.0, 0.0, 30.0, 0.0, 0.0, 0.0], -0.05),
        ([2.5, -0.03, 29.5, 0.4, -0.1, 0.02], 0.08),
        ([-0.7, 0.12, 31.0, -0.8, 0.3, -0.06], -0.02),
    ];
    for (s, d) in cases {
        let [y, phi, u, v, w, d_old] = s;
        let fy1 = kf * ((v + lf * w) / u - d);
        let fy2 = kr * (v - lr * w) / u;
        let want = [
            y + dt * (v * phi.cos() + u * phi.sin()),
            phi + dt * w,
            u + dt * (v * w - fy1 * d.sin() / m),
            v + dt * (-u * w + (fy1 * d.cos() + fy2) / m),
            w + dt * ((lf * fy1 * d.cos() - lr * fy2) / iz),
            d_old + dt * ((d - d_old) / tau),
        ];
        let got = env.step(&s, d);
        for i in 0..6 {
            let tol = 1e-12 * want[i].abs().max(1.0);
            assert!(
                (got[i] - want[i]).abs() <= tol,
                "state {s:?}, delta {d}: component {i}: {} vs {}",
                got[i],
                want[i]
            );
        }
        // With tau = dt the memory component stores the command just applied.
        assert!((got[5] - d).abs() <= 1e-15);
    }
}

#[test]
fn rates_and_stage_costs_use_the_pre_step_state() {
    let acc = Env::from_config(&config(EnvKind::Acc)).unwrap();
    let s = state(&[6.0, 1.0, -1.0]);
    let j = acc.rate(&s, 2.0);
    assert!((j - 3.0 / 0.4).abs() < 1e-12);
    let c = acc.stage_cost(6.0, 2.0, j);
    let w = 1.0 / 3.0;
    let want_qua = w * (6.0_f64 / 15.0).powi(2) + w * (2.0_f64 / 3.0).powi(2) + w * (7.5_f64 / 12.5).powi(2);
    let want_abs = w * (6.0 / 15.0) + w * (2.0 / 3.0) + w * (7.5 / 12.5);
    assert!((c.qua - want_qua).abs() < 1e-12 && (c.abs - want_abs).abs() < 1e-12, "{c:?}");
    let lane = Env::from_config(&config(EnvKind::Lane)).unwrap();
    let s = state(&[4.0, 0.0, 30.0, 0.0, 0.0, 0.05]);
    assert!((lane.rate(&s, -0.05) - (-1.0)).abs() < 1e-12);
}
