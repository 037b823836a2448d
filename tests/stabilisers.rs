//! The optional stabilisers do what their config keys say: the linear schedules give the
//! documented values, TD3's target smoothing noise is clipped and comes from its own stream, and
//! turning TD3 on changes the learner while DDPG runs ignore the TD3 keys.

use pireward::ddpg::{target_policy_noise, Learner};
use pireward::rng::{Stream, STREAM_TD3_TARGET};
use pireward::train::Trainer;
use pireward::{Env, EnvKind, RewardKind};

use crate::common::config;

#[test]
fn schedules_decay_linearly_over_the_budget() {
    let mut cfg = config(EnvKind::Acc);
    cfg.train.env_steps = 100;
    cfg.ddpg.noise_sigma = 0.2;
    cfg.ddpg.noise_final_fraction = 0.1;
    cfg.ddpg.lr_final_fraction = 0.5;
    let env = Env::from_config(&cfg).unwrap();
    let mut t = Trainer::new(&cfg, &env, RewardKind::Qua, 0);
    for (steps, noise_factor, lr_factor) in [(0, 1.0, 1.0), (50, 0.55, 0.75), (100, 0.1, 0.5), (150, 0.1, 0.5)] {
        t.env_steps = steps;
        let got = t.schedule_factor(&cfg, cfg.ddpg.noise_final_fraction);
        assert!((got - noise_factor).abs() < 1e-15, "noise factor at {steps}: {got}");
        let sigma = t.next_command(&cfg).noise_sigma;
        assert!((sigma - 0.2 * noise_factor).abs() < 1e-15, "sigma at {steps}: {sigma}");
        let lr = t.schedule_factor(&cfg, cfg.ddpg.lr_final_fraction);
        assert!((lr - lr_factor).abs() < 1e-15, "lr factor at {steps}: {lr}");
    }
    // Fraction 1 means off: constant.
    t.env_steps = 70;
    assert_eq!(t.schedule_factor(&cfg, 1.0), 1.0);
}

#[test]
fn td3_target_noise_is_clipped_and_seeded_from_its_own_stream() {
    let mut a = Stream::new(7, STREAM_TD3_TARGET);
    let mut b = Stream::new(7, STREAM_TD3_TARGET);
    let mut other = Stream::new(7, STREAM_TD3_TARGET + 1);
    let (sigma, clip) = (0.4, 0.5);
    let xs: Vec<f64> = (0..5000).map(|_| target_policy_noise(&mut a, sigma, clip)).collect();
    let ys: Vec<f64> = (0..5000).map(|_| target_policy_noise(&mut b, sigma, clip)).collect();
    let zs: Vec<f64> = (0..5000).map(|_| target_policy_noise(&mut other, sigma, clip)).collect();
    assert!(xs.iter().all(|x| x.abs() <= clip), "noise exceeds the clip");
    assert!(xs.iter().filter(|x| x.abs() == clip).count() > 100, "σ = 0.4 must hit the 0.5 clip often");
    assert_eq!(xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), ys.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
    assert_ne!(xs, zs, "another stream must give other noise");
    let mean = xs.iter().sum::<f64>() / xs.len() as f64;
    assert!(mean.abs() < 0.02, "clipped symmetric noise has mean ≈ 0, got {mean}");
}

fn filled_learner(cfg: &pireward::config::DdpgConfig) -> Learner {
    let mut l = Learner::new(cfg, 3, 1);
    let mut rng = Stream::new(1, 77);
    for _ in 0..200 {
        let o = [rng.uniform_in(-1.0, 1.0), rng.uniform_in(-1.0, 1.0), rng.uniform_in(-1.0, 1.0)];
        let n = [rng.uniform_in(-1.0, 1.0), rng.uniform_in(-1.0, 1.0), rng.uniform_in(-1.0, 1.0)];
        l.replay.push(&o, rng.uniform_in(-1.0, 1.0), -rng.uniform(), &n, false);
    }
    l
}

#[test]
fn td3_delays_the_actor_and_ddpg_ignores_td3_keys() {
    let mut ddpg = config(EnvKind::Acc).ddpg;
    ddpg.hidden = vec![8, 8];
    ddpg.batch_size = 16;
    let mut td3 = ddpg.clone();
    td3.learner = pireward::config::LearnerKind::Td3;
    td3.td3_policy_delay = 2;

    let mut l = filled_learner(&td3);
    assert!(l.critic2.is_some());
    let s1 = l.update(1e-3, 1e-3, 0).unwrap();
    let s2 = l.update(1e-3, 1e-3, 0).unwrap();
    assert!(s1.actor_loss.is_none(), "update 1 of delay 2 skips the actor");
    assert!(s2.actor_loss.is_some(), "update 2 of delay 2 updates the actor");

    // The TD3 keys do not touch a DDPG learner.
    let mut ddpg_b = ddpg.clone();
    ddpg_b.td3_target_noise = 0.9;
    ddpg_b.td3_policy_delay = 5;
    let (mut x, mut y) = (filled_learner(&ddpg), filled_learner(&ddpg_b));
    for _ in 0..3 {
        x.update(1e-3, 1e-3, 0).unwrap();
        y.update(1e-3, 1e-3, 0).unwrap();
    }
    assert_eq!(x.actor.params, y.actor.params);
    assert!(x.critic2.is_none());
}

#[test]
fn envelope_penalty_variant_charges_the_growing_integral() {
    use pireward::Reward;
    let cfg = config(EnvKind::Acc);
    let env = Env::from_config(&cfg).unwrap();
    let (t, err, steps) = (200usize, 31.0, 399usize);
    let cost = env.stage_cost(err, 0.0, 0.0);
    // qua and abs: the variant's own cost of staying is SPEC's base penalty.
    for kind in [RewardKind::Qua, RewardKind::Abs] {
        let r = Reward::new(kind, &cfg);
        let got = r.cost_of_staying(t, err, cost, steps);
        let want = steps as f64 * kind.base_cost(cost);
        assert_eq!(got.to_bits(), want.to_bits(), "{kind:?}: the variant penalty is SPEC's, bit for bit");
    }
    // pi1: the integral keeps growing while the error stays: Σ_k [C_qua + ω4·((c0 + (k+1)·|e|)/c_nmax)²].
    let mut r = Reward::new(RewardKind::Pi1, &cfg);
    r.set_integral(100.0);
    let got = r.cost_of_staying(t, err, cost, steps);
    let want: f64 = (0..steps)
        .map(|k| {
            let c = 100.0 + (k + 1) as f64 * err;
            cost.qua + cfg.pi1.omega4 * (c / cfg.pi1.c_nmax).powi(2)
        })
        .sum();
    assert!((got - want).abs() <= 1e-9 * want, "pi1: {got} vs {want}");
    assert!(got > 100.0 * steps as f64 * cost.qua, "the integral term dominates a long stay");
    assert_eq!(r.integral(), 100.0, "cost_of_staying leaves the accumulator alone");
}
