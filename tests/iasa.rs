//! The rival method IASA (docs/spec.md §12): the integrator and its anti-windup on a hand-made
//! action sequence, the penalty fade's factor at the documented steps, the shaped reward, the
//! observation layout, the episode reset, the evaluation on the plain quadratic cost, and the
//! `[iasa]` section's absence from the canonical text at its defaults.

use pireward::iasa::{Iasa, IasaState, EXTRA_OBS};
use pireward::nn::{Mlp, OutputActivation};
use pireward::rng::Stream;
use pireward::train::{action_dim, evaluate, policy_obs_dim, Trainer};
use pireward::{Config, Env, EnvKind, RewardKind};

use crate::common::config;
use crate::snapshots::smoke_config;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12
}

#[test]
fn integrator_and_anti_windup_follow_a_hand_made_action_sequence() {
    // ACC: Δt = 0.1 s, both gains 1, so every step adds a_I/10 to s_I.
    let cfg = config(EnvKind::Acc);
    assert_eq!(cfg.model.dt_s, 0.1);
    let ia = Iasa::new(&cfg);
    let mut st = IasaState::default();
    // (a_P, a_I) and the applied u and s_I after the step, worked out by hand:
    // 1: s_I = 0.1, u = 0.3. 2: s_I = 0.2, u = 0.7. 3: s_I = 0.3, u = 1.2 is clipped to 1 and the
    // anti-windup adds (1 − 1.2)·0.1: s_I = 0.28. 4: s_I = 0.18, u = −0.82. 5: s_I = 0.08,
    // u = −0.92. 6: s_I = −0.02, u = −1.02 is clipped to −1: s_I = −0.02 + 0.02·0.1 = −0.018.
    let steps = [(0.2, 1.0), (0.5, 1.0), (0.9, 1.0), (-1.0, -1.0), (-1.0, -1.0), (-1.0, -1.0)];
    let expected = [(0.3, 0.1), (0.7, 0.2), (1.0, 0.28), (-0.82, 0.18), (-0.92, 0.08), (-1.0, -0.018)];
    for (i, (&(a_p, a_i), (u_want, s_want))) in steps.iter().zip(expected).enumerate() {
        let u = ia.apply(&mut st, a_p, a_i);
        assert!(close(u, u_want), "step {i}: u = {u}, want {u_want}");
        assert!(close(st.s_i, s_want), "step {i}: s_I = {}, want {s_want}", st.s_i);
        assert!((-1.0..=1.0).contains(&u), "step {i}: the applied action leaves [-1, 1]");
    }
    // Without anti-windup the integrator winds up past the clip and stays there.
    let mut no_aw = cfg.clone();
    no_aw.iasa.antiwindup_gain = 0.0;
    let ia0 = Iasa::new(&no_aw);
    let mut st0 = IasaState::default();
    let applied: Vec<f64> = (0..30).map(|_| ia0.apply(&mut st0, 0.5, 1.0)).collect();
    assert!(close(applied[0], 0.6) && applied[5..].iter().all(|&u| u == 1.0), "{applied:?}");
    assert!(close(st0.s_i, 3.0), "s_I = {}", st0.s_i);
    // With it, s_I settles where u = a_P + s_I just reaches the bound (the fixed point of
    // s ← s + 0.1 + (1 − 0.5 − s − 0.1)·0.1).
    let mut st1 = IasaState::default();
    for _ in 0..400 {
        ia.apply(&mut st1, 0.5, 1.0);
    }
    assert!((st1.s_i - 1.4).abs() < 1e-9, "s_I = {}", st1.s_i);
}

#[test]
fn the_penalty_fade_is_one_until_the_start_and_zero_at_the_end_of_the_budget() {
    let mut cfg = smoke_config(EnvKind::Acc);
    assert_eq!(cfg.iasa.penalty_fade_start_fraction, 0.5);
    let budget = cfg.train.env_steps; // 3000
    let env = Env::from_config(&cfg).unwrap();
    let mut t = Trainer::<f64>::new(&cfg, &env, RewardKind::Iasa, 0);
    let mut qua = Trainer::<f64>::new(&cfg, &env, RewardKind::Qua, 0);
    // (steps taken, k): 1 up to half the budget, then linear, 0 at (and past) the end.
    for (steps, k) in [(0, 1.0), (750, 1.0), (1500, 1.0), (2250, 0.5), (2700, 0.2), (3000, 0.0), (3100, 0.0)] {
        t.env_steps = steps;
        qua.env_steps = steps;
        assert!(close(t.iasa_fade(&cfg), k), "k at {steps} of {budget} steps = {}, want {k}", t.iasa_fade(&cfg));
        assert_eq!(t.next_command(&cfg).iasa_fade, t.iasa_fade(&cfg));
        assert_eq!(qua.iasa_fade(&cfg), 1.0, "the reward variants' factor is 1");
    }
    // Start 0 fades over the whole budget; start 1 never fades.
    cfg.iasa.penalty_fade_start_fraction = 0.0;
    assert!(close(cfg.iasa.fade(0.25), 0.75));
    cfg.iasa.penalty_fade_start_fraction = 1.0;
    assert_eq!(cfg.iasa.fade(1.0), 1.0);
    assert!(!cfg.iasa.follows_budget());
}

#[test]
fn the_shaped_reward_is_the_normalised_sum_and_the_task_reward_once_faded_out() {
    let cfg = config(EnvKind::Lane);
    let ia = Iasa::new(&cfg);
    let g = 1.0 - cfg.ddpg.gamma;
    // p = −|a|^0.5·(1 − γ)/3.
    assert!(close(ia.penalty(0.25), -0.5 * g / 3.0));
    assert!(close(ia.penalty(-1.0), -g / 3.0));
    assert_eq!(ia.penalty(0.0), 0.0);
    let (w_i, w_p) = (cfg.iasa.penalty_i_weight, cfg.iasa.penalty_p_weight);
    assert_eq!((w_i, w_p), (1.46321, 0.662572));
    let r = -0.37;
    for k in [1.0, 0.5] {
        let want = (r + w_i * k * ia.penalty(0.64) + w_p * k * ia.penalty(-0.09)) / (1.0 + w_i * k + w_p * k);
        assert!(close(ia.shaped_reward(r, -0.09, 0.64, k), want), "k = {k}");
    }
    // Faded out, the training reward is the task reward to the bit.
    for r in [-0.37, -1e5, 0.0] {
        assert_eq!(ia.shaped_reward(r, 0.8, -0.6, 0.0).to_bits(), r.to_bits());
    }
}

#[test]
fn the_observation_appends_error_previous_proportional_action_integrator_and_past_errors() {
    let mut cfg = config(EnvKind::Acc);
    cfg.iasa.past_errors = 3;
    let env = Env::from_config(&cfg).unwrap();
    let ia = Iasa::new(&cfg);
    assert_eq!(ia.extra_obs(), EXTRA_OBS + 3);
    assert_eq!(policy_obs_dim(&cfg, &env, RewardKind::Iasa), 3 + 3 + 3);
    assert_eq!(policy_obs_dim(&cfg, &env, RewardKind::Qua), 3);
    assert_eq!((action_dim(RewardKind::Iasa), action_dim(RewardKind::Pi1)), (2, 1));
    let scale = cfg.model.obs_scale[0];
    let mut st = IasaState::default();
    let mut out = [f64::NAN; 6];
    ia.observe(&st, 3.0, &mut out);
    assert_eq!(out, [-3.0 / scale, 0.0, 0.0, 0.0, 0.0, 0.0], "the episode starts with zeros");
    for (a_p, err) in [(0.5, 4.0), (-0.25, 2.0), (0.75, 1.0), (0.125, -1.0)] {
        ia.apply(&mut st, a_p, 0.0);
        ia.advance(&mut st, a_p, err);
    }
    ia.observe(&st, 0.5, &mut out);
    // Newest first: the errors before the last three steps' states, scaled.
    assert_eq!(out, [-0.5 / scale, 0.125, 0.0, -1.0 / scale, 1.0 / scale, 2.0 / scale]);
}

#[test]
fn an_iasa_actor_is_evaluated_on_the_plain_quadratic_cost() {
    let cfg = smoke_config(EnvKind::Acc);
    let env = Env::from_config(&cfg).unwrap();
    let t = Trainer::<f64>::new(&cfg, &env, RewardKind::Iasa, 4);
    assert_eq!(t.learner.actor.sizes.first(), Some(&policy_obs_dim(&cfg, &env, RewardKind::Iasa)));
    assert_eq!(t.learner.actor.n_out(), 2);
    assert_eq!(t.learner.critic.net.n_in(), policy_obs_dim(&cfg, &env, RewardKind::Iasa) + 2);
    let (traj, m) = evaluate(&cfg, &env, RewardKind::Iasa, &t.learner.actor);
    assert_eq!(m.training_return, m.episodic_reward, "no penalties in evaluation");
    assert_eq!(traj.actions.len(), env.horizon);
    assert!(traj.actions.iter().all(|u| (env.u_min..=env.u_max).contains(u)));
    // An actor whose a_I output saturates at 1 drives the integrator (and the action) to the bound.
    let mut a = Mlp::new(vec![6, 4, 2], OutputActivation::Tanh, &mut Stream::new(0, 9));
    a.params.fill(0.0);
    let n = a.params.len();
    a.params[n - 1] = 50.0; // the bias of the a_I output
    let (traj, _) = evaluate(&cfg, &env, RewardKind::Iasa, &a);
    assert!(close(traj.actions[0], env.action_from_policy(libm::tanh(50.0) * 0.1)));
    assert_eq!(*traj.actions.last().unwrap(), env.action_from_policy(1.0));
}

#[test]
fn training_resets_the_wrapper_at_every_episode_start() {
    let cfg = smoke_config(EnvKind::Lane);
    let env = Env::from_config(&cfg).unwrap();
    let mut t = Trainer::<f64>::new(&cfg, &env, RewardKind::Iasa, 1);
    let mut stepper = t.local_stepper(&cfg, &env);
    let mut ended = 0;
    while ended < 3 {
        let ev = t.run_round(&cfg, &env, &mut stepper).unwrap();
        ended += ev.episodes_ended.len();
        for s in &t.env_snapshots {
            if s.t == 0 {
                assert_eq!(s.iasa, IasaState::default(), "a fresh episode starts with zero wrapper state");
            }
        }
    }
    assert!(t.env_snapshots.iter().any(|s| s.iasa.s_i != 0.0), "the integrator moves");
}

#[test]
fn the_iasa_section_is_left_out_of_the_canonical_text_at_its_defaults() {
    for env in [EnvKind::Acc, EnvKind::Lane] {
        let cfg = config(env);
        let text = toml::to_string(&cfg).unwrap();
        assert!(!text.contains("[iasa]"), "{text}");
        // The text of a configuration without the section parses to the same configuration.
        let back: Config = toml::from_str(&text).unwrap();
        assert_eq!(back, cfg);
        let mut changed = cfg.clone();
        changed.iasa.past_errors = 18;
        let text = toml::to_string(&changed).unwrap();
        assert!(text.contains("[iasa]") && text.contains("past_errors = 18"), "{text}");
        assert_eq!(toml::from_str::<Config>(&text).unwrap(), changed);
    }
    let mut bad = config(EnvKind::Acc);
    bad.iasa.past_errors = 21;
    assert!(bad.validate().unwrap_err().to_string().contains("iasa.past_errors"));
    bad.iasa.past_errors = 0;
    bad.iasa.penalty_fade_start_fraction = 1.5;
    assert!(bad.validate().unwrap_err().to_string().contains("iasa.penalty_fade_start_fraction"));
}
