//! The optional stabilisers do what their config keys say: the linear schedules give the
//! documented values, TD3's target smoothing noise is clipped and comes from its own stream, and
//! turning TD3 on changes the learner while DDPG runs ignore the TD3 keys; the issue-13
//! stabilisers of docs/spec.md §8.1 (the PI-weight curriculum, the envelope penalty cap, the
//! observation of `t/T` and `c_I/c_nmax`, the Huber critic loss, PopArt) give their documented
//! values and are exactly inert when off.

use pireward::config::{Config, CriticConfig, CriticLoss, DdpgConfig, ValueNorm};
use pireward::ddpg::{critic_loss_term, target_policy_noise, Learner};
use pireward::env::{MAX_OBS, MAX_STATE};
use pireward::nn::{Mlp, OutputActivation};
use pireward::popart::{PopArt, SIGMA_MIN};
use pireward::replay::Batch;
use pireward::rng::{Stream, STREAM_TD3_TARGET};
use pireward::train::{capped_penalty, EnvRunner, RoundCommand, Trainer, Transition};
use pireward::{Env, EnvKind, Reward, RewardKind};

use crate::common::config;

#[test]
fn schedules_decay_linearly_over_the_budget() {
    let mut cfg = config(EnvKind::Acc);
    cfg.train.env_steps = 100;
    cfg.ddpg.noise_sigma = 0.2;
    cfg.ddpg.noise_final_fraction = 0.1;
    cfg.ddpg.lr_final_fraction = 0.5;
    let env = Env::from_config(&cfg).unwrap();
    let mut t = Trainer::<f64>::new(&cfg, &env, RewardKind::Qua, 0);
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
    let mut l = Learner::<f64>::new(cfg, 3, 1);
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
    // qua and abs: the variant's own cost of staying is the specification's base penalty.
    for kind in [RewardKind::Qua, RewardKind::Abs] {
        let r = Reward::new(kind, &cfg);
        let got = r.cost_of_staying(t, err, cost, steps);
        let want = steps as f64 * kind.base_cost(cost);
        assert_eq!(got.to_bits(), want.to_bits(), "{kind:?}: the variant penalty is the specification's, bit for bit");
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

/// A round command of the warm-up kind (uniform random actions) with the curriculum's factor.
fn warmup_command(omega4_factor: f64) -> RoundCommand {
    RoundCommand { round: 0, warmup: true, noise_sigma: 0.0, omega4_factor, iasa_fade: 1.0 }
}

fn actor_for(env: &Env) -> Mlp {
    Mlp::new(vec![env.obs_dim(), 4, 1], OutputActivation::Tanh, &mut Stream::new(3, 1))
}

/// `steps` transitions of environment 0 of `kind`, every round command as given.
fn run_steps(cfg: &Config, kind: RewardKind, cmd: &RoundCommand, steps: usize) -> Vec<Transition> {
    let env = Env::from_config(cfg).unwrap();
    let actor = actor_for(&env);
    let mut runner = EnvRunner::new(cfg, &env, kind, 5, 0);
    let mut obs = [0.0; MAX_OBS];
    (0..steps).map(|_| runner.step(cmd, &actor, &mut obs)).collect()
}

#[test]
fn omega4_ramp_rises_linearly_over_its_fraction_of_the_budget_then_stays() {
    let mut cfg = config(EnvKind::Acc);
    cfg.train.env_steps = 100;
    let env = Env::from_config(&cfg).unwrap();
    let mut t = Trainer::<f64>::new(&cfg, &env, RewardKind::Pi1, 0);
    // Off (the spec's default; the recipe turns it on): exactly 1 at every progress, so the
    // configured ω4 is used bit for bit.
    cfg.pi.omega4_ramp_fraction = 0.0;
    for steps in [0, 1, 50, 100, 200] {
        t.env_steps = steps;
        assert_eq!(t.next_command(&cfg).omega4_factor.to_bits(), 1f64.to_bits(), "off at {steps}");
    }
    // On over 40 % of the budget: 0 at the start, linear to 1 at 40 steps, 1 afterwards.
    cfg.pi.omega4_ramp_fraction = 0.4;
    cfg.validate().unwrap();
    for (steps, want) in [(0, 0.0), (10, 0.25), (20, 0.5), (30, 0.75), (40, 1.0), (41, 1.0), (100, 1.0), (150, 1.0)] {
        t.env_steps = steps;
        let got = t.next_command(&cfg).omega4_factor;
        assert!((got - want).abs() < 1e-15, "factor at step {steps}: {got}, want {want}");
        assert_eq!(got, t.omega4_factor(&cfg));
        // It follows the schedules' progress: 1 − schedule_factor(0) is that progress.
        let progress = 1.0 - t.schedule_factor(&cfg, 0.0);
        assert!((got - (progress / 0.4).min(1.0)).abs() < 1e-15);
    }
    // A ramp over the whole budget.
    cfg.pi.omega4_ramp_fraction = 1.0;
    t.env_steps = 25;
    assert!((t.next_command(&cfg).omega4_factor - 0.25).abs() < 1e-15);
    // Out of range is refused by name.
    for bad in [-0.1, 1.5, f64::NAN] {
        cfg.pi.omega4_ramp_fraction = bad;
        let msg = cfg.validate().unwrap_err().to_string();
        assert!(msg.contains("pi.omega4_ramp_fraction"), "{msg}");
    }
}

#[test]
fn omega4_factor_scales_the_pi_term_and_the_variant_penalty() {
    let cfg = config(EnvKind::Acc);
    let env = Env::from_config(&cfg).unwrap();
    let cost = env.stage_cost(2.0, 0.5, 1.0);
    for kind in [RewardKind::Pi1, RewardKind::Pi2] {
        let mut full = Reward::new(kind, &cfg);
        let mut half = Reward::new(kind, &cfg);
        let mut zero = Reward::new(kind, &cfg);
        half.set_omega4_factor(0.5);
        zero.set_omega4_factor(0.0);
        assert_eq!(zero.omega4(), 0.0);
        for t in 0..400 {
            let (f, h, z) = (full.step(t, 2.0, cost), half.step(t, 2.0, cost), zero.step(t, 2.0, cost));
            // The accumulator does not depend on the weight; only the charged term does.
            assert_eq!(full.integral(), half.integral());
            let pi_term = -f.reward - cost.qua;
            let want = cost.qua + 0.5 * pi_term;
            assert!((-h.reward - want).abs() <= 1e-12 * want, "{kind:?} t {t}");
            assert_eq!((-z.reward).to_bits(), cost.qua.to_bits(), "{kind:?}: factor 0 is qua, bit for bit");
        }
        // The "variant" envelope penalty charges the weight in force.
        let (t, steps) = (300, 299);
        let stay = env.stage_cost(31.0, 0.0, 0.0);
        let (pf, ph) = (full.cost_of_staying(t, 31.0, stay, steps), half.cost_of_staying(t, 31.0, stay, steps));
        let want = steps as f64 * stay.qua + 0.5 * (pf - steps as f64 * stay.qua);
        assert!((ph - want).abs() <= 1e-9 * want, "{kind:?}: {ph} vs {want}");
        // Factor 1 restores the configured weight exactly.
        half.set_omega4_factor(1.0);
        assert_eq!(half.omega4().to_bits(), full.omega4().to_bits());
    }
}

#[test]
fn the_round_command_carries_the_ramped_weight_to_the_environments() {
    // With factor 0 a pi1 environment is charged exactly qua's reward; factor 1 is pi1's own.
    let mut cfg = config(EnvKind::Acc);
    cfg.envelope.enabled = false;
    let steps = 300; // past pi1.t_threshold = 125, so the integral term is non-zero
    let qua = run_steps(&cfg, RewardKind::Qua, &warmup_command(1.0), steps);
    let pi1_off = run_steps(&cfg, RewardKind::Pi1, &warmup_command(0.0), steps);
    let pi1_full = run_steps(&cfg, RewardKind::Pi1, &warmup_command(1.0), steps);
    for t in 0..steps {
        assert_eq!(qua[t].reward.to_bits(), pi1_off[t].reward.to_bits(), "step {t}");
        assert_eq!(qua[t].action.to_bits(), pi1_full[t].action.to_bits(), "same actions (same stream)");
    }
    assert!(pi1_full[steps - 1].reward < qua[steps - 1].reward, "the full weight charges the integral");
}

#[test]
fn penalty_cap_clips_the_exit_penalty_only_when_on() {
    assert_eq!(capped_penalty(9e5, Some(100.0)), 100.0);
    assert_eq!(capped_penalty(50.0, Some(100.0)), 50.0);
    assert_eq!(capped_penalty(100.0, Some(100.0)), 100.0);
    assert_eq!(capped_penalty(9e5, None), 9e5);
    assert!(capped_penalty(f64::NAN, Some(100.0)).is_nan(), "a NaN penalty must not hide behind the cap");
    // 0 and inf are off; negatives and NaN are refused by name.
    let mut cfg = config(EnvKind::Acc);
    for off in [0.0, f64::INFINITY] {
        cfg.envelope.penalty_cap = off;
        cfg.validate().unwrap();
        assert_eq!(cfg.envelope.cap(), None, "{off} is off");
    }
    cfg.envelope.penalty_cap = 100.0;
    assert_eq!(cfg.envelope.cap(), Some(100.0));
    for bad in [-1.0, f64::NAN] {
        cfg.envelope.penalty_cap = bad;
        let msg = cfg.validate().unwrap_err().to_string();
        assert!(msg.contains("envelope.penalty_cap"), "{msg}");
    }
}

#[test]
fn penalty_cap_bounds_the_terminal_reward_of_an_envelope_exit() {
    // An envelope of |e| <= 5 m around s_0 = (5, 5, 0): every action leaves it in the first step.
    let mut cfg = config(EnvKind::Acc);
    cfg.envelope.max_abs[0] = 5.0;
    cfg.envelope.penalty = pireward::config::EnvelopePenalty::Base;
    let env = Env::from_config(&cfg).unwrap();
    for (cap, kind) in [(0.0, RewardKind::Qua), (1.0, RewardKind::Qua), (1e9, RewardKind::Abs), (1.0, RewardKind::Pi1)]
    {
        cfg.envelope.penalty_cap = cap;
        let tr = run_steps(&cfg, kind, &warmup_command(1.0), 1)[0];
        assert!(tr.terminal && tr.episode_end && tr.episode_len == 1, "the first step leaves the envelope");
        // By hand: the stage reward of s_0 plus the base penalty at s_1, clipped to the cap.
        let s0 = env.initial_state;
        let u = env.action_from_policy(tr.action);
        let c0 = kind.base_cost(env.stage_cost(env.error(&s0), u, env.rate(&s0, u)));
        let s1 = env.step(&s0, u);
        let penalty = (env.horizon - 1) as f64 * kind.base_cost(env.stage_cost(env.error(&s1), 0.0, 0.0));
        assert!(penalty > 1.0, "the uncapped penalty exceeds the cap of 1");
        let charged = if cap > 0.0 { penalty.min(cap) } else { penalty };
        assert_eq!(tr.reward.to_bits(), (-c0 - charged).to_bits(), "cap {cap}, {kind:?}");
    }
}

#[test]
fn observing_time_and_integral_appends_t_over_horizon_and_the_scaled_accumulator() {
    for env_kind in [EnvKind::Acc, EnvKind::Lane] {
        let mut cfg = config(env_kind);
        cfg.model.horizon = 40;
        cfg.pi1.t_threshold = 10;
        cfg.envelope.enabled = false;
        let d = cfg.state_dim();
        // Off: the observation is the scaled state and nothing else.
        let off = run_steps(&cfg, RewardKind::Pi1, &warmup_command(1.0), 5);
        assert_eq!(Env::from_config(&cfg).unwrap().obs_dim(), d);
        assert!(off.iter().all(|tr| tr.obs[d..].iter().chain(&tr.next_obs[d..]).all(|&x| x == 0.0)));

        cfg.model.observe_time_and_integral = true;
        let env = Env::from_config(&cfg).unwrap();
        assert_eq!((env.obs_dim(), cfg.obs_dim()), (d + 2, d + 2));
        assert!(d + 2 <= MAX_OBS && d <= MAX_STATE);
        let horizon = cfg.model.horizon;
        // Two episodes and a bit: the extra components restart with the episode.
        let trs = run_steps(&cfg, RewardKind::Pi1, &warmup_command(1.0), 2 * horizon + 3);
        let (mut s, mut c) = (env.initial_state, 0.0);
        for (k, tr) in trs.iter().enumerate() {
            let t = k % horizon;
            if t == 0 {
                (s, c) = (env.initial_state, 0.0);
            }
            // The hand-made episode: the same actions through the model, |err| summed from t_thr on.
            let mut want = [0.0; MAX_OBS];
            env.observe(&s, t, c / cfg.pi1.c_nmax, &mut want);
            assert_eq!(want[d], t as f64 / horizon as f64);
            assert_eq!(tr.obs, want, "{env_kind:?} step {k}: obs");
            if t >= cfg.pi1.t_threshold {
                c += env.error(&s).abs();
            }
            s = env.step(&s, env.action_from_policy(tr.action));
            let mut want_next = [0.0; MAX_OBS];
            for i in 0..d {
                want_next[i] = s[i] / env.obs_scale[i];
            }
            want_next[d] = (t + 1) as f64 / horizon as f64;
            want_next[d + 1] = c / cfg.pi1.c_nmax;
            assert_eq!(tr.next_obs, want_next, "{env_kind:?} step {k}: next_obs");
        }
        assert!(trs[horizon - 1].next_obs[d + 1] > 0.0, "the accumulator is observed");
        assert_eq!(trs[horizon - 1].next_obs[d], 1.0, "the episode's last next_obs is at t = T");
        // qua has no accumulator: its component stays 0; the networks take d + 2 inputs.
        let qua = run_steps(&cfg, RewardKind::Qua, &warmup_command(1.0), horizon);
        assert!(qua.iter().all(|tr| tr.obs[d + 1] == 0.0 && tr.next_obs[d + 1] == 0.0));
        let trainer = Trainer::<f64>::new(&cfg, &env, RewardKind::Pi1, 0);
        assert_eq!(trainer.learner.actor.sizes[0], d + 2);
        assert_eq!(trainer.learner.critic.net.sizes[0], d + 3);
        // Evaluation observes the same components (it would misread the actor's inputs otherwise).
        let (traj, _) = pireward::train::evaluate(&cfg, &env, RewardKind::Pi1, &trainer.learner.actor);
        assert_eq!(traj.states.len(), horizon + 1);
    }
}

#[test]
fn a_stabiliser_key_that_is_on_appears_in_the_canonical_text_and_round_trips() {
    let mut cfg = config(EnvKind::Lane);
    // Every stabiliser off (the recipe turns the ramp and, on the lane change, Huber on).
    cfg.pi = Default::default();
    cfg.critic = Default::default();
    let off = toml::to_string(&cfg).unwrap();
    for key in ["omega4_ramp_fraction", "penalty_cap", "observe_time_and_integral", "[pi]", "[critic]"] {
        assert!(!off.contains(key), "an off key stays out of the canonical text: {key}");
    }
    cfg.pi.omega4_ramp_fraction = 0.25;
    cfg.envelope.penalty_cap = 50.0;
    cfg.model.observe_time_and_integral = true;
    cfg.critic.loss = CriticLoss::Huber;
    cfg.critic.value_norm = ValueNorm::Popart;
    let on = toml::to_string(&cfg).unwrap();
    for key in [
        "omega4_ramp_fraction = 0.25",
        "penalty_cap = 50.0",
        "observe_time_and_integral = true",
        "\n[pi]\n",
        "\n[critic]\n",
        "loss = \"huber\"",
        "value_norm = \"popart\"",
    ] {
        assert!(on.contains(key), "{key} missing from:\n{on}");
    }
    let back: Config = toml::from_str(&on).unwrap();
    assert_eq!(back, cfg);
}

/// A learner on 3-dimensional observations whose networks are `U(±0.5)` everywhere (the default
/// output layer is too small to test a gradient with) and whose buffer holds random transitions
/// with rewards in [−20, 0], every third one terminal.
fn wide_learner(cfg: &DdpgConfig, critic: &CriticConfig, seed: u64) -> Learner {
    let mut l = Learner::<f64>::new(cfg, 3, seed).with_critic_config(critic);
    let mut rng = Stream::new(seed, 3000);
    for net in [&mut l.actor, &mut l.actor_target, &mut l.critic.net, &mut l.critic.target] {
        for p in net.params.iter_mut() {
            *p = rng.uniform_in(-0.5, 0.5);
        }
    }
    for i in 0..40 {
        let o: Vec<f64> = (0..3).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        let n: Vec<f64> = (0..3).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        l.replay.push(&o, rng.uniform_in(-1.0, 1.0), rng.uniform_in(-20.0, 0.0), &n, i % 3 == 0);
    }
    l
}

fn small_ddpg() -> DdpgConfig {
    let mut c = config(EnvKind::Acc).ddpg;
    c.hidden = vec![5, 7];
    c.batch_size = 9;
    c.gamma = 0.9;
    c.grad_clip_norm = 0.0;
    c
}

/// `[obs; a]` per sample (3-dimensional observations).
fn concat3(obs: &[f64], a: &[f64]) -> Vec<f64> {
    a.iter().enumerate().flat_map(|(s, &a)| obs[s * 3..(s + 1) * 3].iter().copied().chain([a])).collect()
}

/// The minibatch `l`'s next update draws, and its critic targets with identity statistics.
fn next_batch_and_targets(l: &Learner) -> (Batch, Vec<f64>) {
    let mut b = Batch::default();
    l.replay.sample(l.cfg.batch_size, &mut l.replay_rng.clone(), &mut b);
    let a_next = l.actor_target.forward(&b.next_obs, b.size).output().to_vec();
    let q_next = l.critic.target.forward(&concat3(&b.next_obs, &a_next), b.size).output().to_vec();
    let y = (0..b.size)
        .map(|s| l.cfg.reward_scale * b.reward[s] + l.cfg.gamma * (1.0 - b.terminal[s]) * q_next[s])
        .collect();
    (b, y)
}

#[test]
fn huber_loss_term_is_the_squared_error_inside_delta_and_linear_outside() {
    let delta = 0.5;
    for diff in [-3.0, -0.75, -0.5, -0.2, 0.0, 0.3, 0.5, 0.9, 4.0] {
        let got = critic_loss_term(diff, Some(delta));
        let want = if f64::abs(diff) <= delta { diff * diff } else { 2.0 * delta * f64::abs(diff) - delta * delta };
        assert!((got - want).abs() < 1e-15, "{diff}: {got} vs {want}");
        assert_eq!(critic_loss_term(diff, None), diff * diff);
        // Its derivative is 2·clamp(diff, −δ, δ) (central differences away from the kinks).
        if (f64::abs(diff) - delta).abs() > 1e-3 {
            let h = 1e-7;
            let fd = (critic_loss_term(diff + h, Some(delta)) - critic_loss_term(diff - h, Some(delta))) / (2.0 * h);
            assert!((fd - 2.0 * diff.clamp(-delta, delta)).abs() < 1e-6, "{diff}: derivative {fd}");
        }
    }
}

#[test]
fn huber_critic_gradient_matches_finite_differences_of_the_loss() {
    let cfg = small_ddpg();
    let probe = wide_learner(&cfg, &CriticConfig::default(), 21);
    let (b, y) = next_batch_and_targets(&probe);
    let q0 = probe.critic.net.forward(&concat3(&b.obs, &b.action), b.size).output().to_vec();
    // δ at the median residual: about half the samples are on each side of the kink.
    let mut r: Vec<f64> = q0.iter().zip(&y).map(|(q, y)| (q - y).abs()).collect();
    r.sort_by(f64::total_cmp);
    let delta = 0.5 * (r[b.size / 2] + r[b.size / 2 - 1]);
    let above = r.iter().filter(|&&x| x > delta).count();
    assert!(above >= 2 && above <= b.size - 2, "residuals on both sides of δ: {r:?}");
    let critic_cfg = CriticConfig { loss: CriticLoss::Huber, huber_delta: delta, ..CriticConfig::default() };
    let mut l = wide_learner(&cfg, &critic_cfg, 21);
    let critic0 = l.critic.net.clone();
    let loss = |c: &Mlp| {
        let q = c.forward(&concat3(&b.obs, &b.action), b.size).output().to_vec();
        q.iter().zip(&y).map(|(q, y)| critic_loss_term(q - y, Some(delta))).sum::<f64>() / b.size as f64
    };
    let stats = l.update(1e-3, 1e-3, 0).unwrap();
    assert_eq!(stats.critic_loss.to_bits(), loss(&critic0).to_bits(), "the reported loss is the Huber loss");
    // After Adam's first step from zero moments m = (1 − β1)·g: the gradient the update used.
    let g: Vec<f64> = l.critic.opt.m.iter().map(|m| m / (1.0 - l.critic.opt.beta1)).collect();
    let h = 1e-6;
    let mut scale = 0.0f64;
    let fd: Vec<f64> = (0..critic0.params.len())
        .map(|i| {
            let (mut p, mut m) = (critic0.clone(), critic0.clone());
            p.params[i] += h;
            m.params[i] -= h;
            let v = (loss(&p) - loss(&m)) / (2.0 * h);
            scale = scale.max(v.abs());
            v
        })
        .collect();
    assert!(scale > 1e-2, "gradient too small to test ({scale:e})");
    for (i, (a, n)) in g.iter().zip(&fd).enumerate() {
        assert!((a - n).abs() <= 1e-6 * scale, "parameter {i}: update used {a:e}, finite difference {n:e}");
    }
    // And it is not the squared error's gradient.
    let mut mse = wide_learner(&cfg, &CriticConfig::default(), 21);
    mse.update(1e-3, 1e-3, 0).unwrap();
    assert_ne!(mse.critic.opt.m, l.critic.opt.m);
}

#[test]
fn huber_with_an_infinite_delta_is_the_squared_error_bit_for_bit() {
    let cfg = small_ddpg();
    let inf = CriticConfig { loss: CriticLoss::Huber, huber_delta: f64::INFINITY, ..CriticConfig::default() };
    let (mut a, mut b) = (wide_learner(&cfg, &CriticConfig::default(), 4), wide_learner(&cfg, &inf, 4));
    for _ in 0..5 {
        let (sa, sb) = (a.update(1e-3, 1e-3, 0).unwrap(), b.update(1e-3, 1e-3, 0).unwrap());
        assert_eq!(sa.critic_loss.to_bits(), sb.critic_loss.to_bits());
    }
    assert_eq!(a.param_vectors(), b.param_vectors());
}

#[test]
fn popart_statistics_are_the_documented_running_moments() {
    let mut p = PopArt::new(0.1);
    assert_eq!((p.mean, p.sigma()), (0.0, 1.0), "identity statistics before the first batch");
    // The first batch sets the moments.
    assert_eq!(p.update(&[1.0, 2.0, 3.0]), (0.0, 1.0), "update returns the previous (μ, σ)");
    assert_eq!(p.mean, 2.0);
    assert!((p.second_moment - 14.0 / 3.0).abs() < 1e-15);
    assert!((p.sigma() - (2.0f64 / 3.0).sqrt()).abs() < 1e-15);
    // Later batches are folded in with step β.
    let (m0, v0) = (p.mean, p.second_moment);
    p.update(&[10.0, 20.0]);
    let (m1, v1) = (0.9 * m0 + 0.1 * 15.0, 0.9 * v0 + 0.1 * 250.0);
    assert!((p.mean - m1).abs() < 1e-14 && (p.second_moment - v1).abs() < 1e-13, "{p:?}");
    assert!((p.sigma() - (v1 - m1 * m1).sqrt()).abs() < 1e-13);
    // Normalising and denormalising are inverse: (y − μ)/σ and σ·ñ + μ.
    let mut v = [-5.0, 0.0, 17.5];
    p.normalise(&mut v);
    assert!((v[2] - (17.5 - p.mean) / p.sigma()).abs() < 1e-15);
    p.denormalise(&mut v);
    assert!((v[0] + 5.0).abs() < 1e-12 && v[1].abs() < 1e-12 && (v[2] - 17.5).abs() < 1e-12, "{v:?}");
    // Equal targets: σ stays at its floor instead of dividing by zero.
    let mut c = PopArt::new(0.5);
    c.update(&[-3.0; 8]);
    assert_eq!(c.sigma(), SIGMA_MIN);
}

#[test]
fn popart_rescaling_preserves_the_critics_unnormalised_outputs() {
    let mut rng = Stream::new(9, 1);
    let mut critic = Mlp::new(vec![4, 6, 5, 1], OutputActivation::Identity, &mut rng);
    for p in critic.params.iter_mut() {
        *p = rng.uniform_in(-0.5, 0.5);
    }
    let x: Vec<f64> = (0..4 * 20).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
    let mut p = PopArt::new(0.3);
    p.update(&[-2.0, -1.0, -0.5]);
    let mut before = critic.forward(&x, 20).output().to_vec();
    p.denormalise(&mut before);
    // Targets orders of magnitude away (an envelope-exit penalty) move μ and σ a lot.
    let old = p.update(&[-9e5, -1e-4, -3.0, -7e4]);
    assert!(p.sigma() > 1e4 * old.1, "the scale moved: {} -> {}", old.1, p.sigma());
    p.preserve(&mut critic, old);
    let mut after = critic.forward(&x, 20).output().to_vec();
    p.denormalise(&mut after);
    for (s, (a, b)) in after.iter().zip(&before).enumerate() {
        assert!((a - b).abs() <= 1e-9 * b.abs().max(1.0), "sample {s}: {a} vs {b}");
    }
}

#[test]
fn popart_in_the_learner_tracks_its_targets_and_travels_in_checkpoints() {
    let cfg = small_ddpg();
    let popart = CriticConfig { value_norm: ValueNorm::Popart, popart_beta: 0.01, ..CriticConfig::default() };
    let mut l = wide_learner(&cfg, &popart, 8);
    assert!(wide_learner(&cfg, &CriticConfig::default(), 8).popart.is_none(), "off: no statistics");
    // The first update's targets (identity statistics) set the moments, summed in sample order.
    let (_, y) = next_batch_and_targets(&l);
    l.update(1e-3, 1e-3, 0).unwrap();
    let p = l.popart.clone().expect("popart on");
    let n = y.len() as f64;
    assert_eq!(p.mean.to_bits(), (y.iter().sum::<f64>() / n).to_bits());
    assert_eq!(p.second_moment.to_bits(), (y.iter().fold(0.0, |a, &v| v.mul_add(v, a)) / n).to_bits());
    assert!(p.sigma() > 1.0, "rewards in [−20, 0] give σ > 1: {}", p.sigma());
    for _ in 0..5 {
        l.update(1e-3, 1e-3, 0).unwrap();
    }
    // A serialised learner (what a checkpoint holds) continues bit for bit, statistics included.
    let json = serde_json::to_string(&l).unwrap();
    let mut back: Learner = serde_json::from_str(&json).unwrap();
    assert_eq!(back.popart, l.popart);
    assert_eq!(back.critic_cfg, l.critic_cfg);
    for _ in 0..3 {
        l.update(1e-3, 1e-3, 0).unwrap();
        back.update(1e-3, 1e-3, 0).unwrap();
    }
    assert_eq!(back.param_vectors(), l.param_vectors());
    assert_eq!(back.popart, l.popart);
    // And the statistics change the learner: PopArt on is not PopArt off.
    let mut off = wide_learner(&cfg, &CriticConfig::default(), 8);
    for _ in 0..9 {
        off.update(1e-3, 1e-3, 0).unwrap();
    }
    assert_ne!(off.critic.net.params, l.critic.net.params);
}

#[test]
fn critic_keys_are_checked_by_name() {
    let mut cfg = config(EnvKind::Acc);
    for bad in [0.0, -1.0, f64::NAN] {
        cfg.critic.huber_delta = bad;
        let msg = cfg.validate().unwrap_err().to_string();
        assert!(msg.contains("critic.huber_delta"), "{msg}");
    }
    cfg.critic.huber_delta = f64::INFINITY;
    cfg.validate().unwrap();
    for bad in [0.0, 1.5, f64::NAN] {
        cfg.critic.popart_beta = bad;
        let msg = cfg.validate().unwrap_err().to_string();
        assert!(msg.contains("critic.popart_beta"), "{msg}");
    }
}

/// The Huber loss and PopArt add no allocation to a warm update (DDPG and TD3, every critic
/// setting at once), like the plain learner (`ddpg::an_update_allocates_nothing_once_warm`).
#[test]
fn critic_stabilisers_allocate_nothing_in_a_warm_update() {
    let critic =
        CriticConfig { loss: CriticLoss::Huber, huber_delta: 0.5, value_norm: ValueNorm::Popart, popart_beta: 1e-3 };
    for kind in [pireward::config::LearnerKind::Ddpg, pireward::config::LearnerKind::Td3] {
        let mut cfg = config(EnvKind::Acc).ddpg;
        cfg.hidden = vec![64, 64];
        cfg.batch_size = 128;
        cfg.learner = kind;
        let mut l = wide_learner(&cfg, &critic, 6);
        for _ in 0..200 {
            l.replay.push(&[0.1, 0.2, 0.3], 0.5, -1.0, &[0.2, 0.3, 0.4], false);
        }
        l.update(1e-3, 1e-3, 0).unwrap();
        l.update(1e-3, 1e-3, 1).unwrap();
        let before = crate::ddpg::allocations();
        for round in 2..12 {
            l.update(1e-3, 1e-3, round).unwrap();
        }
        assert_eq!(crate::ddpg::allocations() - before, 0, "{kind:?}: warm updates allocated");
        assert!(l.popart.as_ref().is_some_and(|p| p.started));
    }
}

#[test]
fn warm_start_takes_exactly_the_source_networks_and_nothing_else() {
    let mut cfg = config(EnvKind::Acc);
    cfg.ddpg = small_ddpg();
    let env = Env::from_config(&cfg).unwrap();
    // A source learner that has trained: moved networks, non-zero moments, a full buffer.
    let mut source = wide_learner(&cfg.ddpg, &CriticConfig::default(), 12);
    for _ in 0..4 {
        source.update(1e-3, 1e-3, 0).unwrap();
    }
    let mut t = Trainer::<f64>::new(&cfg, &env, RewardKind::Pi1, 3);
    let fresh = Trainer::<f64>::new(&cfg, &env, RewardKind::Pi1, 3);
    t.warm_start_from(&source).unwrap();
    assert_eq!(t.learner.param_vectors(), source.param_vectors(), "actor, critic and targets, bit for bit");
    // Everything else is this run's own fresh state.
    assert_eq!(t.learner.actor_opt, fresh.learner.actor_opt);
    assert_eq!(t.learner.critic.opt, fresh.learner.critic.opt);
    assert!(t.learner.replay.is_empty() && t.learner.updates == 0);
    assert_eq!(t.learner.replay_rng.word_pos(), fresh.learner.replay_rng.word_pos());
    assert_eq!((t.round, t.env_steps, t.episodes_done), (0, 0, 0));
    // Another shape or value normalisation is refused by what differs.
    let mut other = cfg.clone();
    other.ddpg.hidden = vec![4, 4];
    let mut t2 = Trainer::<f64>::new(&other, &env, RewardKind::Pi1, 3);
    assert!(t2.warm_start_from(&source).unwrap_err().to_string().contains("actor sizes"));
    let mut pop = cfg.clone();
    pop.critic.value_norm = ValueNorm::Popart;
    let mut t3 = Trainer::<f64>::new(&pop, &env, RewardKind::Pi1, 3);
    assert!(t3.warm_start_from(&source).unwrap_err().to_string().contains("critic.value_norm"));
    // With PopArt on both sides the statistics come along (the critic's outputs are in their units).
    let mut pop_source = wide_learner(&cfg.ddpg, &pop.critic, 12);
    pop_source.update(1e-3, 1e-3, 0).unwrap();
    t3.warm_start_from(&pop_source).unwrap();
    assert_eq!(t3.learner.popart, pop_source.popart);
}

/// `train.actor_average_rate`: the average starts at the initial actor, follows
/// `avg ← (1 − r)·avg + r·actor` after every update (the targets' Polyak arithmetic, bit for
/// bit), and changes no bit of training; off (0), there is none.
#[test]
fn the_actor_average_follows_every_update_and_leaves_training_alone() {
    actor_average_follows_every_update::<f64>();
    actor_average_follows_every_update::<f32>();
}

fn actor_average_follows_every_update<F: pireward::nn::Float>() {
    let mut cfg = crate::snapshots::smoke_config(EnvKind::Acc);
    cfg.train.env_steps = 400;
    cfg.train.n_envs = 1; // one update a round, so that the test sees the actor after each
    cfg.ddpg.precision = F::PRECISION;
    let env = Env::from_config(&cfg).unwrap();
    let mut plain = Trainer::<F>::new(&cfg, &env, RewardKind::Qua, 3);
    assert!(plain.actor_average.is_none() && plain.average_actor().is_none());
    cfg.train.actor_average_rate = 0.25;
    let mut avg = Trainer::<F>::new(&cfg, &env, RewardKind::Qua, 3);
    assert_eq!(avg.actor_average.as_deref(), Some(avg.learner.actor.params.as_slice()), "starts at the initial actor");
    // The same average through `Mlp::polyak_from`, one step per update.
    let mut reference = avg.learner.actor.clone();
    let (mut sa, mut sb) = (plain.local_stepper(&cfg, &env), avg.local_stepper(&cfg, &env));
    let mut updates_seen = 0;
    while !avg.is_done(&cfg) {
        let before = avg.learner.updates;
        plain.run_round(&cfg, &env, &mut sa).unwrap();
        avg.run_round(&cfg, &env, &mut sb).unwrap();
        assert!(avg.learner.updates - before <= 1, "one update a round");
        if avg.learner.updates > before {
            reference.polyak_from(&avg.learner.actor, 0.25);
            updates_seen += 1;
        }
        assert_eq!(avg.actor_average.as_deref(), Some(reference.params.as_slice()), "round {}", avg.round);
    }
    assert!(updates_seen > 100, "the run must train: {updates_seen} updates");
    assert_eq!(plain.params_digest(), avg.params_digest(), "the average changes no bit of training");
    assert_eq!(plain.curve_digest(), avg.curve_digest());
    assert_ne!(avg.average_actor().unwrap().params, avg.learner.actor.params, "an average, not the actor");
}

#[test]
fn the_actor_average_rate_is_checked_and_left_out_of_the_text_when_off() {
    let mut cfg = config(EnvKind::Lane);
    assert!(!toml::to_string(&cfg).unwrap().contains("actor_average_rate"), "off: not in the canonical text");
    for bad in [-0.1, 1.0, f64::NAN] {
        cfg.train.actor_average_rate = bad;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("train.actor_average_rate"), "{bad}: {e}");
    }
    cfg.train.actor_average_rate = 1e-3;
    cfg.validate().unwrap();
    assert!(toml::to_string(&cfg).unwrap().contains("actor_average_rate = 0.001"));
}
