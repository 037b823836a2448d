//! `pireward bench`: the learner's gradient updates per second (batch 128, hidden [64, 64], ACC) in
//! both precisions (`ddpg.precision` f64 and f32), its FLOP count, GFLOP/s and fraction of the
//! CPU's fused multiply-add peak in that precision (measured here), the kernels' GFLOP/s alone in
//! f64 and f32, environment steps per second for both models, the policy's single-observation
//! forward pass, and the peak resident memory of a short training run at the default ACC
//! configuration (a child process).
//! Each rate is the median of several repetitions after a warm-up, so a noisy shared machine
//! moves it less.

use std::time::Instant;

use anyhow::{bail, Context, Result};
use pireward::config::{DdpgConfig, Precision};
use pireward::ddpg::Learner;
use pireward::nn::{
    dense_backward_input_relu, dense_backward_params, dense_forward_relu, Float, GradInit, Mlp, OutputActivation,
};
use pireward::rng::Stream;
use pireward::{Env, EnvKind};

/// Multiply-adds of one dense pass over `sizes`, counting 2 FLOP each, for `batch` samples;
/// `skip_first` leaves out layer 0 (an input gradient that is not needed).
fn pass_flops(sizes: &[usize], batch: usize, skip_first: bool) -> f64 {
    sizes
        .windows(2)
        .enumerate()
        .filter(|(l, _)| !(skip_first && *l == 0))
        .map(|(_, p)| 2.0 * (p[0] * p[1] * batch) as f64)
        .sum()
}

/// FLOP of one DDPG update as `Learner::update` performs it.
pub fn flops_per_update(ddpg: &pireward::config::DdpgConfig, obs_dim: usize, batch: usize) -> f64 {
    let actor = ddpg.actor_sizes(obs_dim);
    let critic = ddpg.critic_sizes(obs_dim);
    let fwd = |s: &[usize]| pass_flops(s, batch, false);
    // Target: actor' and critic' forward. Critic step: forward, parameter gradient, input
    // gradients of layers above the first. Actor step: actor forward, critic forward, critic input
    // gradients above the first layer plus the first layer's action row only, actor parameter
    // gradient and input gradients above layer 0.
    let action_row = 2.0 * (critic[1] * batch) as f64;
    fwd(&actor)
        + fwd(&critic)
        + fwd(&critic)
        + pass_flops(&critic, batch, false)
        + pass_flops(&critic, batch, true)
        + fwd(&actor)
        + fwd(&critic)
        + pass_flops(&critic, batch, true)
        + action_row
        + pass_flops(&actor, batch, false)
        + pass_flops(&actor, batch, true)
}

/// Independent f64 sums in the peak loop: enough to cover the fused multiply-add's latency on
/// two FMA units, few enough to stay in the vector registers the build targets (16 of 32 zmm on
/// AVX-512, 12 of 16 ymm with AVX, 12 of 16 xmm otherwise). Chosen at compile time, like the
/// kernels' tiles; f32 uses twice as many, in the same registers.
#[cfg(target_feature = "avx512f")]
const PEAK_CHAINS_F64: usize = 16 * 8;
#[cfg(all(not(target_feature = "avx512f"), target_feature = "avx"))]
const PEAK_CHAINS_F64: usize = 12 * 4;
#[cfg(not(target_feature = "avx"))]
const PEAK_CHAINS_F64: usize = 12 * 2;

/// How the peaks are derived (reported with them).
pub const PEAK_DERIVATION: &str = "measured on this CPU: the median over the repetitions of a loop of independent fused multiply-adds (F::mul_add, one vector register per chain, as many chains as the build's registers allow), 2 FLOP each; the fastest this build's vector width and clock reach on this core";

/// One repetition count of the peak loop: `rounds` times, every chain `a ← fma(a, m, c)`.
fn peak_loop<F: Float, const N: usize>(reps: usize) -> f64 {
    let m = F::from_f64(1.0 - 1e-9);
    let c = F::from_f64(1e-9);
    let mut acc = [F::ZERO; N];
    for (i, a) in acc.iter_mut().enumerate() {
        *a = F::from_f64(i as f64 * 1e-3);
    }
    let rounds = 100_000u64;
    let (per_second, _) = time_reps(reps, || {
        for _ in 0..rounds {
            for a in acc.iter_mut() {
                *a = a.mul_add(m, c);
            }
        }
        std::hint::black_box(&acc);
        rounds
    });
    per_second * 2.0 * N as f64 / 1e9
}

/// This CPU's fused multiply-add peak in each precision [GFLOP/s], measured (see
/// [`PEAK_DERIVATION`]).
pub struct Peak {
    /// f64 GFLOP/s.
    pub f64: f64,
    /// f32 GFLOP/s.
    pub f32: f64,
}

impl Peak {
    /// Measures both precisions, `reps` repetitions each.
    pub fn measure(reps: usize) -> Peak {
        Peak { f64: peak_loop::<f64, PEAK_CHAINS_F64>(reps), f32: peak_loop::<f32, { 2 * PEAK_CHAINS_F64 }>(reps) }
    }

    /// The peak of a precision.
    pub fn of(&self, precision: Precision) -> f64 {
        match precision {
            Precision::F64 => self.f64,
            Precision::F32 => self.f32,
        }
    }
}

/// Environment steps of the memory probe's training run (`--env-steps`): past the default
/// warm-up (1,000 steps), so that updates, evaluations and a checkpoint happen, and short.
const MEMORY_RUN_STEPS: u64 = 4000;

/// This thread's CPU time [s]: unlike wall time it does not count time other processes took
/// the core away, so it moves less on a loaded shared machine.
fn thread_cpu_seconds() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into the pointer we pass.
    unsafe {
        libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts);
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Median rate (items per wall second) and median rate per CPU second over `reps` runs of `f`.
fn time_reps(reps: usize, mut f: impl FnMut() -> u64) -> (f64, f64) {
    f(); // warm-up
    let mut wall = Vec::new();
    let mut cpu = Vec::new();
    for _ in 0..reps {
        let (t, c) = (Instant::now(), thread_cpu_seconds());
        let n = f();
        wall.push(n as f64 / t.elapsed().as_secs_f64());
        cpu.push(n as f64 / (thread_cpu_seconds() - c));
    }
    (crate::results::median(&wall), crate::results::median(&cpu))
}

/// GFLOP/s of the kernels alone in precision `F` on the learner's widest layer (64 → 64, batch
/// 128): its forward pass with ReLU, its input gradient through the ReLU below, and its weight
/// gradient, each 2·64·64·128 FLOP.
fn kernel_gflops<F: Float>(reps: usize) -> f64 {
    let (n, batch) = (64usize, 128usize);
    let mut rng = Stream::new(0, 98);
    let mut v = |len: usize| -> Vec<F> { (0..len).map(|_| F::from_f64(rng.uniform_in(-1.0, 1.0))).collect() };
    let (w, b, x, dy) = (v(n * n), v(n), v(n * batch), v(n * batch));
    let (mut y, mut dx, mut dw, mut db) = (v(n * batch), v(n * batch), v(n * n), v(n));
    let rounds = 200u64;
    let (per_second, _) = time_reps(reps, || {
        for _ in 0..rounds {
            dense_forward_relu(&w, &b, &x, &mut y, n, n, batch);
            dense_backward_input_relu(&w, &dy, &y, &mut dx, n, n, batch);
            dense_backward_params(GradInit::Overwrite, &x, &dx, &mut dw, &mut db, n, n, batch);
        }
        std::hint::black_box((&y, &dx, &dw, &db));
        rounds
    });
    per_second * 3.0 * 2.0 * (n * n * batch) as f64 / 1e9
}

/// One precision's learner figures.
struct LearnerRate {
    precision: Precision,
    updates_per_second: f64,
    updates_per_cpu_second: f64,
    gflops: f64,
}

impl LearnerRate {
    fn json(&self, peak: &Peak) -> serde_json::Value {
        let peak = peak.of(self.precision);
        serde_json::json!({
            "updates_per_second": self.updates_per_second,
            "updates_per_cpu_second": self.updates_per_cpu_second,
            "gflops": self.gflops,
            "peak_gflops": peak,
            "fraction_of_peak": self.gflops / peak,
        })
    }
}

/// Updates per second of a learner of precision `F` on a buffer of 10,000 random transitions.
fn learner_rate<F: Float>(ddpg: &DdpgConfig, reps: usize) -> LearnerRate {
    let mut learner = Learner::<F>::new(ddpg, 3, 0);
    let mut rng = Stream::new(0, 99);
    for _ in 0..10_000 {
        let o: Vec<f64> = (0..3).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        let n: Vec<f64> = (0..3).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        learner.replay.push(&o, rng.uniform_in(-1.0, 1.0), -rng.uniform(), &n, false);
    }
    let n_updates = 500u64;
    let (updates_per_second, updates_per_cpu_second) = time_reps(reps, || {
        for _ in 0..n_updates {
            learner.update(1e-4, 1e-4, 0).expect("finite on random data");
        }
        n_updates
    });
    let gflops = updates_per_second * flops_per_update(ddpg, 3, 128) / 1e9;
    LearnerRate { precision: F::PRECISION, updates_per_second, updates_per_cpu_second, gflops }
}

/// Peak resident set size [KiB] of `pireward train` at the default ACC configuration in
/// `precision`, [`MEMORY_RUN_STEPS`] environment steps, as a child process: its `ru_maxrss`
/// from `wait4`, so that only that child counts.
fn train_peak_rss_kib(precision: Precision) -> Result<u64> {
    let exe = std::env::current_exe().context("cannot find the pireward executable")?;
    let dir = std::env::temp_dir().join(format!("pireward-bench-rss-{}-{}", std::process::id(), precision.name()));
    let _ = std::fs::remove_dir_all(&dir);
    let child = std::process::Command::new(exe)
        .args(["train", "--env", "acc", "--reward", "qua", "--seed", "0"])
        .args(["--env-steps", &MEMORY_RUN_STEPS.to_string()])
        .args(["--set", &format!("ddpg.precision=\"{}\"", precision.name())])
        .arg("--out")
        .arg(&dir)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .context("cannot start the memory probe's `pireward train`")?;
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value; wait4 fills it for our own child.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: waits for the child we just spawned (not reaped elsewhere), writing into locals.
    let r = unsafe { libc::wait4(child.id() as libc::pid_t, &mut status, 0, &mut usage) };
    let _ = std::fs::remove_dir_all(&dir);
    if r < 0 {
        bail!("wait4 on the memory probe: {}", std::io::Error::last_os_error());
    }
    if !libc::WIFEXITED(status) || libc::WEXITSTATUS(status) != 0 {
        bail!("the memory probe's `pireward train` ({}) failed (wait status {status})", precision.name());
    }
    Ok(usage.ru_maxrss as u64)
}

pub fn run(json: bool, reps: usize) -> Result<()> {
    let reps = reps.max(1);
    let cfg = crate::config::load(EnvKind::Acc, &crate::config::Source::Default(EnvKind::Acc), &[])?;
    let mut ddpg = cfg.ddpg.clone();
    ddpg.batch_size = 128;
    ddpg.hidden = vec![64, 64];
    let rates = [learner_rate::<f64>(&ddpg, reps), learner_rate::<f32>(&ddpg, reps)];
    let f64_rate = &rates[0];
    let (updates_per_second, updates_per_cpu_second, gflops) =
        (f64_rate.updates_per_second, f64_rate.updates_per_cpu_second, f64_rate.gflops);
    let flops = flops_per_update(&ddpg, 3, 128);

    let env_rate = |kind: EnvKind| -> Result<f64> {
        let cfg = crate::config::load(kind, &crate::config::Source::Default(kind), &[])?;
        let env = Env::from_config(&cfg)?;
        let u = 0.3 * env.u_max;
        let steps = 200_000u64;
        Ok(time_reps(reps, || {
            let mut s = env.initial_state;
            for i in 0..steps {
                s = env.step(&s, if i % 2 == 0 { u } else { -u });
                if i % 1000 == 999 {
                    s = env.initial_state;
                }
            }
            std::hint::black_box(s);
            steps
        })
        .0)
    };
    let acc_steps = env_rate(EnvKind::Acc)?;
    let lane_steps = env_rate(EnvKind::Lane)?;

    let kernel_f64 = kernel_gflops::<f64>(reps);
    let kernel_f32 = kernel_gflops::<f32>(reps);
    let peak = Peak::measure(reps);

    let actor = Mlp::<f64>::new(vec![3, 64, 64, 1], OutputActivation::Tanh, &mut Stream::new(0, 1));
    let calls = 20_000u64;
    let (forward_per_second, _) = time_reps(reps, || {
        let mut acc = 0.0;
        for i in 0..calls {
            acc += actor.forward_one(&[i as f64 * 1e-4, 0.5, -0.2]);
        }
        std::hint::black_box(acc);
        calls
    });
    let rss: Vec<u64> = Precision::ALL.iter().map(|&p| train_peak_rss_kib(p)).collect::<Result<_>>()?;
    let replay_bytes = |p: Precision| {
        let size = match p {
            Precision::F64 => 8,
            Precision::F32 => 4,
        };
        // obs, next obs, action, reward, terminal per transition; at most one per budget step.
        cfg.train.env_steps.min(cfg.ddpg.replay_capacity as u64) * (2 * 3 + 3) * size
    };

    if json {
        let v = serde_json::json!({
            // The f64 learner's figures under their earlier names, then both precisions.
            "updates_per_second": updates_per_second,
            "updates_per_cpu_second": updates_per_cpu_second,
            "flops_per_update": flops,
            "gflops": gflops,
            "peak_gflops_f64": peak.f64,
            "peak_gflops_f32": peak.f32,
            "peak_derivation": PEAK_DERIVATION,
            "fraction_of_peak": gflops / peak.f64,
            "f64": rates[0].json(&peak),
            "f32": rates[1].json(&peak),
            "f32_over_f64": rates[1].updates_per_second / rates[0].updates_per_second,
            "default_train_peak_rss_kib": {
                "f64": rss[0],
                "f32": rss[1],
                "env_steps": MEMORY_RUN_STEPS,
                "note": "pireward train --env acc at the default config for env_steps steps (ru_maxrss of the child); a full default run's replay adds at most replay_bytes_full_budget minus what this run stored",
                "replay_bytes_full_budget": { "f64": replay_bytes(Precision::F64), "f32": replay_bytes(Precision::F32) },
            },
            "kernel_gflops_f64": kernel_f64,
            "kernel_gflops_f32": kernel_f32,
            "env_steps_per_second_acc": acc_steps,
            "env_steps_per_second_lane": lane_steps,
            "policy_forward_per_second": forward_per_second,
            "policy_forward_microseconds": 1e6 / forward_per_second,
            "reps": reps,
            "batch_size": 128,
            "hidden": [64, 64],
        });
        println!("{v}");
    } else {
        println!("pireward bench (median of {reps} repetitions, one thread)");
        println!("  learner (ACC, batch 128, hidden [64, 64]), FLOP per update {flops:.3e}:");
        for r in &rates {
            let peak = peak.of(r.precision);
            println!(
                "    {}: {:.0} updates per wall second, {:.0} per CPU second; {:.2} GFLOP/s, {:.0} % of the measured {} peak ({peak:.1} GFLOP/s)",
                r.precision.name(),
                r.updates_per_second,
                r.updates_per_cpu_second,
                r.gflops,
                100.0 * r.gflops / peak,
                r.precision.name()
            );
        }
        println!("    (peak: {PEAK_DERIVATION})");
        println!(
            "  kernels alone (64 -> 64, batch 128: forward, input and weight gradients): {kernel_f64:.1} GFLOP/s f64, {kernel_f32:.1} GFLOP/s f32"
        );
        println!("  env steps/s: ACC {acc_steps:.3e}, lane change {lane_steps:.3e}");
        println!("  policy forward (1 observation): {:.2} us", 1e6 / forward_per_second);
        println!(
            "  peak resident memory of `pireward train --env acc` (default config, {MEMORY_RUN_STEPS} steps): f64 {:.1} MiB, f32 {:.1} MiB (a full budget's replay: {:.1} / {:.1} MiB)",
            rss[0] as f64 / 1024.0,
            rss[1] as f64 / 1024.0,
            replay_bytes(Precision::F64) as f64 / (1 << 20) as f64,
            replay_bytes(Precision::F32) as f64 / (1 << 20) as f64
        );
    }
    Ok(())
}
