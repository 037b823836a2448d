//! The results of runs, beneath the report and the figures: a finished run directory's data
//! (summary, learning curve, trajectories), the optimal baseline's, a whole sweep's (with the
//! ablation sweeps beside it), the per-cell samples over seeds that `stats` summarises, the
//! success criterion, and the paper's reference numbers and labels. Nothing here writes a file.

use std::path::Path;

use std::fs;

use anyhow::{bail, Context, Result};
use pireward::train::CurvePoint;
use pireward::{Config, Env, EnvKind, Metrics, RewardKind, Trajectory};

use crate::rundir::{self, Summary};

/// The paper's DDPG rows (Tables III and IV; docs/spec.md §7): steady-state error [m], episodic
/// reward. The paper has no IASA row (the rival method, docs/spec.md §12): NaN for both.
pub fn paper_ddpg(env: EnvKind, kind: RewardKind) -> (f64, f64) {
    match (env, kind) {
        (_, RewardKind::Iasa) => (f64::NAN, f64::NAN),
        (EnvKind::Acc, RewardKind::Qua) => (2.7e-1, -9.24),
        (EnvKind::Acc, RewardKind::Pi1) => (7.3e-3, -9.30),
        (EnvKind::Acc, RewardKind::Pi2) => (9.2e-3, -9.44),
        (EnvKind::Acc, RewardKind::Abs) => (2.9e-3, -20.30),
        (EnvKind::Lane, RewardKind::Qua) => (2.3e-2, -3.81),
        (EnvKind::Lane, RewardKind::Pi1) => (1.8e-4, -3.86),
        (EnvKind::Lane, RewardKind::Pi2) => (4.9e-4, -3.92),
        (EnvKind::Lane, RewardKind::Abs) => (5.5e-5, -6.26),
    }
}

/// The paper's IPO (optimal baseline) rows, for `qua` and `abs` (docs/spec.md §6).
pub fn paper_ipo(env: EnvKind, kind: RewardKind) -> Option<(f64, f64)> {
    match (env, kind) {
        (EnvKind::Acc, RewardKind::Qua) => Some((4.5e-7, -9.12)),
        (EnvKind::Acc, RewardKind::Abs) => Some((1.1e-9, -19.79)),
        (EnvKind::Lane, RewardKind::Qua) => Some((2.4e-6, -3.80)),
        (EnvKind::Lane, RewardKind::Abs) => Some((4.5e-7, -6.24)),
        _ => None,
    }
}

/// The paper's label of a DDPG row.
pub fn method_label(kind: RewardKind) -> &'static str {
    match kind {
        RewardKind::Qua => "DDPG-qua",
        RewardKind::Pi1 => "DDPG-qua-pi1",
        RewardKind::Pi2 => "DDPG-qua-pi2",
        RewardKind::Abs => "DDPG-abs",
        RewardKind::Iasa => "DDPG-IASA",
    }
}

pub fn model_title(env: EnvKind) -> &'static str {
    match env {
        EnvKind::Acc => "ACC",
        EnvKind::Lane => "lane change",
    }
}

/// Unit of the rate term (docs/spec.md §5).
pub fn rate_unit(env: EnvKind) -> &'static str {
    match env {
        EnvKind::Acc => "m/s³",
        EnvKind::Lane => "rad/s",
    }
}

/// The two quantities the paper's figures plot, per step.
#[derive(Clone, Debug, Default)]
pub struct Series {
    /// The tracked error (`e` or `y`) of states `s_0 … s_T` [m].
    pub error: Vec<f64>,
    /// The rate term of steps `0 … T-1` (jerk m/s³ or wheel-angle rate rad/s).
    pub rate: Vec<f64>,
}

impl Series {
    pub fn from_trajectory(env: &Env, traj: &Trajectory) -> Series {
        Series { error: traj.states.iter().map(|s| env.error(s)).collect(), rate: traj.rates.clone() }
    }

    /// Read a trajectory CSV as `output::write_trajectory_csv` writes it.
    pub fn read_csv(path: &Path, env: EnvKind) -> Result<Series> {
        let bad = || format!("cannot read {}", path.display());
        let mut r = csv::Reader::from_path(path).with_context(bad)?;
        let header = r.headers().with_context(bad)?.clone();
        let col = |name: &str| header.iter().position(|h| h == name);
        let err_name = crate::output::state_names(env)[0];
        let (Some(ei), Some(ri)) = (col(err_name), col("rate")) else {
            bail!("{}: header lacks `{err_name}` or `rate`", path.display());
        };
        let mut s = Series::default();
        for row in r.records() {
            let row = row.with_context(bad)?;
            let line = row.position().map_or(0, |p| p.line());
            let num = |i: usize| -> Result<Option<f64>> {
                match row.get(i).map(str::trim) {
                    None | Some("") => Ok(None),
                    Some(c) => c.parse().map(Some).with_context(|| format!("{}: line {line}: `{c}`", path.display())),
                }
            };
            if let Some(e) = num(ei)? {
                s.error.push(e);
            }
            if let Some(x) = num(ri)? {
                s.rate.push(x);
            }
        }
        Ok(s)
    }
}

/// Which policy of a run a number belongs to (docs/spec.md §8, "Which policy is reported").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Policy {
    /// The actor at the end of training (the headline tables).
    Final,
    /// The actor with the best base episodic reward seen by evaluation.
    Best,
}

impl Policy {
    pub fn name(self) -> &'static str {
        match self {
            Policy::Final => "final",
            Policy::Best => "best",
        }
    }
}

/// One complete training run of the sweep.
#[derive(Clone, Debug)]
pub struct RunData {
    pub env: EnvKind,
    pub kind: RewardKind,
    pub seed: u64,
    pub summary: Summary,
    pub curve: Vec<CurvePoint>,
    pub final_traj: Series,
    pub best_traj: Option<Series>,
}

impl RunData {
    /// Load a finished run directory; it must have been trained to the step budget `env_steps`.
    pub fn load(env: EnvKind, kind: RewardKind, seed: u64, dir: &Path, env_steps: u64) -> Result<RunData> {
        let summary = rundir::read_summary(dir)?;
        if summary.env_steps_budget != env_steps {
            bail!(
                "{} was trained to a budget of {} environment steps, not {env_steps}",
                dir.display(),
                summary.env_steps_budget
            );
        }
        let best_path = dir.join("trajectory_best.csv");
        Ok(RunData {
            env,
            kind,
            seed,
            curve: rundir::read_curve_csv(&dir.join("curve.csv"))?,
            final_traj: Series::read_csv(&dir.join("trajectory.csv"), env)?,
            best_traj: if best_path.exists() { Some(Series::read_csv(&best_path, env)?) } else { None },
            summary,
        })
    }

    pub fn metrics(&self, policy: Policy) -> Option<Metrics> {
        let s = &self.summary;
        match policy {
            Policy::Final => Some(s.metrics),
            Policy::Best => s.best,
        }
    }

    pub fn traj(&self, policy: Policy) -> Option<&Series> {
        match policy {
            Policy::Final => Some(&self.final_traj),
            Policy::Best => self.best_traj.as_ref(),
        }
    }
}

/// One solved optimal-baseline problem.
#[derive(Clone, Debug)]
pub struct OptimalData {
    pub env: EnvKind,
    pub kind: RewardKind,
    pub metrics: Metrics,
    pub converged: bool,
    pub traj: Series,
}

/// One ablation sweep: a reproduce-shaped directory `ablations/<option>/` (its `runs/` holds
/// `<env>-<reward>-seed<S>/summary.json`), trained with one stabiliser or beyond-paper option
/// switched on for every variant. Only the summaries are read.
#[derive(Clone, Debug)]
pub struct Ablation {
    /// The directory's name: the option it switches on.
    pub option: String,
    pub runs: Vec<(EnvKind, RewardKind, u64, Summary)>,
    /// An option beyond the paper (docs/spec.md §8.1 e, f): a run warm-started with `--init-from`
    /// (it holds `init_from.json`) or observing `t/T` and `c_I`. Shown labelled, never a
    /// candidate of the recipe selection.
    pub beyond_paper: bool,
}

impl Ablation {
    /// The metrics of one variant's runs, in seed order.
    pub fn metrics(&self, env: EnvKind, kind: RewardKind, policy: Policy) -> Vec<(u64, Metrics)> {
        let mut v: Vec<(u64, Metrics)> = self
            .runs
            .iter()
            .filter(|(e, k, _, _)| *e == env && *k == kind)
            .filter_map(|(_, _, seed, s)| {
                let m = match policy {
                    Policy::Final => Some(s.metrics),
                    Policy::Best => s.best,
                };
                Some((*seed, m?))
            })
            .collect();
        v.sort_by_key(|(seed, _)| *seed);
        v
    }
}

/// Parse a run directory's name `<env>-<reward>-seed<S>`.
pub fn parse_run_name(name: &str) -> Option<(EnvKind, RewardKind, u64)> {
    let (head, seed) = name.rsplit_once("-seed")?;
    let (env, kind) = head.split_once('-')?;
    let env = [EnvKind::Acc, EnvKind::Lane].into_iter().find(|e| e.name() == env)?;
    let kind = RewardKind::parse(kind)?;
    Some((env, kind, seed.parse().ok()?))
}

/// Every ablation sweep under `dir` (`dir/<option>/runs/<env>-<reward>-seed<S>/summary.json`),
/// sorted by option name; runs without a summary are left out (not finished). A missing `dir`
/// is no ablation at all; an unreadable summary is an error naming the file.
pub fn load_ablations(dir: &Path) -> Result<Vec<Ablation>> {
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let names = |d: &Path| -> Result<Vec<String>> {
        let mut v = Vec::new();
        for entry in fs::read_dir(d).with_context(|| format!("cannot list {}", d.display()))? {
            let entry = entry.with_context(|| format!("cannot list {}", d.display()))?;
            if entry.path().is_dir() {
                v.push(entry.file_name().to_string_lossy().into_owned());
            }
        }
        v.sort();
        Ok(v)
    };
    let mut out = Vec::new();
    for option in names(dir)? {
        let runs_dir = dir.join(&option).join("runs");
        if !runs_dir.is_dir() {
            continue;
        }
        let mut runs = Vec::new();
        let mut beyond_paper = false;
        for name in names(&runs_dir)? {
            let Some((env, kind, seed)) = parse_run_name(&name) else { continue };
            let run = runs_dir.join(&name);
            if rundir::summary_path(&run).exists() {
                runs.push((env, kind, seed, rundir::read_summary(&run)?));
                beyond_paper |= run.join("init_from.json").exists()
                    || crate::config::read_run_config(&run)?.model.observe_time_and_integral;
            }
        }
        out.push(Ablation { option, runs, beyond_paper });
    }
    Ok(out)
}

/// What the sweep's invocation did and how long it took.
#[derive(Clone, Debug, Default)]
pub struct SweepTiming {
    /// Wall time of this invocation, planning to report [s].
    pub wall_seconds: f64,
    pub trained: usize,
    pub resumed: usize,
    pub skipped: usize,
    pub failed: Vec<String>,
    pub interrupted: bool,
}

/// Everything the report and the figures are made of.
pub struct SweepData {
    /// The main runs' seeds, `F..F+S` (`reproduce --first-seed F --seeds S`).
    pub seeds: std::ops::Range<u64>,
    pub jobs: usize,
    pub configs: Vec<(EnvKind, Config)>,
    pub overrides: Vec<String>,
    pub runs: Vec<RunData>,
    pub optimal: Vec<OptimalData>,
    pub missing: Vec<String>,
    pub timing: SweepTiming,
    /// The ablation sweeps found beside this one (`DIR/ablations/`), possibly none.
    pub ablations: Vec<Ablation>,
}

impl SweepData {
    /// How many seeds the main runs have per method (`--seeds`).
    pub fn seed_count(&self) -> u64 {
        self.seeds.end - self.seeds.start
    }

    pub fn envs(&self) -> impl Iterator<Item = EnvKind> + '_ {
        self.configs.iter().map(|(e, _)| *e)
    }

    pub fn config(&self, env: EnvKind) -> &Config {
        &self.configs.iter().find(|(e, _)| *e == env).expect("a configured model").1
    }

    /// The runs of one variant, in seed order.
    pub fn runs_of(&self, env: EnvKind, kind: RewardKind) -> Vec<&RunData> {
        let mut v: Vec<&RunData> = self.runs.iter().filter(|r| r.env == env && r.kind == kind).collect();
        v.sort_by_key(|r| r.seed);
        v
    }

    pub fn optimal_of(&self, env: EnvKind, kind: RewardKind) -> Option<&OptimalData> {
        self.optimal.iter().find(|o| o.env == env && o.kind == kind)
    }

    /// The run whose episodic reward (of `policy`) is the median over seeds (the lower middle
    /// one for an even count): the curve a figure draws.
    pub fn median_run(&self, env: EnvKind, kind: RewardKind, policy: Policy) -> Option<&RunData> {
        let mut v: Vec<(&RunData, f64)> =
            self.runs_of(env, kind).into_iter().filter_map(|r| Some((r, r.metrics(policy)?.episodic_reward))).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.seed.cmp(&b.0.seed)));
        Some(v[(v.len() - 1) / 2].0)
    }

    /// One metric of one variant's runs, in seed order (runs without that policy left out).
    pub fn sample(&self, env: EnvKind, kind: RewardKind, policy: Policy, f: fn(&Metrics) -> f64) -> Vec<f64> {
        self.runs_of(env, kind).iter().filter_map(|r| r.metrics(policy).map(|m| f(&m))).collect()
    }

    /// The base optimum a variant is judged against: IPO-abs for abs, IPO-qua for the others
    /// (qua, pi1 and pi2 share the base cost C_qua).
    pub fn base_optimum(&self, env: EnvKind, kind: RewardKind) -> Option<&OptimalData> {
        self.optimal_of(env, if kind == RewardKind::Abs { RewardKind::Abs } else { RewardKind::Qua })
    }
}

/// The success criterion of a run (issue 13): its base episodic reward is within
/// [`SUCCESS_GAP`] of its variant's base optimum (`reward ≥ optimum − 10 %·|optimum|`).
pub const SUCCESS_GAP: f64 = 0.10;

pub fn is_success(reward: f64, optimum: f64) -> bool {
    reward >= optimum - SUCCESS_GAP * optimum.abs()
}

/// The median (the mean of the two middle values for an even count; NaN for none): the one
/// in `stats`, where a NaN sorts last instead of failing.
pub fn median(v: &[f64]) -> f64 {
    crate::stats::median(v).unwrap_or(f64::NAN)
}

/// The smallest and the largest value (`(inf, -inf)` for none).
pub fn min_max(v: &[f64]) -> (f64, f64) {
    v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| (lo.min(x), hi.max(x)))
}

/// Where the report shows a figure.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Place {
    /// Beside the model's Table III / IV (the per-seed dot plot).
    Tables(EnvKind),
    /// Below the model's rows of the ablation table.
    Ablations(EnvKind),
    /// In the Figures section at the end.
    Figures,
}

/// One figure written for the report.
#[derive(Clone, Debug)]
pub struct Figure {
    /// File name inside the figures directory.
    pub file: String,
    /// Where the report shows it.
    pub place: Place,
    /// Which policies' trajectories it shows (learning curves: `Final`).
    pub policy: Policy,
    pub caption: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_even_and_none() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&[]).is_nan());
        assert_eq!(min_max(&[2.0, -1.0]), (-1.0, 2.0));
    }

    #[test]
    fn run_names_and_success() {
        assert_eq!(parse_run_name("lane-pi2-seed12"), Some((EnvKind::Lane, RewardKind::Pi2, 12)));
        assert_eq!(parse_run_name("acc-qua-seedx"), None);
        assert_eq!(parse_run_name("bus-qua-seed1"), None);
        assert!(is_success(-10.0, -9.11) && !is_success(-10.03, -9.11));
        assert!(is_success(-6.5, -6.076) && !is_success(-6.7, -6.076));
    }
}
