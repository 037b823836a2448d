//! `pireward reproduce`: the paper's whole experiment in one command. It solves the optimal
//! baseline, trains every reward variant (and the rival method IASA, docs/spec.md §12, unless
//! `--no-iasa`) on every selected model for seeds `F..F+S-1` (`--first-seed F`, default 0) as child
//! `pireward train` processes (`J` at a time, so a crash stays contained and every run is
//! bit-identical to running it alone), then writes `report.md`, `table.csv`, `learning.csv` and the figures.
//!
//! Re-running is cheap and safe: a run directory whose `summary.json` carries this sweep's
//! config hash and episode count is skipped, one with only a checkpoint is resumed, and one that
//! holds a different configuration is refused before anything starts (`scheduler::decide`). The
//! runs run on the backend `--backend` names (`slurm::run_plan`: here, or as a Slurm job array),
//! and the plan is also written as `jobs.tsv` (run directory, command line).

use std::fs;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use pireward::{optimal, Env, EnvKind, RewardKind};
use serde_json::json;

use crate::cli::{self, Budget, ReproduceArgs};
use crate::config::Source;
use crate::results::{self, OptimalData, RunData, SweepData, SweepTiming};
use crate::rundir::RunSpec;
use crate::scheduler::{self, Job, Plan, TrainCommand};
use crate::{config, output, report, slurm};

pub fn run_name(env: EnvKind, kind: RewardKind, seed: u64) -> String {
    format!("{}-{}-seed{seed}", env.name(), kind.name())
}

/// `pireward reproduce`.
pub fn run(args: ReproduceArgs) -> Result<()> {
    let started = Instant::now();
    args.backend.check()?;
    if args.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let Some(end) = args.first_seed.checked_add(args.seeds) else {
        bail!("--first-seed {} with --seeds {} passes the largest seed, {}", args.first_seed, args.seeds, u64::MAX);
    };
    let seeds = args.first_seed..end;
    args.check_prefixes()?;
    let jobs = cli::jobs_or_cores(args.jobs);
    let out = &args.out;
    let budget = Budget { env_steps: args.env_steps, envs: None };
    let mut configs = Vec::new();
    for env in args.env.envs() {
        configs.push((env, cli::resolve(env, &Source::Default(env), &args.overrides_for(env), budget)?));
    }
    for sub in ["runs", "logs", "optimal", "figures"] {
        fs::create_dir_all(out.join(sub)).with_context(|| format!("cannot create {}", out.join(sub).display()))?;
    }

    // Plan every run first, so a foreign directory stops the sweep before anything starts.
    let mut plan = Plan::new()?;
    let mut refusals = Vec::new();
    for (env, cfg) in &configs {
        for kind in args.methods() {
            for seed in seeds.clone() {
                let name = run_name(*env, kind, seed);
                let dir = out.join("runs").join(&name);
                let spec = RunSpec::new(cfg.clone(), kind, seed, dir.clone());
                let cmd = TrainCommand {
                    env: *env,
                    reward: kind,
                    seed,
                    dir,
                    config: None,
                    sets: args.overrides_for(*env),
                    env_steps: Some(cfg.train.env_steps),
                    workers: args.workers,
                };
                match Job::train(name.clone(), &spec, &cmd, out.join("logs").join(format!("{name}.log"))) {
                    Ok(job) => plan.jobs.push(job),
                    Err(e) => refusals.push(format!("{e:#}")),
                }
            }
        }
    }
    if !refusals.is_empty() {
        bail!("{}", refusals.join("\n"));
    }

    // The optimal baseline, and the optimum under each PI objective (rows IPO-pi1, IPO-pi2):
    // deterministic and about a second per problem.
    let mut optimal_data = Vec::new();
    for (env_kind, cfg) in &configs {
        let env = Env::from_config(cfg)?;
        for kind in RewardKind::ALL {
            let sol = optimal::solve(cfg, kind)
                .with_context(|| format!("optimal baseline for {} {}", env_kind.name(), kind.name()))?;
            let dir = out.join("optimal").join(format!("{}-{}", env_kind.name(), kind.name()));
            fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
            fs::write(dir.join("config.toml"), config::to_text(cfg))
                .with_context(|| format!("cannot write {}/config.toml", dir.display()))?;
            output::write_trajectory_csv(&dir.join("trajectory.csv"), &env, &sol.trajectory)?;
            output::write_actions(&dir.join("actions.csv"), &sol.actions)?;
            let mut metrics = json!({
                "env": env_kind.name(), "reward": kind.name(), "iterations": sol.iterations, "converged": sol.converged,
            });
            output::add_metrics(&mut metrics, &sol.metrics);
            output::write_json(&dir.join("metrics.json"), &metrics)?;
            optimal_data.push(OptimalData {
                env: *env_kind,
                kind,
                metrics: sol.metrics,
                converged: sol.converged,
                traj: results::Series::from_trajectory(&env, &sol.trajectory),
            });
        }
    }

    let cpus = 1 + args.workers.unwrap_or(0);
    let Some(report) = slurm::run_plan(out, &plan, &args.backend, jobs, "reproduce", cpus)? else {
        return Ok(()); // the runs were left to run elsewhere; a later call writes the results
    };
    let (trained, resumed) = report.started(&plan);
    let timing = SweepTiming {
        wall_seconds: 0.0,
        trained,
        resumed,
        skipped: report.skipped(),
        failed: report.failures(),
        interrupted: report.interrupted.is_some(),
    };

    // Collect whatever is complete (a failed run is listed as missing) and write the outputs.
    let mut runs = Vec::new();
    let mut missing = Vec::new();
    for (env, cfg) in &configs {
        for kind in args.methods() {
            for seed in seeds.clone() {
                let name = run_name(*env, kind, seed);
                match RunData::load(*env, kind, seed, &out.join("runs").join(&name), cfg.train.env_steps) {
                    Ok(r) => runs.push(r),
                    Err(e) => missing.push(format!("{name}: {e:#}")),
                }
            }
        }
    }
    let sweep = SweepData {
        seeds: seeds.clone(),
        jobs,
        configs: configs.clone(),
        overrides: args.set.clone(),
        runs,
        optimal: optimal_data,
        missing: missing.clone(),
        timing: SweepTiming { wall_seconds: started.elapsed().as_secs_f64(), ..timing.clone() },
        ablations: results::load_ablations(&out.join("ablations"))?,
    };
    let ablations = report::ablation_table(&sweep);
    let figures = crate::figures::write_all(&sweep, &ablations, &out.join("figures"))?;
    report::write_table_csv(&sweep, &out.join("table.csv"))?;
    report::write_learning_csv(&sweep, &out.join("learning.csv"))?;
    if !sweep.ablations.is_empty() {
        report::write_ablations_csv(&ablations, &out.join("ablations.csv"))?;
    }
    report::write_report(&sweep, &figures, &ablations, &out.join("report.md"))?;
    eprintln!(
        "reproduce: {} runs ({} trained, {} resumed, {} skipped, {} failed) in {:.1} s; report {}",
        plan.jobs.len(),
        timing.trained,
        timing.resumed,
        timing.skipped,
        timing.failed.len(),
        sweep.timing.wall_seconds,
        out.join("report.md").display()
    );
    if let Some(signal) = report.interrupted {
        return Err(scheduler::SweepInterrupted { signal, done: sweep.runs.len(), total: plan.jobs.len() }.into());
    }
    if !timing.failed.is_empty() {
        bail!("{} run(s) failed:\n{}", timing.failed.len(), timing.failed.join("\n"));
    }
    if !missing.is_empty() {
        bail!("{} run(s) have no usable results:\n{}", missing.len(), missing.join("\n"));
    }
    Ok(())
}
