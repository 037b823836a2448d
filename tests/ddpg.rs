//! The learner: the critic's regression gradient and the actor's deterministic policy gradient
//! against finite differences of the loss functions written out here, Polyak averaging and
//! gradient clipping inside an update, and whole training runs as a function of (config, seed),
//! in f64 and (determinism, no allocation) in f32.

use pireward::config::{DdpgConfig, LearnerKind, Precision};
use pireward::ddpg::Learner;
use pireward::nn::{Float, Mlp};
use pireward::replay::Batch;
use pireward::rng::Stream;
use pireward::train::Trainer;
use pireward::{Config, Env, EnvKind, RewardKind};

use crate::common::config;

const OBS_DIM: usize = 3;

fn small_ddpg() -> DdpgConfig {
    let mut c = config(EnvKind::Acc).ddpg;
    c.hidden = vec![5, 7];
    c.batch_size = 9;
    c.gamma = 0.9;
    c.reward_scale = 0.5;
    c.grad_clip_norm = 0.0;
    c.learner = LearnerKind::Ddpg;
    c
}

/// A learner whose networks are `U(±0.5)` everywhere (the default output layers are so small
/// that the gradients would test little) and whose buffer holds random transitions, every
/// third one terminal.
fn learner(cfg: &DdpgConfig, seed: u64) -> Learner {
    let mut l = Learner::<f64>::new(cfg, OBS_DIM, seed);
    let mut rng = Stream::new(seed, 3000);
    for net in [&mut l.actor, &mut l.actor_target, &mut l.critic.net, &mut l.critic.target] {
        for p in net.params.iter_mut() {
            *p = rng.uniform_in(-0.5, 0.5);
        }
    }
    for i in 0..40 {
        let o: Vec<f64> = (0..OBS_DIM).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        let n: Vec<f64> = (0..OBS_DIM).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        l.replay.push(&o, rng.uniform_in(-1.0, 1.0), rng.uniform_in(-2.0, 0.0), &n, i % 3 == 0);
    }
    l
}

/// `[obs; a]` per sample.
fn concat(obs: &[f64], a: &[f64]) -> Vec<f64> {
    a.iter().enumerate().flat_map(|(s, &a)| obs[s * OBS_DIM..(s + 1) * OBS_DIM].iter().copied().chain([a])).collect()
}

/// The critic target `y = scale·r + γ·(1 − terminal)·Q'(s', μ'(s'))`.
fn targets(cfg: &DdpgConfig, actor_target: &Mlp, critic_target: &Mlp, b: &Batch) -> Vec<f64> {
    let a_next = actor_target.forward(&b.next_obs, b.size).output().to_vec();
    let q_next = critic_target.forward(&concat(&b.next_obs, &a_next), b.size).output().to_vec();
    (0..b.size).map(|s| cfg.reward_scale * b.reward[s] + cfg.gamma * (1.0 - b.terminal[s]) * q_next[s]).collect()
}

/// The critic loss `mean_s (Q(s, a) − y)²`.
fn critic_loss(critic: &Mlp, b: &Batch, y: &[f64]) -> f64 {
    let q = critic.forward(&concat(&b.obs, &b.action), b.size).output().to_vec();
    q.iter().zip(y).map(|(q, y)| (q - y) * (q - y)).sum::<f64>() / b.size as f64
}

/// The actor loss `−mean_s Q(s, μ(s))`.
fn actor_loss(actor: &Mlp, critic: &Mlp, b: &Batch) -> f64 {
    let a = actor.forward(&b.obs, b.size).output().to_vec();
    -critic.forward(&concat(&b.obs, &a), b.size).output().iter().sum::<f64>() / b.size as f64
}

fn finite_difference(net: &Mlp, loss: impl Fn(&Mlp) -> f64) -> Vec<f64> {
    let h = 1e-6;
    (0..net.params.len())
        .map(|i| {
            let mut p = net.clone();
            p.params[i] += h;
            let mut m = net.clone();
            m.params[i] -= h;
            (loss(&p) - loss(&m)) / (2.0 * h)
        })
        .collect()
}

/// After Adam's first step from zero moments, `m = (1 − β1)·g`: the gradient the update used.
fn first_step_gradient(m: &[f64], beta1: f64) -> Vec<f64> {
    m.iter().map(|m| m / (1.0 - beta1)).collect()
}

fn assert_close(what: &str, analytic: &[f64], numeric: &[f64]) {
    let scale = numeric.iter().fold(0.0f64, |a, n| a.max(n.abs()));
    assert!(scale > 1e-2, "{what}: gradient too small to test anything ({scale:e})");
    for (i, (a, n)) in analytic.iter().zip(numeric).enumerate() {
        assert!((a - n).abs() <= 1e-6 * scale, "{what}: parameter {i}: update used {a:e}, finite difference {n:e}");
    }
}

#[test]
fn critic_and_actor_gradients_match_finite_differences_of_the_losses() {
    let cfg = small_ddpg();
    let mut l = learner(&cfg, 21);
    let (actor0, actor_t0, critic0, critic_t0) =
        (l.actor.clone(), l.actor_target.clone(), l.critic.net.clone(), l.critic.target.clone());
    // The minibatch the update will draw: the same stream from the same position.
    let mut b = Batch::default();
    l.replay.sample(cfg.batch_size, &mut l.replay_rng.clone(), &mut b);
    assert!(b.terminal.contains(&1.0) && b.terminal.contains(&0.0), "{:?}", b.terminal);
    let y = targets(&cfg, &actor_t0, &critic_t0, &b);

    let stats = l.update(1e-3, 1e-3, 0).unwrap();
    assert_eq!(stats.critic_loss.to_bits(), critic_loss(&critic0, &b, &y).to_bits(), "reported critic loss");

    let g_critic = first_step_gradient(&l.critic.opt.m, l.critic.opt.beta1);
    let fd_critic = finite_difference(&critic0, |c| critic_loss(c, &b, &y));
    assert_close("critic gradient", &g_critic, &fd_critic);

    // The actor step uses the critic as the critic step just left it.
    let critic1 = l.critic.net.clone();
    assert_ne!(critic1.params, critic0.params);
    let reported = stats.actor_loss.expect("DDPG updates the actor every time");
    assert!((reported - actor_loss(&actor0, &critic1, &b)).abs() <= 1e-15 * reported.abs().max(1.0));
    let g_actor = first_step_gradient(&l.actor_opt.m, l.actor_opt.beta1);
    let fd_actor = finite_difference(&actor0, |a| actor_loss(a, &critic1, &b));
    assert_close("actor gradient", &g_actor, &fd_actor);

    // Polyak averaging of both targets towards the updated networks, element by element.
    let tau = cfg.tau_polyak;
    for (name, target, before, online) in [
        ("actor target", &l.actor_target, &actor_t0, &l.actor),
        ("critic target", &l.critic.target, &critic_t0, &l.critic.net),
    ] {
        for i in 0..target.params.len() {
            let want = (1.0 - tau) * before.params[i] + tau * online.params[i];
            assert_eq!(target.params[i].to_bits(), want.to_bits(), "{name}[{i}]");
        }
    }
    assert_eq!(l.updates, 1);
}

#[test]
fn gradient_clipping_caps_the_norm_inside_an_update() {
    let mut cfg = small_ddpg();
    let unclipped = {
        let mut l = learner(&cfg, 22);
        l.update(1e-3, 1e-3, 0).unwrap();
        first_step_gradient(&l.critic.opt.m, 0.9)
    };
    let norm = |g: &[f64]| g.iter().map(|x| x * x).sum::<f64>().sqrt();
    let n0 = norm(&unclipped);
    cfg.grad_clip_norm = n0 / 4.0;
    let mut l = learner(&cfg, 22);
    l.update(1e-3, 1e-3, 0).unwrap();
    let clipped = first_step_gradient(&l.critic.opt.m, 0.9);
    let n1 = norm(&clipped);
    assert!(
        n1 <= cfg.grad_clip_norm * (1.0 + 1e-12) && n1 >= cfg.grad_clip_norm * (1.0 - 1e-9),
        "{n1} vs cap {}",
        n0 / 4.0
    );
    for (c, u) in clipped.iter().zip(&unclipped) {
        assert!((c - u / 4.0).abs() <= 1e-12 * n0, "clipping must only scale: {c} vs {u}/4");
    }
    let actor = norm(&first_step_gradient(&l.actor_opt.m, 0.9));
    assert!(actor <= cfg.grad_clip_norm * (1.0 + 1e-12), "actor gradient norm {actor} above the cap");
}

/// A run small enough for a unit test: narrow networks, a short warm-up, a budget of 1,500
/// environment steps evaluated every 300.
fn small_config(env: EnvKind) -> Config {
    let mut cfg = config(env);
    cfg.ddpg.hidden = vec![8, 8];
    cfg.ddpg.batch_size = 16;
    cfg.ddpg.warmup_steps = 100;
    cfg.train.env_steps = 1500;
    cfg.train.eval_every_steps = 300;
    cfg.validate().unwrap();
    cfg
}

fn train(cfg: &Config, kind: RewardKind, seed: u64) -> Trainer {
    let env = Env::from_config(cfg).unwrap();
    let mut t = Trainer::<f64>::new(cfg, &env, kind, seed);
    let mut stepper = t.local_stepper(cfg, &env);
    while !t.is_done(cfg) {
        t.run_round(cfg, &env, &mut stepper).unwrap();
    }
    t
}

fn curve_bits(t: &Trainer) -> Vec<u64> {
    t.curve
        .iter()
        .flat_map(|p| {
            let m = &p.metrics;
            [p.episode, p.env_steps]
                .into_iter()
                .chain(
                    [
                        m.steady_state_error,
                        m.steady_state_error_tail,
                        m.episodic_reward,
                        m.training_return,
                        m.rate_peak,
                        m.rate_rms,
                    ]
                    .map(f64::to_bits),
                )
                .collect::<Vec<_>>()
        })
        .collect()
}

fn param_bits(t: &Trainer) -> Vec<u64> {
    t.learner.param_vectors().iter().flat_map(|v| v.iter().map(|x| x.to_bits())).collect()
}

#[test]
fn same_config_and_seed_give_identical_runs_and_another_seed_does_not() {
    for (env, kind) in [(EnvKind::Acc, RewardKind::Pi1), (EnvKind::Lane, RewardKind::Qua)] {
        let cfg = small_config(env);
        let a = train(&cfg, kind, 3);
        let b = train(&cfg, kind, 3);
        assert!(a.learner.updates > 100, "{env:?}: only {} updates; the test would test little", a.learner.updates);
        assert!(a.curve.len() >= 4, "{env:?}: {} evaluations", a.curve.len());
        assert_eq!(a.params_digest(), b.params_digest(), "{env:?}");
        assert_eq!(a.curve_digest(), b.curve_digest(), "{env:?}");
        assert_eq!(param_bits(&a), param_bits(&b), "{env:?}");
        assert_eq!(curve_bits(&a), curve_bits(&b), "{env:?}");
        assert_eq!((a.round, a.env_steps, a.learner.updates), (b.round, b.env_steps, b.learner.updates));

        let c = train(&cfg, kind, 4);
        assert_ne!(a.params_digest(), c.params_digest(), "{env:?}: seeds 3 and 4");
        assert_ne!(a.curve_digest(), c.curve_digest(), "{env:?}: seeds 3 and 4");
    }
}

/// The f32 learner (`ddpg.precision = "f32"`): a run is as deterministic as in f64, its
/// networks are f32 values initialised from the same draws (the f64 initial values rounded), and
/// it learns other numbers than the f64 learner, with the same counters.
#[test]
fn f32_runs_are_deterministic_and_start_from_the_rounded_f64_draws() {
    for (env, kind) in [(EnvKind::Acc, RewardKind::Qua), (EnvKind::Lane, RewardKind::Pi2)] {
        let mut cfg = small_config(env);
        cfg.ddpg.precision = Precision::F32;
        let e = Env::from_config(&cfg).unwrap();
        let fresh32 = Trainer::<f32>::new(&cfg, &e, kind, 3);
        let fresh64 = Trainer::<f64>::new(&cfg, &e, kind, 3);
        assert_eq!(fresh32.learner.cfg.precision, Precision::F32);
        assert_eq!(fresh64.learner.cfg.precision, Precision::F64, "the type decides, not the key");
        for (a, b) in fresh32.learner.param_vectors().iter().zip(fresh64.learner.param_vectors()) {
            assert!(a.iter().zip(b).all(|(x, y)| *x == *y as f32), "{env:?}: f32 init = rounded f64 init");
        }
        let run = |seed| {
            let mut t = Trainer::<f32>::new(&cfg, &e, kind, seed);
            let mut stepper = t.local_stepper(&cfg, &e);
            while !t.is_done(&cfg) {
                t.run_round(&cfg, &e, &mut stepper).unwrap();
            }
            t
        };
        let (a, b) = (run(3), run(3));
        assert!(a.learner.updates > 100, "{env:?}: only {} updates", a.learner.updates);
        assert_eq!(a.params_digest(), b.params_digest(), "{env:?}");
        assert_eq!(a.curve_digest(), b.curve_digest(), "{env:?}");
        let f64_run = train(&small_config(env), kind, 3);
        assert_eq!(
            (a.round, a.env_steps, a.learner.updates),
            (f64_run.round, f64_run.env_steps, f64_run.learner.updates)
        );
        assert_ne!(a.params_digest(), f64_run.params_digest(), "{env:?}: f32 and f64 learn other numbers");
        // Four bytes a parameter in the digest: 4 networks of the same sizes as f64's 8-byte ones.
        let count: usize = a.learner.param_vectors().iter().map(|v| v.len()).sum();
        assert_eq!(count, f64_run.learner.param_vectors().iter().map(|v| v.len()).sum::<usize>());
    }
}

#[test]
fn td3_runs_are_deterministic_too() {
    let mut cfg = small_config(EnvKind::Acc);
    cfg.ddpg.learner = LearnerKind::Td3;
    let a = train(&cfg, RewardKind::Qua, 5);
    let b = train(&cfg, RewardKind::Qua, 5);
    assert_eq!(param_bits(&a), param_bits(&b));
    assert_eq!(curve_bits(&a), curve_bits(&b));
    assert_eq!(a.learner.param_vectors().len(), 6);
}

/// Counts the allocations of the current thread, so that a test can see whether a call allocates
/// while other tests run on other threads.
struct CountingAlloc;

thread_local! {
    static ALLOCATIONS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

// SAFETY: every call is forwarded to the system allocator unchanged; the counter is a
// const-initialised thread-local `Cell`, which never allocates.
unsafe impl std::alloc::GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        unsafe { std::alloc::System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static COUNTING: CountingAlloc = CountingAlloc;

/// Allocations of the current thread so far (for other modules' no-allocation tests).
pub(crate) fn allocations() -> u64 {
    ALLOCATIONS.with(|c| c.get())
}

/// After the first update has sized every buffer, an update allocates nothing (DDPG and TD3 at
/// the bench's sizes, with clipping on, in both precisions).
#[test]
fn an_update_allocates_nothing_once_warm() {
    updates_allocate_nothing_once_warm::<f64>();
    updates_allocate_nothing_once_warm::<f32>();
}

fn updates_allocate_nothing_once_warm<F: Float>() {
    for kind in [LearnerKind::Ddpg, LearnerKind::Td3] {
        let mut cfg = config(EnvKind::Acc).ddpg;
        cfg.hidden = vec![64, 64];
        cfg.batch_size = 128;
        cfg.grad_clip_norm = 1.0;
        cfg.learner = kind;
        let mut l = Learner::<F>::new(&cfg, OBS_DIM, 5);
        let mut rng = Stream::new(5, 3001);
        for _ in 0..500 {
            let o: Vec<f64> = (0..OBS_DIM).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
            let n: Vec<f64> = (0..OBS_DIM).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
            l.replay.push(&o, rng.uniform_in(-1.0, 1.0), -rng.uniform(), &n, false);
        }
        let cold = ALLOCATIONS.with(|c| c.get());
        l.update(1e-3, 1e-3, 0).expect("finite");
        // The counter sees this thread's allocations: the first update sizes the buffers.
        assert!(ALLOCATIONS.with(|c| c.get()) > cold, "{kind:?}: the first update allocated nothing?");
        l.update(1e-3, 1e-3, 1).expect("finite");
        let before = ALLOCATIONS.with(|c| c.get());
        for round in 2..12 {
            l.update(1e-3, 1e-3, round).expect("finite");
        }
        let allocated = ALLOCATIONS.with(|c| c.get()) - before;
        assert_eq!(allocated, 0, "{kind:?}: 10 warm updates allocated {allocated} times");
    }
}

/// The budget and the cadences count environment steps summed over the instances, in whole
/// rounds: with rounds of 2 × 3 = 6 steps, an evaluation every 10 steps runs at the end of the
/// first round whose cumulative count crosses 10, 20, 30, …, and a budget of 50 ends after the
/// round that reaches 54. Episodes are counted along the way, not budgeted.
#[test]
fn budget_and_cadences_count_environment_steps_in_whole_rounds() {
    let mut cfg = small_config(EnvKind::Lane);
    cfg.ddpg.warmup_steps = 20;
    cfg.train.n_envs = 2;
    cfg.train.steps_per_round = 3;
    cfg.train.env_steps = 50;
    cfg.train.eval_every_steps = 10;
    cfg.train.checkpoint_every_steps = 25;
    cfg.validate().unwrap();
    let env = Env::from_config(&cfg).unwrap();
    let mut t = Trainer::<f64>::new(&cfg, &env, RewardKind::Qua, 0);
    let mut stepper = t.local_stepper(&cfg, &env);
    let mut checkpoints = Vec::new();
    while !t.is_done(&cfg) {
        let ev = t.run_round(&cfg, &env, &mut stepper).unwrap();
        if ev.checkpoint_due {
            checkpoints.push(t.env_steps);
        }
        assert_eq!(
            ev.evaluation.map(|p| p.env_steps),
            t.curve.last().filter(|p| p.env_steps == t.env_steps).map(|p| p.env_steps)
        );
    }
    assert_eq!(t.env_steps, 54);
    assert_eq!(t.round, 9);
    assert_eq!(t.curve.iter().map(|p| p.env_steps).collect::<Vec<_>>(), [12, 24, 30, 42, 54]);
    assert_eq!(checkpoints, [30, 54]);
    // Each point records the episodes finished by then: counted, never decreasing.
    assert!(t.curve.windows(2).all(|w| w[0].episode <= w[1].episode));
    assert_eq!(t.curve.last().map(|p| p.episode), Some(t.episodes_done));
}
