//! The PI1 and PI2 accumulators on a hand-made error sequence: the threshold boundary, the
//! sigmoid weight at `T/2`, the reward formula, and the reset between episodes.

use pireward::env::StageCost;
use pireward::reward::pi2_kappa;
use pireward::{Config, EnvKind, Reward, RewardKind};

use crate::common::config;

const T: usize = 10;
const THRESHOLD: usize = 4;
const ERRORS: [f64; T] = [3.0, -2.0, 1.5, -1.0, 0.5, -0.25, 0.125, -0.5, 2.0, -4.0];
const COST: StageCost = StageCost { qua: 0.25, abs: 0.75 };

fn small_config() -> Config {
    let mut cfg = config(EnvKind::Acc);
    cfg.model.horizon = T;
    cfg.pi1.t_threshold = THRESHOLD;
    cfg.validate().unwrap();
    cfg
}

#[test]
fn pi1_integrates_from_the_threshold_on() {
    let cfg = small_config();
    let (c, w4) = (cfg.pi1.c_nmax, cfg.pi1.omega4);
    let mut r = Reward::new(RewardKind::Pi1, &cfg);
    for episode in 0..2 {
        r.reset();
        let mut by_hand = 0.0;
        for (t, &e) in ERRORS.iter().enumerate() {
            let out = r.step(t, e, COST);
            if t >= THRESHOLD {
                by_hand += e.abs();
            }
            if t == THRESHOLD - 1 {
                assert_eq!(r.integral(), 0.0, "t = t_threshold - 1 must add nothing");
            }
            if t == THRESHOLD {
                assert_eq!(r.integral(), ERRORS[THRESHOLD].abs(), "t = t_threshold must add |err|");
            }
            assert!((r.integral() - by_hand).abs() < 1e-15, "episode {episode}, t {t}");
            let want = -(COST.qua + w4 * (by_hand / c) * (by_hand / c));
            assert!((out.reward - want).abs() < 1e-15, "episode {episode}, t {t}: {} vs {want}", out.reward);
            assert_eq!(out.base_cost, COST.qua, "PI1 episodes are scored with C_qua");
        }
        assert!(r.integral() > 0.0);
    }
    r.reset();
    assert_eq!(r.integral(), 0.0, "reset returns the accumulator to 0");
}

#[test]
fn pi2_weights_by_the_sigmoid() {
    let cfg = small_config();
    let (c, w4, a) = (cfg.pi2.c_nmax, cfg.pi2.omega4, cfg.pi2.a);
    // κ(T/2) = 1/(1 + a·e⁰).
    assert!((pi2_kappa(T / 2, T, a) - 1.0 / (1.0 + a)).abs() < 1e-15);
    assert!((pi2_kappa(T / 2, T, 0.5) - 1.0 / 1.5).abs() < 1e-15);
    // The overflow-safe form stays in (0, 1] far from the centre.
    assert!(pi2_kappa(0, 100_000, a) >= 0.0 && pi2_kappa(0, 100_000, a) < 1e-300);
    assert!((pi2_kappa(100_000, 10, a) - 1.0).abs() < 1e-15);
    let mut r = Reward::new(RewardKind::Pi2, &cfg);
    let mut first = Vec::new();
    for episode in 0..2 {
        r.reset();
        let mut by_hand = 0.0;
        let mut rewards = Vec::new();
        for (t, &e) in ERRORS.iter().enumerate() {
            let before = r.integral();
            let out = r.step(t, e, COST);
            let kappa = 1.0 / (1.0 + a * (T as f64 / 2.0 - t as f64).exp());
            by_hand += kappa * e.abs();
            if t == T / 2 {
                assert!(
                    (r.integral() - before - e.abs() / (1.0 + a)).abs() < 1e-14,
                    "the step at T/2 adds |err|/(1+a)"
                );
            }
            assert!((r.integral() - by_hand).abs() < 1e-13, "episode {episode}, t {t}: {} vs {by_hand}", r.integral());
            let want = -(COST.qua + w4 * (by_hand / c) * (by_hand / c));
            assert!((out.reward - want).abs() < 1e-13);
            assert_eq!(out.base_cost, COST.qua);
            rewards.push(out.reward);
        }
        if episode == 0 {
            first = rewards;
        } else {
            assert_eq!(first, rewards, "after reset the episode repeats exactly");
        }
    }
}

#[test]
fn qua_and_abs_are_their_base_costs() {
    let cfg = small_config();
    let mut q = Reward::new(RewardKind::Qua, &cfg);
    let mut b = Reward::new(RewardKind::Abs, &cfg);
    for (t, &e) in ERRORS.iter().enumerate() {
        let (oq, ob) = (q.step(t, e, COST), b.step(t, e, COST));
        assert_eq!((oq.reward, oq.base_cost), (-COST.qua, COST.qua));
        assert_eq!((ob.reward, ob.base_cost), (-COST.abs, COST.abs));
    }
}
