//! The commands that score one fixed trajectory: `optimal` (the optimal-control baseline of SPEC
//! section 6) and `simulate` (replay an action sequence from a file).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, Context, Result};
use clap::{Args, ValueEnum};
use pireward::{optimal, rollout_actions, Config, Env, Metrics, Reward, RewardKind, Trajectory};
use serde_json::{json, Map, Value};

use crate::{config, output, EnvArg};

/// A reward variant on the command line.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum RewardArg {
    /// Quadratic cost C_qua.
    Qua,
    /// Absolute-value cost C_abs.
    Abs,
    /// C_qua plus the thresholded integral term.
    Pi1,
    /// C_qua plus the sigmoid-weighted integral term.
    Pi2,
}

impl From<RewardArg> for RewardKind {
    fn from(r: RewardArg) -> Self {
        match r {
            RewardArg::Qua => RewardKind::Qua,
            RewardArg::Abs => RewardKind::Abs,
            RewardArg::Pi1 => RewardKind::Pi1,
            RewardArg::Pi2 => RewardKind::Pi2,
        }
    }
}

/// A base cost on the command line (the optimal baseline exists for these only).
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum BaseRewardArg {
    /// Quadratic cost C_qua (a QP on ACC).
    Qua,
    /// Absolute-value cost C_abs (an LP on ACC).
    Abs,
}

impl From<BaseRewardArg> for RewardKind {
    fn from(r: BaseRewardArg) -> Self {
        match r {
            BaseRewardArg::Qua => RewardKind::Qua,
            BaseRewardArg::Abs => RewardKind::Abs,
        }
    }
}

/// Flags of `pireward optimal`.
#[derive(Args, Debug)]
pub struct OptimalArgs {
    /// Which model.
    #[arg(long, value_enum)]
    pub env: EnvArg,
    /// Which base cost to minimise (the PI variants have no baseline of their own).
    #[arg(long, value_enum)]
    pub reward: BaseRewardArg,
    /// Configuration file (TOML, the format `pireward config` prints); default: the built-in one.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Print one JSON object instead of a table row.
    #[arg(long)]
    pub json: bool,
    /// Also write DIR/trajectory.csv (per-step states, action, rate, base cost), DIR/actions.csv
    /// (the optimal actions, replayable by `simulate --actions`), DIR/metrics.json and
    /// DIR/config.toml (the resolved configuration).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// Flags of `pireward simulate`.
#[derive(Args, Debug)]
pub struct SimulateArgs {
    /// Which model.
    #[arg(long, value_enum)]
    pub env: EnvArg,
    /// Which reward variant scores the episode (training_return); episodic_reward is always the
    /// variant's base cost (C_abs for abs, else C_qua).
    #[arg(long, value_enum)]
    pub reward: RewardArg,
    /// Configuration file (TOML, the format `pireward config` prints); default: the built-in one.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The action sequence: a text file with exactly T lines (the config's model.horizon), each
    /// one finite number in physical units (ACC: desired acceleration in m/s²; lane change:
    /// steering angle in radians) within [model.u_min, model.u_max]. No header, no comments, no
    /// blank lines except at the end of the file. `optimal --out DIR` writes such a file.
    #[arg(long, value_name = "FILE.csv")]
    pub actions: PathBuf,
    /// Print one JSON object instead of a table row.
    #[arg(long)]
    pub json: bool,
    /// Also write DIR/trajectory.csv (per-step states, action, rate, base cost), DIR/metrics.json
    /// and DIR/config.toml (the resolved configuration).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// One result line: names and values in print order.
struct Row(Vec<(&'static str, Value)>);

impl Row {
    fn new(env: &Env, kind: RewardKind, m: &Metrics) -> Row {
        Row(vec![
            ("env", json!(env.kind().name())),
            ("reward", json!(kind.name())),
            ("episodic_reward", json!(m.episodic_reward)),
            ("training_return", json!(m.training_return)),
            ("steady_state_error", json!(m.steady_state_error)),
            ("steady_state_error_tail", json!(m.steady_state_error_tail)),
            ("rate_peak", json!(m.rate_peak)),
            ("rate_rms", json!(m.rate_rms)),
        ])
    }

    fn to_json(&self) -> Value {
        Value::Object(self.0.iter().map(|(k, v)| (k.to_string(), v.clone())).collect::<Map<_, _>>())
    }

    /// A header line and one aligned row.
    fn to_table(&self) -> String {
        let cells: Vec<String> = self
            .0
            .iter()
            .map(|(_, v)| match v {
                Value::Number(n) if n.is_f64() => {
                    let x = n.as_f64().unwrap_or(f64::NAN);
                    if x != 0.0 && (x.abs() < 1e-3 || x.abs() >= 1e5) {
                        format!("{x:.3e}")
                    } else {
                        format!("{x:.6}")
                    }
                }
                Value::String(s) => s.clone(),
                other => other.to_string(),
            })
            .collect();
        let widths: Vec<usize> = self.0.iter().zip(&cells).map(|((k, _), c)| k.len().max(c.len())).collect();
        let line = |items: Vec<&str>| {
            items.iter().zip(&widths).map(|(s, w)| format!("{s:>w$}")).collect::<Vec<_>>().join("  ")
        };
        format!(
            "{}\n{}",
            line(self.0.iter().map(|(k, _)| *k).collect()),
            line(cells.iter().map(String::as_str).collect())
        )
    }

    fn print(&self, as_json: bool) {
        if as_json {
            println!("{}", self.to_json());
        } else {
            println!("{}", self.to_table());
        }
    }
}

fn create_out_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create output directory {}", dir.display()))
}

fn write_outputs(dir: &Path, cfg: &Config, env: &Env, traj: &Trajectory, row: &Row) -> Result<()> {
    create_out_dir(dir)?;
    let cfg_path = dir.join("config.toml");
    std::fs::write(&cfg_path, config::to_text(cfg)).with_context(|| format!("cannot write {}", cfg_path.display()))?;
    output::write_trajectory_csv(&dir.join("trajectory.csv"), env, traj)?;
    output::write_json(&dir.join("metrics.json"), &row.to_json())
}

/// `pireward optimal`: solve the baseline and print its metrics.
pub fn optimal(args: OptimalArgs) -> Result<()> {
    let cfg = config::load(args.env.into(), args.config.as_deref(), &[])?;
    let kind: RewardKind = args.reward.into();
    let env = Env::from_config(&cfg)?;
    let start = Instant::now();
    let sol = optimal::solve(&cfg, kind)
        .with_context(|| format!("optimal baseline for {} {}", env.kind().name(), kind.name()))?;
    let seconds = start.elapsed().as_secs_f64();
    let mut row = Row::new(&env, kind, &sol.metrics);
    row.0.extend([
        ("iterations", json!(sol.iterations)),
        ("ipm_iterations", json!(sol.ipm_iterations)),
        ("converged", json!(sol.converged)),
        ("solve_seconds", json!(seconds)),
    ]);
    if let Some(dir) = &args.out {
        write_outputs(dir, &cfg, &env, &sol.trajectory, &row)?;
        output::write_actions(&dir.join("actions.csv"), &sol.actions)?;
    }
    row.print(args.json);
    Ok(())
}

/// Read an action file: one finite number per line; blank lines are allowed only at the end.
/// Errors name the file and the line (1-based).
pub fn read_actions(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read actions file {}", path.display()))?;
    let lines: Vec<&str> = text.split('\n').map(|l| l.strip_suffix('\r').unwrap_or(l)).collect();
    let used = lines.iter().rposition(|l| !l.trim().is_empty()).map_or(0, |i| i + 1);
    let mut actions = Vec::with_capacity(used);
    for (i, raw) in lines[..used].iter().enumerate() {
        let line = i + 1;
        let item = raw.trim();
        if item.is_empty() {
            return Err(anyhow!(
                "{}: line {line}: blank line (one action per line; blank lines only at the end)",
                path.display()
            ));
        }
        let u: f64 = item.parse().map_err(|_| anyhow!("{}: line {line}: `{item}` is not a number", path.display()))?;
        if !u.is_finite() {
            return Err(anyhow!("{}: line {line}: `{item}` is not a finite number", path.display()));
        }
        actions.push(u);
    }
    Ok(actions)
}

/// `pireward simulate`: replay an action file and print its metrics.
pub fn simulate(args: SimulateArgs) -> Result<()> {
    let cfg = config::load(args.env.into(), args.config.as_deref(), &[])?;
    let kind: RewardKind = args.reward.into();
    let env = Env::from_config(&cfg)?;
    let actions = read_actions(&args.actions)?;
    let mut reward = Reward::new(kind, &cfg);
    let traj = rollout_actions(&env, &mut reward, &actions).map_err(|e| anyhow!("{}: {e}", args.actions.display()))?;
    let row = Row::new(&env, kind, &traj.metrics(&env));
    if let Some(dir) = &args.out {
        write_outputs(dir, &cfg, &env, &traj, &row)?;
    }
    row.print(args.json);
    Ok(())
}
