//! The `pireward` command: a thin layer that parses flags, resolves the configuration and hands
//! it to the core or to the harness modules that do I/O.

mod bench;
mod checkpoint;
mod cmd_baseline;
mod config;
mod figures;
mod jobs;
mod mp;
mod output;
mod report;
mod reproduce;
mod shm;
// The Slurm backend plugs into the scheduler next; until then its pieces are only unit-tested.
#[allow(dead_code)]
mod slurm;
mod sweep;
mod train_cmd;
mod verify;

use std::process::ExitCode;

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};
use cmd_baseline::RewardArg;

/// Steady-state error compensation for DDPG with quadratic rewards: rerun the paper, score
/// trajectories, train across processes, and check that nothing drifted.
#[derive(Parser, Debug)]
#[command(name = "pireward", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum EnvArg {
    /// Adaptive cruise control.
    Acc,
    /// Lane change (dynamic bicycle model).
    Lane,
}

impl From<EnvArg> for pireward::EnvKind {
    fn from(e: EnvArg) -> Self {
        match e {
            EnvArg::Acc => pireward::EnvKind::Acc,
            EnvArg::Lane => pireward::EnvKind::Lane,
        }
    }
}

/// Flags that select and adjust a configuration.
#[derive(Args, Debug, Clone)]
pub struct ConfigArgs {
    /// Which model.
    #[arg(long, value_enum)]
    env: EnvArg,
    /// A TOML configuration replacing the built-in default (see `pireward config --env E`).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Override one configuration value, e.g. `--set ddpg.actor_lr=3e-4` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

impl ConfigArgs {
    fn load(&self) -> anyhow::Result<pireward::Config> {
        config::load(self.env.into(), self.config.as_deref(), &self.set)
    }
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train one DDPG run into a run directory (config.toml, summary.json, curve.csv,
    /// trajectory.csv, checkpoint.bin). Ctrl-C finishes the round, checkpoints and exits 130.
    Train {
        #[command(flatten)]
        config: ConfigArgs,
        /// Reward variant the learner sees.
        #[arg(long, value_enum)]
        reward: RewardArg,
        /// Run seed: every random stream of the run derives from it.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Episode budget (replaces train.episodes); with --resume, the total to reach.
        #[arg(long)]
        episodes: Option<u64>,
        /// Environment instances stepped in lockstep (replaces train.n_envs).
        #[arg(long)]
        envs: Option<usize>,
        /// Run directory.
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Continue the run in DIR from its checkpoint.
        #[arg(long)]
        resume: bool,
        /// Worker processes stepping the environments over shared memory (0 = in-process).
        /// Results are bit-identical for every count; at most --envs.
        #[arg(long, default_value_t = 0)]
        workers: usize,
    },
    /// Train a grid of configuration values over seeds (child processes, `--jobs` at a time) and
    /// write DIR/sweep.csv (one row per run) and DIR/sweep.md (per combination, sorted by median
    /// final episodic reward). Finished runs are skipped on a second call.
    Sweep {
        /// Which model.
        #[arg(long, value_enum)]
        env: EnvArg,
        /// Reward variant the learner sees.
        #[arg(long, value_enum)]
        reward: RewardArg,
        /// Seeds 0..S for every combination.
        #[arg(long, default_value_t = 3)]
        seeds: u64,
        /// One grid axis, `KEY=V1,V2,...` with a dotted config key (repeatable; commas inside
        /// brackets do not split: `ddpg.hidden=[64,64],[128,128]`). None: the defaults alone.
        #[arg(long = "set", value_name = "KEY=V1,V2,...")]
        set: Vec<String>,
        /// Runs at a time (default: available cores).
        #[arg(long)]
        jobs: Option<usize>,
        /// Sweep directory.
        #[arg(long, value_name = "DIR", default_value = "runs/sweep")]
        out: PathBuf,
        /// Base configuration file (default: the built-in one).
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// Episode budget of every run (replaces train.episodes).
        #[arg(long)]
        episodes: Option<u64>,
    },
    /// The reproducibility gate: train every smoke case in-process, with 2 worker processes and
    /// stopped-then-resumed, compare all digests with each other and with the committed
    /// snapshots, print one table, exit non-zero on any mismatch.
    Verify {
        /// Only these cases (`acc-qua`, …, `lane-pi2`; repeatable). Default: all eight.
        #[arg(long = "case")]
        cases: Vec<String>,
        /// Which ways to run (repeatable). Default: all three.
        #[arg(long = "way", value_enum)]
        ways: Vec<verify::Way>,
        /// Perturb the smoke configs (`KEY=VALUE`, repeatable): the gate must then fail.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Keep the runs in this directory instead of a temporary one.
        #[arg(long, value_name = "DIR")]
        work_dir: Option<PathBuf>,
    },
    /// (internal) A worker process of `train --workers N`.
    #[command(hide = true)]
    TrainWorker(mp::TrainWorkerArgs),
    /// Re-run the deterministic evaluation of a run directory's checkpoint and print its metrics.
    Eval {
        /// Run directory written by `pireward train`.
        #[arg(long, value_name = "DIR")]
        run: PathBuf,
        /// Evaluate the best policy seen instead of the final one.
        #[arg(long)]
        best: bool,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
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
    /// Solve the optimal-control baseline (SPEC section 6) and print its metrics.
    Optimal(cmd_baseline::OptimalArgs),
    /// Replay an action sequence from a file and print its metrics.
    Simulate(cmd_baseline::SimulateArgs),
    /// Reproduce the paper: the optimal baseline and every reward variant on both models over
    /// several seeds, then DIR/report.md (Tables III and IV), DIR/table.csv and the figures.
    Reproduce(reproduce::ReproduceArgs),
    #[command(flatten)]
    Shm(shm::ShmCommand),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Config { env } => {
            print!("{}", config::default_text(env.into()));
            Ok(())
        }
        Command::Train { config, reward, seed, episodes, envs, out, resume, workers } => {
            let mut cfg = config.load()?;
            if let Some(e) = episodes {
                cfg.train.episodes = e;
            }
            if let Some(n) = envs {
                cfg.train.n_envs = n;
            }
            cfg.validate().map_err(|e| anyhow::anyhow!("command line: {e}"))?;
            mp::check_worker_count(workers, &cfg)?;
            let spec = train_cmd::RunSpec { cfg, kind: reward.into(), seed, out };
            train_cmd::install_sigint_handler();
            let s = train_cmd::run(&spec, resume, train_cmd::Progress::Auto, &mut mp::stepper_factory(workers))?;
            println!(
                "{} {} seed {}: {} episodes, {} updates in {:.1} s; final reward {:.4}, steady-state error {:.3e}, rate peak {:.3}; best {}",
                s.env,
                s.reward,
                s.seed,
                s.episodes,
                s.updates,
                s.wall_seconds,
                s.episodic_reward,
                s.steady_state_error,
                s.rate_peak,
                s.best.map(|b| format!("reward {:.4} sse {:.3e}", b.episodic_reward, b.steady_state_error)).unwrap_or_else(|| "none".into())
            );
            println!("params_digest {}\ncurve_digest  {}", s.params_digest, s.curve_digest);
            Ok(())
        }
        Command::Sweep { env, reward, seeds, set, jobs, out, config, episodes } => {
            let axes = set.iter().map(|a| sweep::parse_axis(a)).collect::<anyhow::Result<Vec<_>>>()?;
            let jobs = jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            sweep::run(sweep::SweepArgs {
                env: env.into(),
                reward: reward.into(),
                seeds,
                axes,
                jobs,
                out,
                config,
                episodes,
            })
        }
        Command::Verify { cases, ways, set, work_dir } => {
            let ways = if ways.is_empty() {
                vec![verify::Way::InProcess, verify::Way::Workers, verify::Way::Resume]
            } else {
                ways
            };
            verify::run(verify::VerifyArgs { cases, ways, sets: set, work_dir })
        }
        Command::Eval { run, best, json } => train_cmd::eval_command(&run, best, json),
        Command::Bench { json, reps } => bench::run(json, reps),
        Command::Optimal(args) => cmd_baseline::optimal(args),
        Command::Simulate(args) => cmd_baseline::simulate(args),
        Command::Reproduce(args) => reproduce::run(args),
        Command::Shm(c) => shm::run_command(c),
        Command::TrainWorker(a) => mp::run_worker(a),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<train_cmd::Interrupted>().is_some()
                || e.downcast_ref::<reproduce::SweepInterrupted>().is_some()
            {
                ExitCode::from(130)
            } else {
                ExitCode::from(1)
            }
        }
    }
}
