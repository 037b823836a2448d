//! The `pireward` command: parse the command line (`cli`) and dispatch to the command's module;
//! map a stop by signal to exit code 128 + signal (130 for SIGINT, 143 for SIGTERM).
//!
//! Module layers (an arrow is "imports"; there are no loops):
//! - commands: `train_cmd` (train, eval, and the training loop `verify` reuses), `sweep`,
//!   `reproduce`, `pool`, `budgets` (→ `pool`), `verify`, `cmd_baseline` (optimal, simulate),
//!   `bench`, `shm_tools`;
//! - `report` and `figures`, side by side → `results` (run data, statistics, paper numbers);
//! - `slurm` (the backends: local, a Slurm job array, a plan file; claims; `pireward jobs`) →
//!   `scheduler`, `cli`, `rundir`, `checkpoint`;
//! - `scheduler` (child processes behind the `Backend` seam) → `rundir`;
//! - `cli` (every clap type, the config resolver) → `rundir`, `config`; it names the hidden
//!   subcommands' flags in `mp` and `shm_tools`;
//! - the transport: `mp` (the stepper over worker processes) → `shm` (iceoryx2), `config`;
//! - `rundir` (run spec, summary, curve, checkpoint files, stop flag) → `checkpoint`, `config`;
//! - `config`, `output` at the bottom.

mod bench;
mod budgets;
mod checkpoint;
mod cli;
mod cmd_baseline;
mod config;
mod figures;
mod line_aligned;
mod mp;
mod output;
mod pool;
mod report;
mod reproduce;
mod results;
mod rundir;
mod scheduler;
mod shm;
mod shm_tools;
mod slurm;
mod stats;
mod sweep;
mod train_cmd;
mod verify;

use std::process::ExitCode;

use clap::Parser;

/// Large buffers on cache lines: the learner's vector loads never straddle one (`line_aligned`).
#[global_allocator]
static ALLOCATOR: line_aligned::LineAligned = line_aligned::LineAligned;

use cli::{Cli, Command};

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Config { env } => {
            print!("{}", config::default_text(env.into()));
            Ok(())
        }
        Command::Train(args) => train_cmd::command(&args),
        Command::Sweep(args) => sweep::run(&args),
        Command::Verify(args) => verify::run(&args),
        Command::Eval(args) => train_cmd::eval_command(&args),
        Command::Bench { json, reps } => bench::run(json, reps),
        Command::Optimal(args) => cmd_baseline::optimal(args),
        Command::Simulate(args) => cmd_baseline::simulate(args),
        Command::Reproduce(args) => reproduce::run(args),
        Command::Pool(args) => pool::run(&args),
        Command::Budgets(args) => budgets::run(&args),
        Command::Jobs(args) => slurm::jobs_command(&args),
        Command::Shm(c) => shm_tools::run_command(c),
        Command::TrainWorker(a) => mp::run_worker(a),
    }
}

/// The exit code of a failed command: 128 + signal when a signal stopped it, else 1.
fn exit_code(e: &anyhow::Error) -> u8 {
    let signal = e
        .downcast_ref::<rundir::Interrupted>()
        .map(|i| i.signal)
        .or_else(|| e.downcast_ref::<scheduler::SweepInterrupted>().map(|i| i.signal));
    signal.map_or(1, rundir::exit_code_for)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(exit_code(&e))
        }
    }
}
