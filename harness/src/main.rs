//! The `pireward` command: a thin layer that parses flags, resolves the configuration and hands
//! it to the core or to the harness modules that do I/O.

mod config;
mod shm;

use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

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

#[derive(Subcommand, Debug)]
enum Command {
    /// Print the built-in default configuration of a model (a starting point for --config).
    Config {
        /// Which model.
        #[arg(long, value_enum)]
        env: EnvArg,
    },
    #[command(flatten)]
    Shm(shm::ShmCommand),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Config { env } => {
            print!("{}", config::default_text(env.into()));
            Ok(())
        }
        Command::Shm(c) => shm::run_command(c),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
