//! The snapshot suite: for each model × reward variant, a short training run from the committed
//! smoke configuration (`configs/smoke/*.toml`), pinned in `snapshots/` as its learning curve and
//! final metrics rounded to 6 decimal places by insta's `rounded_redaction` (for a reviewer)
//! beside its exact `params_digest` and `curve_digest` (so nothing drifts unseen); plus the
//! optimal-baseline rows.
//!
//! A changed snapshot is either an intended change of numerics (name it in the commit message and
//! accept it with `cargo insta review`) or a bug (a broken determinism contract): never accept
//! one you cannot explain. `pireward verify` checks the same digests in-process, across worker
//! processes and across resume.
//!
//! The `smoke-*-f32` snapshots are the same cases with the f32 learner (`ddpg.precision =
//! "f32"`, docs/spec.md §9.1).
//!
//! The `default-*` snapshots pin seed 0 of every case at the default configurations
//! (`configs/*.toml`), so that a changed default shows up in review, not only a change of
//! numerics. Each is a full training run (tens of seconds), so `cargo test` does not check them:
//! their tests are `#[ignore]`d, `pireward verify --defaults` checks their digests (in CI), and
//! `INSTA_UPDATE=always cargo test --test tests snapshots::default -- --ignored --test-threads=1`
//! re-mints them.

use pireward::config::Precision;
use pireward::nn::Float;
use pireward::train::{evaluate, Trainer};
use pireward::{Config, Env, EnvKind, RewardKind};
use serde::Serialize;

/// The smoke configuration of a model.
pub fn smoke_config(env: EnvKind) -> Config {
    let text = match env {
        EnvKind::Acc => include_str!("../configs/smoke/acc.toml"),
        EnvKind::Lane => include_str!("../configs/smoke/lane.toml"),
    };
    let cfg: Config = toml::from_str(text).expect("the smoke config parses");
    cfg.validate().expect("the smoke config is valid");
    cfg
}

/// Decimal places the snapshots show (the digests pin every bit).
const DECIMALS: usize = 6;

#[derive(Serialize)]
struct PointSnap {
    episode: u64,
    env_steps: u64,
    steady_state_error: f64,
    episodic_reward: f64,
    training_return: f64,
    rate_peak: f64,
}

#[derive(Serialize)]
struct RunSnap {
    env: &'static str,
    reward: &'static str,
    seed: u64,
    episodes: u64,
    env_steps: u64,
    updates: u64,
    final_steady_state_error: f64,
    final_steady_state_error_tail: f64,
    final_episodic_reward: f64,
    final_training_return: f64,
    final_rate_peak: f64,
    curve: Vec<PointSnap>,
    params_digest: String,
    curve_digest: String,
}

/// Which configurations a snapshot trains.
#[derive(Clone, Copy)]
enum Suite {
    Smoke,
    Defaults,
}

impl Suite {
    fn config(self, env: EnvKind) -> Config {
        match self {
            Suite::Smoke => smoke_config(env),
            Suite::Defaults => crate::common::config(env),
        }
    }

    /// The snapshot file's prefix (`pireward verify` embeds the same names).
    fn prefix(self) -> &'static str {
        match self {
            Suite::Smoke => "smoke",
            Suite::Defaults => "default",
        }
    }
}

fn train<F: Float>(suite: Suite, env_kind: EnvKind, kind: RewardKind, seed: u64) -> (Trainer<F>, Config, Env) {
    let mut cfg = suite.config(env_kind);
    cfg.ddpg.precision = F::PRECISION;
    let env = Env::from_config(&cfg).expect("valid env");
    let mut trainer = Trainer::<F>::new(&cfg, &env, kind, seed);
    let mut stepper = trainer.local_stepper(&cfg, &env);
    while !trainer.is_done(&cfg) {
        trainer.run_round(&cfg, &env, &mut stepper).expect("a round runs");
    }
    (trainer, cfg, env)
}

fn settings() -> insta::Settings {
    let mut s = insta::Settings::clone_current();
    s.set_snapshot_path("../snapshots");
    s.set_prepend_module_to_snapshot(false);
    s.set_sort_maps(true);
    s
}

#[track_caller]
fn check(env_kind: EnvKind, kind: RewardKind) {
    check_suite(Suite::Smoke, env_kind, kind);
}

#[track_caller]
fn check_f32(env_kind: EnvKind, kind: RewardKind) {
    check_as::<f32>(Suite::Smoke, env_kind, kind);
}

#[track_caller]
fn check_suite(suite: Suite, env_kind: EnvKind, kind: RewardKind) {
    check_as::<f64>(suite, env_kind, kind);
}

#[track_caller]
fn check_as<F: Float>(suite: Suite, env_kind: EnvKind, kind: RewardKind) {
    let seed = 0;
    let (trainer, cfg, env) = train::<F>(suite, env_kind, kind, seed);
    let (_, m) = evaluate(&cfg, &env, kind, &trainer.learner.actor);
    let snap = RunSnap {
        env: env_kind.name(),
        reward: kind.name(),
        seed,
        episodes: trainer.episodes_done,
        env_steps: trainer.env_steps,
        updates: trainer.learner.updates,
        final_steady_state_error: m.steady_state_error,
        final_steady_state_error_tail: m.steady_state_error_tail,
        final_episodic_reward: m.episodic_reward,
        final_training_return: m.training_return,
        final_rate_peak: m.rate_peak,
        curve: trainer
            .curve
            .iter()
            .map(|p| PointSnap {
                episode: p.episode,
                env_steps: p.env_steps,
                steady_state_error: p.metrics.steady_state_error,
                episodic_reward: p.metrics.episodic_reward,
                training_return: p.metrics.training_return,
                rate_peak: p.metrics.rate_peak,
            })
            .collect(),
        params_digest: trainer.params_digest(),
        curve_digest: trainer.curve_digest(),
    };
    assert!(snap.updates > 0, "the run must reach the learning phase");
    assert!(snap.env_steps >= cfg.train.env_steps, "the run must use its step budget");
    settings().bind(|| {
        let precision = match F::PRECISION {
            Precision::F64 => "",
            Precision::F32 => "-f32",
        };
        let name = format!("{}-{}-{}{precision}", suite.prefix(), env_kind.name(), kind.name());
        insta::assert_yaml_snapshot!(name, snap, {
            ".*" => insta::rounded_redaction(DECIMALS),
            ".curve[].*" => insta::rounded_redaction(DECIMALS),
        })
    });
}

#[test]
fn smoke_acc_qua() {
    check(EnvKind::Acc, RewardKind::Qua);
}
#[test]
fn smoke_acc_abs() {
    check(EnvKind::Acc, RewardKind::Abs);
}
#[test]
fn smoke_acc_pi1() {
    check(EnvKind::Acc, RewardKind::Pi1);
}
#[test]
fn smoke_acc_pi2() {
    check(EnvKind::Acc, RewardKind::Pi2);
}
#[test]
fn smoke_lane_qua() {
    check(EnvKind::Lane, RewardKind::Qua);
}
#[test]
fn smoke_lane_abs() {
    check(EnvKind::Lane, RewardKind::Abs);
}
#[test]
fn smoke_lane_pi1() {
    check(EnvKind::Lane, RewardKind::Pi1);
}
#[test]
fn smoke_lane_pi2() {
    check(EnvKind::Lane, RewardKind::Pi2);
}
// The rival method IASA (docs/spec.md §12) on the smoke configs, with its documented defaults.
#[test]
fn smoke_acc_iasa() {
    check(EnvKind::Acc, RewardKind::Iasa);
}
#[test]
fn smoke_lane_iasa() {
    check(EnvKind::Lane, RewardKind::Iasa);
}

// The same cases with the f32 learner.
#[test]
fn smoke_acc_qua_f32() {
    check_f32(EnvKind::Acc, RewardKind::Qua);
}
#[test]
fn smoke_acc_abs_f32() {
    check_f32(EnvKind::Acc, RewardKind::Abs);
}
#[test]
fn smoke_acc_pi1_f32() {
    check_f32(EnvKind::Acc, RewardKind::Pi1);
}
#[test]
fn smoke_acc_pi2_f32() {
    check_f32(EnvKind::Acc, RewardKind::Pi2);
}
#[test]
fn smoke_lane_qua_f32() {
    check_f32(EnvKind::Lane, RewardKind::Qua);
}
#[test]
fn smoke_lane_abs_f32() {
    check_f32(EnvKind::Lane, RewardKind::Abs);
}
#[test]
fn smoke_lane_pi1_f32() {
    check_f32(EnvKind::Lane, RewardKind::Pi1);
}
#[test]
fn smoke_lane_pi2_f32() {
    check_f32(EnvKind::Lane, RewardKind::Pi2);
}

// Seed 0 at the default configurations: full training runs, not checked by `cargo test` (see the
// module's doc); `pireward verify --defaults` checks the same digests.
#[test]
#[ignore = "a full training run; checked by `pireward verify --defaults`"]
fn default_acc_qua() {
    check_suite(Suite::Defaults, EnvKind::Acc, RewardKind::Qua);
}
#[test]
#[ignore = "a full training run; checked by `pireward verify --defaults`"]
fn default_acc_abs() {
    check_suite(Suite::Defaults, EnvKind::Acc, RewardKind::Abs);
}
#[test]
#[ignore = "a full training run; checked by `pireward verify --defaults`"]
fn default_acc_pi1() {
    check_suite(Suite::Defaults, EnvKind::Acc, RewardKind::Pi1);
}
#[test]
#[ignore = "a full training run; checked by `pireward verify --defaults`"]
fn default_acc_pi2() {
    check_suite(Suite::Defaults, EnvKind::Acc, RewardKind::Pi2);
}
#[test]
#[ignore = "a full training run; checked by `pireward verify --defaults`"]
fn default_lane_qua() {
    check_suite(Suite::Defaults, EnvKind::Lane, RewardKind::Qua);
}
#[test]
#[ignore = "a full training run; checked by `pireward verify --defaults`"]
fn default_lane_abs() {
    check_suite(Suite::Defaults, EnvKind::Lane, RewardKind::Abs);
}
#[test]
#[ignore = "a full training run; checked by `pireward verify --defaults`"]
fn default_lane_pi1() {
    check_suite(Suite::Defaults, EnvKind::Lane, RewardKind::Pi1);
}
#[test]
#[ignore = "a full training run; checked by `pireward verify --defaults`"]
fn default_lane_pi2() {
    check_suite(Suite::Defaults, EnvKind::Lane, RewardKind::Pi2);
}

#[derive(Serialize)]
struct OptimalRow {
    env: &'static str,
    reward: &'static str,
    episodic_reward: f64,
    steady_state_error_below_1e_4: bool,
    rate_peak: f64,
}

/// The optimal baseline's docs/spec.md §6 rows, IPO-pi1 and IPO-pi2 after them (rounded: the solver's last digits are not the contract;
/// `tests/optimal.rs` checks the tolerances).
#[test]
fn optimal_baseline_rows() {
    let mut rows = Vec::new();
    // The paper's IPO rows first, then the optimum under each PI objective (issue 13), appended
    // so the first four rows stay as they were pinned.
    let problems = [[RewardKind::Qua, RewardKind::Abs], [RewardKind::Pi1, RewardKind::Pi2]];
    for kinds in problems {
        for (env_kind, kind) in [EnvKind::Acc, EnvKind::Lane].into_iter().flat_map(|e| kinds.map(|k| (e, k))) {
            let cfg = crate::common::config(env_kind);
            let sol = pireward::optimal::solve(&cfg, kind).expect("the baseline solves");
            rows.push(OptimalRow {
                env: env_kind.name(),
                reward: kind.name(),
                episodic_reward: sol.metrics.episodic_reward,
                steady_state_error_below_1e_4: sol.metrics.steady_state_error < 1e-4,
                rate_peak: sol.metrics.rate_peak,
            });
        }
    }
    settings().bind(|| {
        insta::assert_yaml_snapshot!("optimal-baseline", rows, {
            "[].episodic_reward" => insta::rounded_redaction(4),
            "[].rate_peak" => insta::rounded_redaction(3),
        })
    });
}
