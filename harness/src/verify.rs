//! `pireward verify`: the reproducibility gate. Every smoke case (`configs/smoke/*.toml` × the four
//! reward variants) is trained three ways — in-process, with 2 worker processes, and stopped
//! halfway then resumed — and every way's digests are compared with each other and with the
//! committed snapshots (`snapshots/smoke-<env>-<reward>.snap`, embedded at build time). One table,
//! exit code 1 on any mismatch.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{anyhow, bail, Context, Result};
use pireward::{EnvKind, RewardKind};

use crate::train_cmd::{self, Progress, RunSpec, Summary};

pub const SMOKE_ACC: &str = include_str!("../../configs/smoke/acc.toml");
pub const SMOKE_LANE: &str = include_str!("../../configs/smoke/lane.toml");

/// The committed snapshot of a case, if any.
fn snapshot_text(env: EnvKind, reward: RewardKind) -> Option<&'static str> {
    macro_rules! snap {
        ($e:literal, $r:literal) => {
            include_str!(concat!("../../snapshots/smoke-", $e, "-", $r, ".snap"))
        };
    }
    Some(match (env, reward) {
        (EnvKind::Acc, RewardKind::Qua) => snap!("acc", "qua"),
        (EnvKind::Acc, RewardKind::Abs) => snap!("acc", "abs"),
        (EnvKind::Acc, RewardKind::Pi1) => snap!("acc", "pi1"),
        (EnvKind::Acc, RewardKind::Pi2) => snap!("acc", "pi2"),
        (EnvKind::Lane, RewardKind::Qua) => snap!("lane", "qua"),
        (EnvKind::Lane, RewardKind::Abs) => snap!("lane", "abs"),
        (EnvKind::Lane, RewardKind::Pi1) => snap!("lane", "pi1"),
        (EnvKind::Lane, RewardKind::Pi2) => snap!("lane", "pi2"),
    })
}

/// `(params_digest, curve_digest)` from a snapshot's YAML body.
fn snapshot_digests(text: &str) -> Option<(String, String)> {
    let field = |name: &str| {
        text.lines().find_map(|l| l.strip_prefix(&format!("{name}: ")).map(|v| v.trim().trim_matches('"').to_string()))
    };
    Some((field("params_digest")?, field("curve_digest")?))
}

/// Which ways to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Way {
    /// In-process stepping.
    InProcess,
    /// Two worker processes over shared memory.
    Workers,
    /// Half the episodes, stop, then `--resume` to the full budget.
    Resume,
}

impl Way {
    fn label(self) -> &'static str {
        match self {
            Way::InProcess => "in-process",
            Way::Workers => "2 workers",
            Way::Resume => "resumed",
        }
    }
}

pub struct VerifyArgs {
    /// `env-reward` names to run (empty: all eight).
    pub cases: Vec<String>,
    pub ways: Vec<Way>,
    /// Overrides applied to the smoke configs (to show that a perturbation is caught).
    pub sets: Vec<String>,
    pub work_dir: Option<PathBuf>,
}

fn smoke_config(env: EnvKind, sets: &[String]) -> Result<pireward::Config> {
    let (text, name) = match env {
        EnvKind::Acc => (SMOKE_ACC, "(built-in configs/smoke/acc.toml)"),
        EnvKind::Lane => (SMOKE_LANE, "(built-in configs/smoke/lane.toml)"),
    };
    let mut value: toml::Value = text.parse().map_err(|e| anyhow!("{name}: {e}"))?;
    for s in sets {
        crate::config::apply_override(&mut value, s).with_context(|| format!("{name}: override `{s}`"))?;
    }
    crate::config::parse(&toml::to_string(&value).expect("a TOML value serialises"), name)
}

fn run_child_train(config_file: &Path, env: EnvKind, reward: RewardKind, out: &Path, extra: &[&str]) -> Result<()> {
    let exe = std::env::current_exe().context("cannot locate the pireward binary")?;
    let output = Command::new(exe)
        .args(["train", "--env", env.name(), "--reward", reward.name(), "--seed", "0", "--config"])
        .arg(config_file)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .context("cannot start pireward train")?;
    if !output.status.success() {
        bail!("{}", String::from_utf8_lossy(&output.stderr).trim());
    }
    Ok(())
}

fn one_way(way: Way, env: EnvKind, reward: RewardKind, cfg: &pireward::Config, dir: &Path) -> Result<Summary> {
    let out = dir.join(format!("{}-{}-{:?}", env.name(), reward.name(), way).to_lowercase());
    if out.exists() {
        std::fs::remove_dir_all(&out)?;
    }
    match way {
        Way::InProcess => {
            let spec = RunSpec { cfg: cfg.clone(), kind: reward, seed: 0, out: out.clone() };
            train_cmd::run(&spec, false, Progress::Silent, &mut train_cmd::local_stepper)
        }
        Way::Resume => {
            let half = (cfg.train.episodes / 2).max(1);
            let mut first = cfg.clone();
            first.train.episodes = half;
            let spec = RunSpec { cfg: first, kind: reward, seed: 0, out: out.clone() };
            train_cmd::run(&spec, false, Progress::Silent, &mut train_cmd::local_stepper)?;
            let spec = RunSpec { cfg: cfg.clone(), kind: reward, seed: 0, out: out.clone() };
            train_cmd::run(&spec, true, Progress::Silent, &mut train_cmd::local_stepper)
        }
        Way::Workers => {
            let cfg_file = dir.join(format!("{}-{}.toml", env.name(), reward.name()));
            std::fs::write(&cfg_file, crate::config::to_text(cfg))?;
            run_child_train(&cfg_file, env, reward, &out, &["--workers", "2"])?;
            crate::jobs::read_summary(&out)
        }
    }
}

fn short(d: &str) -> String {
    d.chars().take(12).collect()
}

pub fn run(a: VerifyArgs) -> Result<()> {
    let dir = match &a.work_dir {
        Some(d) => d.clone(),
        None => std::env::temp_dir().join(format!("pireward-verify-{}", std::process::id())),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut cases = Vec::new();
    for env in [EnvKind::Acc, EnvKind::Lane] {
        for reward in RewardKind::ALL {
            let name = format!("{}-{}", env.name(), reward.name());
            if a.cases.is_empty() || a.cases.contains(&name) {
                cases.push((name, env, reward));
            }
        }
    }
    if cases.is_empty() {
        bail!("--case: no such case (cases are acc-qua, acc-abs, acc-pi1, acc-pi2, lane-qua, lane-abs, lane-pi1, lane-pi2)");
    }
    let mut table = String::new();
    write!(table, "{:<10} {:<27}", "case", "expected (snapshot)").ok();
    for w in &a.ways {
        write!(table, " {:<27}", w.label()).ok();
    }
    table.push_str(" verdict\n");
    let mut failures = 0;
    let mut details = String::new();
    for (name, env, reward) in &cases {
        let cfg = smoke_config(*env, &a.sets)?;
        let expected = snapshot_text(*env, *reward).and_then(snapshot_digests);
        let cell = |p: &str, c: &str| format!("{}/{}", short(p), short(c));
        write!(
            table,
            "{:<10} {:<27}",
            name,
            expected.as_ref().map_or("(no snapshot)".to_string(), |(p, c)| cell(p, c))
        )
        .ok();
        let mut ok = expected.is_some();
        let mut seen: Vec<(String, String)> = Vec::new();
        for &w in &a.ways {
            match one_way(w, *env, *reward, &cfg, &dir) {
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
                        a.ways[i].label(),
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
            "{failures} of {} case(s) do not match; a digest that changed without an intended change of numerics is a broken determinism contract (SPEC §9), not a snapshot to re-accept",
            cases.len()
        );
    }
    println!("\nall {} case(s) match the committed snapshots", cases.len());
    Ok(())
}
