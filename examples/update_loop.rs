//! Profiling aid: `cargo build --release --example update_loop`, then
//! `perf record target/release/examples/update_loop [f64|f32] [UPDATES]` (`LEARNER=td3` for TD3). The same learner as
//! `pireward bench` (ACC sizes, batch 128, [64, 64], 10,000 random transitions); prints
//! updates per second and a digest of the parameters, so two builds can be compared bit for bit
//! (docs/performance.md).
#![allow(clippy::disallowed_methods)] // a timing tool: it reads the clock, the library never does
use pireward::config::DdpgConfig;
use pireward::ddpg::Learner;
use pireward::nn::Float;
use pireward::rng::Stream;

// The allocator `pireward` runs with (large buffers on cache lines), so that this measures it.
#[path = "../harness/src/line_aligned.rs"]
#[allow(unsafe_code, dead_code)]
mod line_aligned;
#[global_allocator]
static ALLOCATOR: line_aligned::LineAligned = line_aligned::LineAligned;

fn run<F: Float>(cfg: &DdpgConfig, updates: u64) {
    let mut learner = Learner::<F>::new(cfg, 3, 0);
    let mut rng = Stream::new(0, 99);
    for _ in 0..10_000 {
        let o: Vec<f64> = (0..3).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        let n: Vec<f64> = (0..3).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        learner.replay.push(&o, rng.uniform_in(-1.0, 1.0), -rng.uniform(), &n, false);
    }
    let t = std::time::Instant::now();
    for _ in 0..updates {
        learner.update(1e-4, 1e-4, 0).expect("finite");
    }
    let s = t.elapsed().as_secs_f64();
    let mut h: u64 = 0xcbf29ce484222325;
    for v in learner.param_vectors() {
        for x in v {
            h = (h ^ x.to_f64().to_bits()).wrapping_mul(0x100000001b3);
        }
    }
    println!("{:.0} updates/s  digest {h:016x}", updates as f64 / s);
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let prec = args.get(1).map(String::as_str).unwrap_or("f64");
    let updates: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(20_000);
    let text = include_str!("../configs/acc.toml");
    let v: toml::Value = toml::from_str(text).expect("configs/acc.toml parses");
    let mut cfg: DdpgConfig = v["ddpg"].clone().try_into().expect("configs/acc.toml [ddpg]");
    cfg.batch_size = 128;
    cfg.hidden = vec![64, 64];
    if std::env::var("LEARNER").as_deref() == Ok("td3") {
        cfg.learner = pireward::config::LearnerKind::Td3;
    }
    match prec {
        "f32" => run::<f32>(&cfg, updates),
        _ => run::<f64>(&cfg, updates),
    }
}
