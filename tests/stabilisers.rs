//! The optional stabilisers do what their config keys say: the linear schedules give the
//! documented values, TD3's target smoothing noise is clipped and comes from its own stream, and
//! turning TD3 on changes the learner while DDPG runs ignore the TD3 keys; the issue-13
//! stabilisers of docs/spec.md §8.1 (the PI-weight curriculum, the envelope penalty cap, the
//! observation of `t/T` and `c_I/c_nmax`) give their documented values and are exactly inert
//! when off.

use pireward::config::Config;
use pireward::ddpg::{target_policy_noise, Learner};
use pireward::env::{MAX_OBS, MAX_STATE};
use pireward::nn::{Mlp, OutputActivation};
use pireward::rng::{Stream, STREAM_TD3_TARGET};
use pireward::train::{capped_penalty, EnvRunner, RoundCommand, Trainer, Transition};
use pireward::{Env, EnvKind, Reward, RewardKind};

use crate::common::config;

#[test]
fn schedules_decay_linearly_over_the_budget() {
    let mut cfg = config(EnvKind::Acc);
    cfg.train.episodes = 100;
    cfg.ddpg.noise_sigma = 0.2;
    cfg.ddpg.noise_final_fraction = 0.1;
    cfg.ddpg.lr_final_fraction = 0.5;
    let env = Env::from_config(&cfg).unwrap();
    let mut t = Trainer::new(&cfg, &env, RewardKind::Qua, 0);
    for (episodes, noise_factor, lr_factor) in [(0, 1.0, 1.0), (50, 0.55, 0.75), (100, 0.1, 0.5), (150, 0.1, 0.5)] {
        t.episodes_done = episodes;
        let got = t.schedule_factor(&cfg, cfg.ddpg.noise_final_fraction);
        assert!((got - noise_factor).abs() < 1e-15, "noise factor at {episodes}: {got}");
        let sigma = t.next_command(&cfg).noise_sigma;
        assert!((sigma - 0.2 * noise_factor).abs() < 1e-15, "sigma at {episodes}: {sigma}");
        let lr = t.schedule_factor(&cfg, cfg.ddpg.lr_final_fraction);
        assert!((lr - lr_factor).abs() < 1e-15, "lr factor at {episodes}: {lr}");
    }
    // Fraction 1 means off: constant.
    t.episodes_done = 70;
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

/// A round command of the warm-up kind (uniform random actions) with the curriculum's factor.
fn warmup_command(omega4_factor: f64) -> RoundCommand {
    RoundCommand { round: 0, warmup: true, noise_sigma: 0.0, omega4_factor }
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
    cfg.train.episodes = 100;
    let env = Env::from_config(&cfg).unwrap();
    let mut t = Trainer::new(&cfg, &env, RewardKind::Pi1, 0);
    // Off (the default): exactly 1 at every progress, so the configured ω4 is used bit for bit.
    assert_eq!(cfg.pi.omega4_ramp_fraction, 0.0);
    for episodes in [0, 1, 50, 100, 200] {
        t.episodes_done = episodes;
        assert_eq!(t.next_command(&cfg).omega4_factor.to_bits(), 1f64.to_bits(), "off at {episodes}");
    }
    // On over 40 % of the budget: 0 at the start, linear to 1 at 40 episodes, 1 afterwards.
    cfg.pi.omega4_ramp_fraction = 0.4;
    cfg.validate().unwrap();
    for (episodes, want) in [(0, 0.0), (10, 0.25), (20, 0.5), (30, 0.75), (40, 1.0), (41, 1.0), (100, 1.0), (150, 1.0)]
    {
        t.episodes_done = episodes;
        let got = t.next_command(&cfg).omega4_factor;
        assert!((got - want).abs() < 1e-15, "factor at episode {episodes}: {got}, want {want}");
        assert_eq!(got, t.omega4_factor(&cfg));
        // It follows the schedules' progress: 1 − schedule_factor(0) is that progress.
        let progress = 1.0 - t.schedule_factor(&cfg, 0.0);
        assert!((got - (progress / 0.4).min(1.0)).abs() < 1e-15);
    }
    // A ramp over the whole budget.
    cfg.pi.omega4_ramp_fraction = 1.0;
    t.episodes_done = 25;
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
        let trainer = Trainer::new(&cfg, &env, RewardKind::Pi1, 0);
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
    let off = toml::to_string(&cfg).unwrap();
    for key in ["omega4_ramp_fraction", "penalty_cap", "observe_time_and_integral", "[pi]"] {
        assert!(!off.contains(key), "an off key stays out of the canonical text: {key}");
    }
    cfg.pi.omega4_ramp_fraction = 0.25;
    cfg.envelope.penalty_cap = 50.0;
    cfg.model.observe_time_and_integral = true;
    let on = toml::to_string(&cfg).unwrap();
    for key in ["omega4_ramp_fraction = 0.25", "penalty_cap = 50.0", "observe_time_and_integral = true", "\n[pi]\n"] {
        assert!(on.contains(key), "{key} missing from:\n{on}");
    }
    let back: Config = toml::from_str(&on).unwrap();
    assert_eq!(back, cfg);
}
