//! `pireward verify`: the reproducibility gate. Every smoke case (`configs/smoke/*.toml` × the four
//! reward variants and the rival method IASA, docs/spec.md §12, × the learner's two precisions,
//! `ddpg.precision`) is trained three ways — in-process, with 2 worker processes, and stopped
//! halfway then resumed — and every way's digests are compared with each other and with the
//! committed snapshots (`snapshots/smoke-<env>-<reward>.snap` for f64, `smoke-<env>-<reward>-f32.snap`
//! for f32, embedded at build time). One table, exit code 1 on any mismatch. `--defaults` checks seed 0 of every case at the default configs
//! (`configs/*.toml`) in-process against `snapshots/default-<env>-<reward>.snap`, so that a changed
//! default shows up in review, not only a change of numerics (each case is a full training run).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{bail, Context, Result};
use pireward::config::Precision;
use pireward::{EnvKind, RewardKind};

use crate::cli::{self, Budget, VerifyArgs, Way};
use crate::config::Source;
use crate::rundir::{self, RunSpec, Summary};
use crate::scheduler::{self, Job, Outcome, Plan, TrainCommand};
use crate::train_cmd::{self, Progress, Stepping};

/// Which configurations a verification trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Suite {
    /// `configs/smoke/*.toml`, snapshots `smoke-*.snap`.
    Smoke,
    /// `configs/*.toml` (the built-in defaults), snapshots `default-*.snap`.
    Defaults,
}

/// The committed snapshot of a case, if any (the default configs have none in f32).
fn snapshot_text(suite: Suite, env: EnvKind, reward: RewardKind, precision: Precision) -> Option<&'static str> {
    macro_rules! snap {
        ($s:literal, $e:literal, $r:literal, $p:literal) => {
            include_str!(concat!("../../snapshots/", $s, "-", $e, "-", $r, $p, ".snap"))
        };
    }
    macro_rules! suite {
        ($s:literal, $p:literal) => {
            match (env, reward) {
                (EnvKind::Acc, RewardKind::Qua) => snap!($s, "acc", "qua", $p),
                (EnvKind::Acc, RewardKind::Abs) => snap!($s, "acc", "abs", $p),
                (EnvKind::Acc, RewardKind::Pi1) => snap!($s, "acc", "pi1", $p),
                (EnvKind::Acc, RewardKind::Pi2) => snap!($s, "acc", "pi2", $p),
                (EnvKind::Lane, RewardKind::Qua) => snap!($s, "lane", "qua", $p),
                (EnvKind::Lane, RewardKind::Abs) => snap!($s, "lane", "abs", $p),
                (EnvKind::Lane, RewardKind::Pi1) => snap!($s, "lane", "pi1", $p),
                (EnvKind::Lane, RewardKind::Pi2) => snap!($s, "lane", "pi2", $p),
                // The rival method has a smoke case (f64); the default suite pins the paper's four.
                (_, RewardKind::Iasa) => return None,
            }
        };
    }
    match (suite, env, reward, precision) {
        (Suite::Smoke, EnvKind::Acc, RewardKind::Iasa, Precision::F64) => Some(snap!("smoke", "acc", "iasa", "")),
        (Suite::Smoke, EnvKind::Lane, RewardKind::Iasa, Precision::F64) => Some(snap!("smoke", "lane", "iasa", "")),
        (_, _, RewardKind::Iasa, Precision::F32) => None,
        (Suite::Smoke, _, _, Precision::F64) => Some(suite!("smoke", "")),
        (Suite::Smoke, _, _, Precision::F32) => Some(suite!("smoke", "-f32")),
        (Suite::Defaults, _, _, Precision::F64) => Some(suite!("default", "")),
        (Suite::Defaults, _, _, Precision::F32) => None,
    }
}

/// A case's name: `<env>-<reward>`, with `-f32` for the f32 learner.
fn case_name(env: EnvKind, reward: RewardKind, precision: Precision) -> String {
    match precision {
        Precision::F64 => format!("{}-{}", env.name(), reward.name()),
        Precision::F32 => format!("{}-{}-f32", env.name(), reward.name()),
    }
}

/// `(params_digest, curve_digest)` from a snapshot's YAML body.
fn snapshot_digests(text: &str) -> Option<(String, String)> {
    let field = |name: &str| {
        text.lines().find_map(|l| l.strip_prefix(&format!("{name}: ")).map(|v| v.trim().trim_matches('"').to_string()))
    };
    Some((field("params_digest")?, field("curve_digest")?))
}

/// The suite's configuration of a model in `precision`, with the `--set` perturbations.
fn suite_config(suite: Suite, env: EnvKind, precision: Precision, sets: &[String]) -> Result<pireward::Config> {
    let source = match suite {
        Suite::Smoke => Source::Smoke(env),
        Suite::Defaults => Source::Default(env),
    };
    let mut sets = sets.to_vec();
    if precision != Precision::F64 {
        sets.insert(0, format!("ddpg.precision=\"{}\"", precision.name()));
    }
    cli::resolve(env, &source, &sets, Budget::default())
}

/// Train `spec` as a `pireward train --workers 2` child through the scheduler.
fn with_workers(spec: &RunSpec, name: &str, dir: &Path) -> Result<Summary> {
    let (env, reward) = (spec.cfg().env(), spec.kind());
    let cfg_file = dir.join(format!("{name}.toml"));
    std::fs::write(&cfg_file, crate::config::to_text(spec.cfg()))
        .with_context(|| format!("cannot write {}", cfg_file.display()))?;
    let cmd = TrainCommand {
        env,
        reward,
        seed: spec.seed(),
        dir: spec.dir().to_path_buf(),
        config: Some(cfg_file),
        sets: Vec::new(),
        env_steps: None,
        workers: Some(2),
    };
    let log = dir.join(format!("{name}-workers.log"));
    let mut plan = Plan::new()?;
    plan.jobs.push(Job::train(name.to_string(), spec, &cmd, log)?);
    let report = scheduler::execute(&plan, &mut scheduler::Local { jobs: 1, title: "verify".into() })?;
    match &report.outcomes[0] {
        Outcome::Done | Outcome::Skipped => rundir::read_summary(spec.dir()),
        Outcome::Failed(msg) => bail!("{msg}"),
        Outcome::Interrupted | Outcome::NotStarted => bail!("interrupted"),
    }
}

fn one_way(way: Way, name: &str, reward: RewardKind, cfg: &pireward::Config, dir: &Path) -> Result<Summary> {
    let out = dir.join(format!("{name}-{way:?}").to_lowercase());
    if out.exists() {
        std::fs::remove_dir_all(&out).with_context(|| format!("cannot clear {}", out.display()))?;
    }
    let spec = RunSpec::new(cfg.clone(), reward, 0, out);
    match way {
        Way::InProcess => train_cmd::run(&spec, false, Progress::Silent, Stepping::Workers(0)),
        // IASA's penalty fade is laid over the budget, so its half-budget run would be another
        // run: it is stopped at half the budget instead and resumed from its last periodic
        // checkpoint with the same configuration.
        Way::Resume if reward.is_iasa() && cfg.iasa.follows_budget() => {
            let per_round = (cfg.train.n_envs * cfg.train.steps_per_round) as u64;
            let stop_round = (cfg.train.env_steps / 2).div_ceil(per_round);
            match train_cmd::run(&spec, false, Progress::Silent, Stepping::InProcessStoppingAt(stop_round)) {
                Err(e) if format!("{e:#}").contains(train_cmd::STOPPED_ON_PURPOSE) => {}
                Err(e) => return Err(e),
                Ok(_) => bail!("the IASA run was to stop at round {stop_round} but finished"),
            }
            if !spec.checkpoint_path().exists() {
                bail!("the IASA run stopped at round {stop_round} without a checkpoint (train.checkpoint_every_steps)");
            }
            train_cmd::run(&spec, true, Progress::Silent, Stepping::Workers(0))
        }
        Way::Resume => {
            let mut first = cfg.clone();
            first.train.env_steps = (cfg.train.env_steps / 2).max(1);
            let half = RunSpec::new(first, reward, 0, spec.dir().to_path_buf());
            train_cmd::run(&half, false, Progress::Silent, Stepping::Workers(0))?;
            train_cmd::run(&spec, true, Progress::Silent, Stepping::Workers(0))
        }
        Way::Workers => with_workers(&spec, name, dir),
    }
}

fn short(d: &str) -> String {
    d.chars().take(12).collect()
}

pub fn run(a: &VerifyArgs) -> Result<()> {
    let suite = if a.defaults { Suite::Defaults } else { Suite::Smoke };
    let ways = match suite {
        Suite::Smoke => a.ways(),
        // Each default case is a full training run: once, in-process (the smoke cases already
        // check that workers and resume give the same bits).
        Suite::Defaults if a.ways.iter().all(|w| *w == Way::InProcess) => vec![Way::InProcess],
        Suite::Defaults => bail!(
            "--defaults: the default configs are checked in-process only (each case is a full training run); drop --way or pass --way in-process"
        ),
    };
    let dir = match &a.work_dir {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("pireward-verify-{}", std::process::id())),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut cases = Vec::new();
    let mut known = Vec::new();
    // The smoke suite covers the rival IASA too (f64); the defaults, the paper's four variants.
    let methods: &[RewardKind] = match suite {
        Suite::Smoke => &RewardKind::METHODS,
        Suite::Defaults => &RewardKind::ALL,
    };
    for precision in Precision::ALL {
        for env in [EnvKind::Acc, EnvKind::Lane] {
            for &reward in methods {
                if snapshot_text(suite, env, reward, precision).is_none() {
                    continue;
                }
                let name = case_name(env, reward, precision);
                if a.cases.is_empty() || a.cases.contains(&name) {
                    cases.push((name.clone(), env, reward, precision));
                }
                known.push(name);
            }
        }
    }
    if let Some(bad) = a.cases.iter().find(|c| !known.contains(c)) {
        bail!(
            "--case {bad}: no such case{} (cases are {})",
            if a.defaults { " with --defaults" } else { "" },
            known.join(", ")
        );
    }
    let mut table = String::new();
    write!(table, "{:<14} {:<27}", "case", "expected (snapshot)").ok();
    for w in &ways {
        write!(table, " {:<27}", w.label()).ok();
    }
    table.push_str(" verdict\n");
    let mut failures = 0;
    let mut details = String::new();
    for (name, env, reward, precision) in &cases {
        let cfg = suite_config(suite, *env, *precision, &a.set)?;
        let expected = snapshot_text(suite, *env, *reward, *precision).and_then(snapshot_digests);
        let cell = |p: &str, c: &str| format!("{}/{}", short(p), short(c));
        write!(
            table,
            "{:<14} {:<27}",
            name,
            expected.as_ref().map_or("(no snapshot)".to_string(), |(p, c)| cell(p, c))
        )
        .ok();
        let mut ok = expected.is_some();
        let mut seen: Vec<(String, String)> = Vec::new();
        for &w in &ways {
            match one_way(w, name, *reward, &cfg, &dir) {
                Ok(s) => {
                    write!(table, " {:<27}", cell(&s.params_digest, &s.curve_digest)).ok();
                    seen.push((s.params_digest, s.curve_digest));
                }
                Err(e) => {
                    write!(table, " {:<27}", "ERROR").ok();
                    writeln!(details, "{name} {}: {e:#}", w.label()).ok();
                    ok = false;
                }
            }
        }
        if let Some(exp) = &expected {
            for (i, d) in seen.iter().enumerate() {
                if d != exp {
                    ok = false;
                    writeln!(
                        details,
                        "{name} {}: params_digest {} curve_digest {}\n{:>w$}  expected {} / {}",
                        ways[i].label(),
                        d.0,
                        d.1,
                        "",
                        exp.0,
                        exp.1,
                        w = name.len()
                    )
                    .ok();
                }
            }
        }
        table.push_str(if ok { " ok\n" } else { " MISMATCH\n" });
        if !ok {
            failures += 1;
        }
    }
    println!("pireward verify: params_digest/curve_digest (first 12 hex digits) per way\n");
    print!("{table}");
    if !details.is_empty() {
        println!("\n{details}");
    }
    if a.work_dir.is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    if failures > 0 {
        bail!(
            "{failures} of {} case(s) do not match; a digest that changed without an intended change of numerics is a broken determinism contract (docs/spec.md §9), not a snapshot to re-accept",
            cases.len()
        );
    }
    println!("\nall {} case(s) match the committed snapshots", cases.len());
    Ok(())
}
