//! The command line: every clap type of `pireward`, and the one resolver that turns flags, a
//! configuration file, `--set` overrides and `--env-steps`/`--envs` into a validated `Config`
//! (and, for `train`, the resolved run). Commands receive resolved values, never raw flags.

use std::path::PathBuf;

use anyhow::{anyhow, bail, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use pireward::{Config, EnvKind, RewardKind};

use crate::config::{self, Source};
use crate::rundir::RunSpec;

/// Steady-state error compensation for DDPG with quadratic rewards: rerun the paper, score
/// trajectories, train across processes, and check that nothing drifted.
#[derive(Parser, Debug)]
#[command(name = "pireward", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Train one DDPG run into a run directory (config.toml, summary.json, curve.csv,
    /// trajectory.csv, checkpoint.bin). Ctrl-C or SIGTERM finishes the round, checkpoints and
    /// exits 130 (SIGINT) or 143 (SIGTERM).
    Train(TrainArgs),
    /// Train a grid of configuration values over seeds (child processes, `--jobs` at a time) and
    /// write DIR/sweep.csv (one row per run) and DIR/sweep.md (per combination, sorted by median
    /// final episodic reward). Finished runs are skipped on a second call.
    Sweep(SweepArgs),
    /// The reproducibility gate: train every smoke case in-process, with 2 worker processes and
    /// stopped-then-resumed, compare all digests with each other and with the committed
    /// snapshots, print one table, exit non-zero on any mismatch. With `--defaults`: seed 0 of
    /// every case at the default configs, in-process, against snapshots/default-*.snap.
    Verify(VerifyArgs),
    /// (internal) A worker process of `train --workers N`.
    #[command(hide = true)]
    TrainWorker(crate::mp::TrainWorkerArgs),
    /// Re-run the deterministic evaluation of a run directory's checkpoint and print its metrics.
    Eval(EvalArgs),
    /// Measure learner updates/s, GFLOP/s, environment steps/s and the policy forward pass.
    Bench {
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
        /// Repetitions per measurement (the median is reported).
        #[arg(long, default_value_t = 7)]
        reps: usize,
    },
    /// Print the built-in default configuration of a model (a starting point for --config).
    Config {
        /// Which model.
        #[arg(long, value_enum)]
        env: EnvArg,
    },
    /// Solve the optimal-control baseline (docs/spec.md §6) and print its metrics.
    Optimal(OptimalArgs),
    /// Replay an action sequence from a file and print its metrics.
    Simulate(SimulateArgs),
    /// Reproduce the paper: the optimal baseline and every reward variant on both models over
    /// several seeds, then DIR/report.md (Tables III and IV), DIR/table.csv, DIR/learning.csv and
    /// the figures.
    Reproduce(ReproduceArgs),
    /// Pool the table.csv files of several sweeps of the same cells (seed sets trained in other
    /// sessions, on other machines or cluster nodes; no run directories needed) into one
    /// DIR/report.md (verdicts, tables and per-seed values as `reproduce` computes them) and one
    /// DIR/table.csv. Refuses a run whose config hash is not the built-in configuration's at its
    /// budget (with `--set`), a method with two budgets, and one seed with two results.
    Pool(PoolArgs),
    /// The paper's claims as a function of the step budget: the table.csv files of sweeps at
    /// several budgets (checked as `pool` checks them; runs of one budget pooled across tables)
    /// into DIR/budgets.md (each claim's verdict at each budget, final and best policies),
    /// DIR/budgets.csv (the probabilities and intervals behind them) and one figure per model.
    Budgets(BudgetsArgs),
    /// Print the per-run commands of a plan file (DIR/jobs.tsv, written by `reproduce` and
    /// `sweep`), one a line for GNU parallel; run one of them (`--index I`, e.g. a Kubernetes
    /// Indexed Job's JOB_COMPLETION_INDEX or HTCondor's $(ProcId)); or rerun one here and compare
    /// its digests with the plan's result (`--check I`). See docs/cluster.md.
    Jobs(JobsArgs),
    #[command(flatten)]
    Shm(crate::shm_tools::ShmCommand),
}

// ---------------------------------------------------------------------------------------------
// Value enums

/// A model on the command line.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum EnvArg {
    /// Adaptive cruise control.
    Acc,
    /// Lane change (dynamic bicycle model).
    Lane,
}

impl From<EnvArg> for EnvKind {
    fn from(e: EnvArg) -> Self {
        match e {
            EnvArg::Acc => EnvKind::Acc,
            EnvArg::Lane => EnvKind::Lane,
        }
    }
}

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
    /// Not a reward variant: the rival method IASA (integral-action state augmentation, Weber
    /// et al. 2023; docs/spec.md §12) on C_qua, with its `[iasa]` parameters. Run directories
    /// are named `<env>-iasa-seed<S>`.
    Iasa,
}

impl From<RewardArg> for RewardKind {
    fn from(r: RewardArg) -> Self {
        match r {
            RewardArg::Qua => RewardKind::Qua,
            RewardArg::Abs => RewardKind::Abs,
            RewardArg::Pi1 => RewardKind::Pi1,
            RewardArg::Pi2 => RewardKind::Pi2,
            RewardArg::Iasa => RewardKind::Iasa,
        }
    }
}

/// Which models a reproduction covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EnvChoice {
    /// Adaptive cruise control only.
    Acc,
    /// Lane change only.
    Lane,
    /// Both models.
    All,
}

impl EnvChoice {
    pub fn envs(self) -> Vec<EnvKind> {
        match self {
            EnvChoice::Acc => vec![EnvKind::Acc],
            EnvChoice::Lane => vec![EnvKind::Lane],
            EnvChoice::All => vec![EnvKind::Acc, EnvKind::Lane],
        }
    }
}

/// One way `verify` trains a smoke case.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Way {
    /// In-process stepping.
    InProcess,
    /// Two worker processes over shared memory.
    Workers,
    /// Half the step budget, stop, then `--resume` to the full budget.
    Resume,
}

impl Way {
    pub const ALL: [Way; 3] = [Way::InProcess, Way::Workers, Way::Resume];

    pub fn label(self) -> &'static str {
        match self {
            Way::InProcess => "in-process",
            Way::Workers => "2 workers",
            Way::Resume => "resumed",
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The resolver

/// The flags that replace a configuration's run budget after the file and `--set`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Budget {
    /// Replaces `train.env_steps`.
    pub env_steps: Option<u64>,
    /// Replaces `train.n_envs`.
    pub envs: Option<usize>,
}

/// The one place a configuration is resolved from the command line: `source` (a file or a
/// built-in default), then the `--set` overrides in order, then `budget`; validated after each
/// step so a refusal names the step (file, override or flag) and the key.
pub fn resolve(env: EnvKind, source: &Source, sets: &[String], budget: Budget) -> Result<Config> {
    let mut cfg = config::load(env, source, sets)?;
    if budget.env_steps.is_none() && budget.envs.is_none() {
        return Ok(cfg);
    }
    if let Some(e) = budget.env_steps {
        cfg.train.env_steps = e;
    }
    if let Some(n) = budget.envs {
        cfg.train.n_envs = n;
    }
    cfg.validate().map_err(|e| anyhow!("command line (--env-steps/--envs): {e}"))?;
    Ok(cfg)
}

/// Flags that select and adjust a configuration.
#[derive(Args, Debug, Clone)]
pub struct ConfigArgs {
    /// Which model.
    #[arg(long, value_enum)]
    pub env: EnvArg,
    /// A TOML configuration replacing the built-in default (see `pireward config --env E`).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override one configuration value, e.g. `--set ddpg.actor_lr=3e-4` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

impl ConfigArgs {
    pub fn source(&self) -> Source {
        Source::file_or_default(self.env.into(), self.config.as_deref())
    }

    pub fn resolve(&self, budget: Budget) -> Result<Config> {
        resolve(self.env.into(), &self.source(), &self.set, budget)
    }
}

// ---------------------------------------------------------------------------------------------
// Subcommand flags

/// Flags of `pireward train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Reward variant the learner sees.
    #[arg(long, value_enum)]
    pub reward: RewardArg,
    /// Run seed: every random stream of the run derives from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Budget in environment steps, summed over the environment instances (replaces
    /// train.env_steps; it replaced the former --episodes: episodes are counted, not budgeted);
    /// with --resume, the total to reach.
    #[arg(long, value_name = "N")]
    pub env_steps: Option<u64>,
    /// Environment instances stepped in lockstep (replaces train.n_envs).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Run directory.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Continue the run in DIR from its checkpoint.
    #[arg(long, conflicts_with = "if_needed")]
    pub resume: bool,
    /// Do what DIR still needs: nothing if it holds this run complete, resume from its
    /// checkpoint if it has one, start afresh otherwise (the lines of a plan file use it, so
    /// they can run again after any interruption).
    #[arg(long)]
    pub if_needed: bool,
    /// Worker processes stepping the environments over shared memory (0 = in-process).
    /// Results are bit-identical for every count; at most --envs.
    #[arg(long, default_value_t = 0)]
    pub workers: usize,
    /// BEYOND THE PAPER (docs/spec.md §8.1 f): start from the networks of the finished run in
    /// this directory (actor, critic and their targets; e.g. a converged qua learner), with a
    /// fresh replay buffer, fresh Adam moments and this run's own budget. Not with --resume.
    #[arg(long, value_name = "DIR")]
    pub init_from: Option<PathBuf>,
}

impl TrainArgs {
    /// The resolved run these flags describe.
    pub fn resolve(&self) -> Result<RunSpec> {
        let cfg = self.config.resolve(Budget { env_steps: self.env_steps, envs: self.envs })?;
        Ok(RunSpec::new(cfg, self.reward.into(), self.seed, self.out.clone()))
    }
}

/// Flags of `pireward sweep`.
#[derive(Args, Debug)]
pub struct SweepArgs {
    /// Which model.
    #[arg(long, value_enum)]
    pub env: EnvArg,
    /// Reward variant the learner sees.
    #[arg(long, value_enum)]
    pub reward: RewardArg,
    /// Number of seeds of every combination: F..F+S-1, F the `--first-seed`.
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// The first seed, F (default 0; `--first-seed 5 --seeds 5` is seeds 5–9, a held-out check).
    #[arg(long, value_name = "F", default_value_t = 0)]
    pub first_seed: u64,
    /// One grid axis, `KEY=V1,V2,...` with a dotted config key (repeatable; commas inside
    /// brackets do not split: `ddpg.hidden=[64,64],[128,128]`). None: the defaults alone.
    #[arg(long = "set", value_name = "KEY=V1,V2,...")]
    pub set: Vec<String>,
    /// Runs at a time (default: available cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Sweep directory.
    #[arg(long, value_name = "DIR", default_value = "runs/sweep")]
    pub out: PathBuf,
    /// Base configuration file (default: the built-in one).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Budget of every run in environment steps (replaces train.env_steps; it replaced the
    /// former --episodes: episodes are counted, not budgeted).
    #[arg(long, value_name = "N")]
    pub env_steps: Option<u64>,
    #[command(flatten)]
    pub backend: BackendArgs,
}

/// Flags of `pireward verify`.
#[derive(Args, Debug)]
pub struct VerifyArgs {
    /// Check seed 0 of every case at the default configs (configs/*.toml) instead of the smoke
    /// configs, in-process only, against snapshots/default-*.snap (a full training run each).
    #[arg(long)]
    pub defaults: bool,
    /// Only these cases (`acc-qua`, …, `lane-pi2`, `acc-iasa`, `lane-iasa`, and the f32 learner's
    /// `acc-qua-f32`, …, `lane-pi2-f32`; repeatable). Default: all eighteen (with --defaults: the
    /// paper's eight variants, f64).
    #[arg(long = "case")]
    pub cases: Vec<String>,
    /// Which ways to run (repeatable). Default: all three.
    #[arg(long = "way", value_enum)]
    pub ways: Vec<Way>,
    /// Perturb the smoke configs (`KEY=VALUE`, repeatable): the gate must then fail.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Keep the runs in this directory instead of a temporary one.
    #[arg(long, value_name = "DIR")]
    pub work_dir: Option<PathBuf>,
}

impl VerifyArgs {
    /// The ways asked for, or all three.
    pub fn ways(&self) -> Vec<Way> {
        if self.ways.is_empty() {
            Way::ALL.to_vec()
        } else {
            self.ways.clone()
        }
    }
}

/// Flags of `pireward eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Run directory written by `pireward train`.
    #[arg(long, value_name = "DIR")]
    pub run: PathBuf,
    /// Evaluate the best policy seen instead of the final one.
    #[arg(long, conflicts_with_all = ["target", "average"])]
    pub best: bool,
    /// Evaluate the final target actor (the Polyak-averaged copy of the actor, rate
    /// `ddpg.tau_polyak`, that the TD target is computed with) instead of the final actor.
    #[arg(long, conflicts_with = "average")]
    pub target: bool,
    /// Evaluate the run's exponential average of the actor (`train.actor_average_rate` > 0).
    #[arg(long)]
    pub average: bool,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Flags of `pireward optimal`.
#[derive(Args, Debug)]
pub struct OptimalArgs {
    /// Which model.
    #[arg(long, value_enum)]
    pub env: EnvArg,
    /// Which cost to minimise: qua or abs (the paper's IPO rows), or pi1/pi2 (the PI-augmented
    /// cost itself, rows "IPO-pi1"/"IPO-pi2": what the integral term costs at the optimum).
    /// episodic_reward is always the base cost (C_abs for abs, else C_qua).
    #[arg(long, value_enum)]
    pub reward: RewardArg,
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

/// Flags of `pireward pool`.
#[derive(Args, Debug)]
pub struct PoolArgs {
    /// The table.csv files to pool (written by `reproduce`, or by an earlier `pool`).
    #[arg(required = true, value_name = "TABLE.csv")]
    pub tables: Vec<PathBuf>,
    /// Output directory: report.md and table.csv.
    #[arg(long, value_name = "DIR", default_value = "runs/pool")]
    pub out: PathBuf,
    /// The overrides the runs were trained with, as given to `reproduce --set` (repeatable;
    /// `acc:`/`lane:` prefixes as there; the step budget comes from each row). Every row's
    /// config_hash must equal the one recomputed from the built-in configuration with these.
    #[arg(long = "set", value_name = "[MODEL:]KEY=VALUE")]
    pub set: Vec<String>,
}

impl PoolArgs {
    /// The command as the report names it.
    pub fn command_line(&self) -> String {
        tables_command("pool", &self.tables, &self.set, &self.out)
    }
}

/// `pireward <command> TABLES [--set …] --out DIR`, as `pool` and `budgets` name themselves.
fn tables_command(command: &str, tables: &[PathBuf], set: &[String], out: &std::path::Path) -> String {
    let tables: Vec<String> = tables.iter().map(|t| t.display().to_string()).collect();
    let sets: String = set.iter().map(|s| format!(" --set {s}")).collect();
    format!("pireward {command} {}{sets} --out {}", tables.join(" "), out.display())
}

/// Flags of `pireward budgets`.
#[derive(Args, Debug)]
pub struct BudgetsArgs {
    /// The table.csv files (written by `reproduce` or `pool`), at any step budgets.
    #[arg(required = true, value_name = "TABLE.csv")]
    pub tables: Vec<PathBuf>,
    /// Output directory: budgets.md, budgets.csv, slips.csv and figures/budgets_<model>.svg.
    #[arg(long, value_name = "DIR", default_value = "runs/budgets")]
    pub out: PathBuf,
    /// The overrides the runs were trained with, as for `pool --set` (repeatable).
    #[arg(long = "set", value_name = "[MODEL:]KEY=VALUE")]
    pub set: Vec<String>,
}

impl BudgetsArgs {
    /// The command as budgets.md names it.
    pub fn command_line(&self) -> String {
        tables_command("budgets", &self.tables, &self.set, &self.out)
    }
}

/// The default `reproduce --seeds`.
pub const DEFAULT_SEEDS: u64 = 10;

/// Flags of `pireward reproduce`.
#[derive(Args, Debug)]
pub struct ReproduceArgs {
    /// Which models to run.
    #[arg(long, value_enum, default_value_t = EnvChoice::All)]
    pub env: EnvChoice,
    /// Number of seeds; runs use seeds F..F+S-1, F the `--first-seed` (default: 10, the issue's
    /// minimum per cell for intervals that can say anything).
    #[arg(long, default_value_t = DEFAULT_SEEDS)]
    pub seeds: u64,
    /// The first seed, F (default 0). A sweep of `--first-seed 40 --seeds 30` covers seeds
    /// 40–69 only: fresh seeds for a held-out test, or one machine's share of a larger cell.
    #[arg(long, value_name = "F", default_value_t = 0)]
    pub first_seed: u64,
    /// Training runs at a time (default: the available cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Sweep directory: runs/, optimal/, logs/, figures/, report.md, table.csv, learning.csv.
    #[arg(long, value_name = "DIR", default_value = "runs/reproduce")]
    pub out: PathBuf,
    /// Budget of every run in environment steps (replaces train.env_steps; default: each
    /// model's config; it replaced the former --episodes: episodes are counted, not budgeted).
    #[arg(long, value_name = "N")]
    pub env_steps: Option<u64>,
    /// Worker processes per run, passed to `pireward train --workers`.
    #[arg(long)]
    pub workers: Option<usize>,
    /// Override a configuration value of every run, e.g. `--set ddpg.critic_lr=3e-4`; prefix
    /// `acc:` or `lane:` to touch one model only (repeatable; passed to the train children).
    #[arg(long = "set", value_name = "[MODEL:]KEY=VALUE")]
    pub set: Vec<String>,
    /// Leave out the rival method IASA (docs/spec.md §12), which by default runs as a fifth
    /// method beside the four reward variants, with the same seeds and budgets.
    #[arg(long, conflicts_with = "methods")]
    pub no_iasa: bool,
    /// Train only these methods (comma-separated, e.g. `--methods qua,pi2`); the report shows
    /// the others as "—" and their claims as not assessable. Runs already in DIR of the methods
    /// left out are neither trained nor reported (default: all four variants and IASA).
    #[arg(long, value_enum, value_delimiter = ',', value_name = "METHOD,...")]
    pub methods: Vec<RewardArg>,
    #[command(flatten)]
    pub backend: BackendArgs,
}

impl ReproduceArgs {
    /// The methods this reproduction trains, in the report's order (the four reward variants,
    /// then IASA): those `--methods` names, else all of them but IASA under `--no-iasa`.
    pub fn methods(&self) -> Vec<RewardKind> {
        let named: Vec<RewardKind> = self.methods.iter().map(|m| RewardKind::from(*m)).collect();
        RewardKind::METHODS
            .into_iter()
            .filter(|k| if named.is_empty() { !(self.no_iasa && k.is_iasa()) } else { named.contains(k) })
            .collect()
    }

    /// Refuse a `MODEL:` prefix that names no model.
    pub fn check_prefixes(&self) -> Result<()> {
        check_model_prefixes(&self.set)
    }

    /// The overrides that apply to `env`: unprefixed ones, and those prefixed with its name.
    pub fn overrides_for(&self, env: EnvKind) -> Vec<String> {
        model_overrides(env, &self.set)
    }
}

/// Refuse a `--set MODEL:KEY=VALUE` whose `MODEL:` names no model.
pub fn check_model_prefixes(set: &[String]) -> Result<()> {
    for s in set {
        if let Some((model, _)) = s.split_once(':') {
            if !model.contains('=') && !matches!(model, "acc" | "lane") {
                bail!("--set {s}: unknown model prefix `{model}:` (allowed: acc:, lane:)");
            }
        }
    }
    Ok(())
}

/// The overrides of `set` that apply to `env`: unprefixed ones, and those prefixed with its name.
pub fn model_overrides(env: EnvKind, set: &[String]) -> Vec<String> {
    set.iter()
        .filter_map(|s| match s.split_once(':') {
            Some((model, rest)) if !model.contains('=') => (model == env.name()).then(|| rest.to_string()),
            _ => Some(s.clone()),
        })
        .collect()
}

/// Where the training runs of `reproduce` and `sweep` run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BackendKind {
    /// Child processes on this machine, `--jobs` at a time.
    Local,
    /// One Slurm job array (`--jobs` tasks at a time); DIR must be on a shared filesystem.
    Slurm,
    /// Only write the plan DIR/jobs.tsv, for another engine (`pireward jobs --plan DIR`).
    Plan,
}

/// The flags that choose and configure the backend of `reproduce` and `sweep`.
#[derive(Args, Debug, Clone)]
pub struct BackendArgs {
    /// Where the runs run: `local`, `slurm` (one job array; see docs/cluster.md) or `plan`
    /// (write DIR/jobs.tsv and stop).
    #[arg(long, value_enum, default_value_t = BackendKind::Local)]
    pub backend: BackendKind,
    /// Slurm partition of the job array (default: the cluster's default partition).
    #[arg(long, value_name = "NAME")]
    pub slurm_partition: Option<String>,
    /// Time limit of one Slurm task, as sbatch takes it (`90`, `2:00:00`, `1-0`); SIGTERM comes
    /// a minute before it, and the run checkpoints.
    #[arg(long, value_name = "TIME")]
    pub slurm_time: Option<String>,
    /// One more argument for sbatch, passed as it is (repeatable), e.g. `--slurm-arg=--mem=2G`.
    #[arg(long, value_name = "ARG", allow_hyphen_values = true)]
    pub slurm_arg: Vec<String>,
    /// Submit and return at once; the same command run later follows the job and writes the
    /// results.
    #[arg(long)]
    pub detach: bool,
}

impl BackendArgs {
    /// Refuse a Slurm flag given with another backend (it would be silently ignored).
    pub fn check(&self) -> Result<()> {
        if self.backend != BackendKind::Slurm {
            let slurm_only = [
                ("--slurm-partition", self.slurm_partition.is_some()),
                ("--slurm-time", self.slurm_time.is_some()),
                ("--slurm-arg", !self.slurm_arg.is_empty()),
                ("--detach", self.detach),
            ];
            if let Some((flag, _)) = slurm_only.iter().find(|(_, given)| *given) {
                bail!("{flag} applies to --backend slurm only");
            }
        }
        Ok(())
    }
}

/// Flags of `pireward jobs`.
#[derive(Args, Debug)]
pub struct JobsArgs {
    /// The sweep directory holding jobs.tsv (or the path of a jobs.tsv).
    #[arg(long, value_name = "DIR")]
    pub plan: PathBuf,
    /// Run line I of the plan (0-based) instead of printing the commands.
    #[arg(long, value_name = "I", conflicts_with = "check")]
    pub index: Option<usize>,
    /// Rerun the complete run of line I here, into a scratch directory, and compare its
    /// params_digest and curve_digest with the plan's run directory (exit 1 if they differ):
    /// a cluster's result checked against a local rerun.
    #[arg(long, value_name = "I")]
    pub check: Option<usize>,
}

/// `--jobs`, or the available cores.
pub fn jobs_or_cores(jobs: Option<usize>) -> usize {
    jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_prefixed_overrides() {
        let set = vec!["ddpg.actor_lr=1e-4".to_string(), "acc:ddpg.batch_size=64".to_string()];
        assert_eq!(model_overrides(EnvKind::Acc, &set), vec!["ddpg.actor_lr=1e-4", "ddpg.batch_size=64"]);
        assert_eq!(model_overrides(EnvKind::Lane, &set), vec!["ddpg.actor_lr=1e-4"]);
        // A colon inside a value does not make a prefix.
        let odd = vec!["x=a:b".to_string()];
        assert_eq!(model_overrides(EnvKind::Lane, &odd), odd);
    }

    #[test]
    fn the_budget_replaces_the_file_and_is_validated() {
        let src = Source::Default(EnvKind::Acc);
        let cfg = resolve(EnvKind::Acc, &src, &[], Budget { env_steps: Some(7), envs: Some(3) }).unwrap();
        assert_eq!((cfg.train.env_steps, cfg.train.n_envs), (7, 3));
        let err = resolve(EnvKind::Acc, &src, &[], Budget { env_steps: None, envs: Some(0) }).unwrap_err();
        assert!(format!("{err:#}").contains("train.n_envs"), "{err:#}");
    }
}
