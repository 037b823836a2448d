//! `pireward sweep`: a grid of configuration values × seeds, run as child processes (`scheduler`),
//! summarised as `sweep.csv` (one row per run) and `sweep.md` (one row per combination, median
//! and min–max over seeds, sorted by the selection rule fixed before searching: best median
//! final base episodic reward, ties broken by the best policy's).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use pireward::{EnvKind, Metrics, RewardKind};

use crate::cli::{self, Budget, SweepArgs};
use crate::config::Source;
use crate::results::{median, min_max};
use crate::rundir::{self, RunSpec, Summary};
use crate::scheduler::{self, Job, Outcome, Plan, TrainCommand};
use crate::slurm;

/// One combination of the grid: `(key, value)` per axis.
type Combo = Vec<(String, String)>;

/// A finished run: its combination, seed and summary.
type Row = (Combo, u64, Summary);

/// One `--set KEY=V1,V2,...` axis of the grid.
#[derive(Clone, Debug)]
pub struct Axis {
    pub key: String,
    pub values: Vec<String>,
}

/// Split `V1,V2,...` at commas outside brackets, so `ddpg.hidden=[64,64],[128,128]` has two values.
fn split_values(s: &str) -> Vec<String> {
    let mut out = Vec::new();
    let (mut depth, mut cur) = (0i32, String::new());
    for c in s.chars() {
        match c {
            '[' | '{' => depth += 1,
            ']' | '}' => depth -= 1,
            ',' if depth == 0 => {
                out.push(cur.trim().to_string());
                cur.clear();
                continue;
            }
            _ => {}
        }
        cur.push(c);
    }
    out.push(cur.trim().to_string());
    out
}

pub fn parse_axis(arg: &str) -> Result<Axis> {
    let (key, vals) = arg.split_once('=').ok_or_else(|| anyhow!("--set `{arg}`: expected KEY=V1,V2,..."))?;
    let values = split_values(vals);
    if values.iter().any(|v| v.is_empty()) {
        bail!("--set `{arg}`: empty value in the list");
    }
    Ok(Axis { key: key.trim().to_string(), values })
}

/// Every combination, the first axis varying slowest.
fn combinations(axes: &[Axis]) -> Vec<Combo> {
    let mut combos = vec![vec![]];
    for a in axes {
        combos = combos
            .into_iter()
            .flat_map(|c| {
                a.values.iter().map(move |v| {
                    let mut c = c.clone();
                    c.push((a.key.clone(), v.clone()));
                    c
                })
            })
            .collect();
    }
    combos
}

fn dir_name(combo: &[(String, String)]) -> String {
    if combo.is_empty() {
        return "defaults".into();
    }
    combo
        .iter()
        .map(|(k, v)| format!("{}={}", k, v))
        .collect::<Vec<_>>()
        .join(",")
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || "=.,-+_".contains(c) { c } else { '_' })
        .collect()
}

/// A resolved sweep: the model, the variant, the seeds and the grid.
struct Sweep<'a> {
    env: EnvKind,
    reward: RewardKind,
    seeds: std::ops::Range<u64>,
    axes: Vec<Axis>,
    out: &'a Path,
}

/// `pireward sweep`.
pub fn run(a: &SweepArgs) -> Result<()> {
    a.backend.check()?;
    let axes = a.set.iter().map(|x| parse_axis(x)).collect::<Result<Vec<_>>>()?;
    let Some(end) = a.first_seed.checked_add(a.seeds) else {
        bail!("--first-seed {} with --seeds {} passes the largest seed, {}", a.first_seed, a.seeds, u64::MAX);
    };
    let sw = Sweep { env: a.env.into(), reward: a.reward.into(), seeds: a.first_seed..end, axes, out: &a.out };
    let source = Source::file_or_default(sw.env, a.config.as_deref());
    let combos = combinations(&sw.axes);
    let mut plan = Plan::new()?;
    let mut cells = Vec::new();
    for combo in &combos {
        let sets: Vec<String> = combo.iter().map(|(k, v)| format!("{k}={v}")).collect();
        // Resolve here, so a bad key or value is refused before anything runs.
        let cfg = cli::resolve(sw.env, &source, &sets, Budget { env_steps: a.env_steps, envs: None })
            .map_err(|e| anyhow!("--set {}: {e:#}", sets.join(" --set ")))?;
        for seed in sw.seeds.clone() {
            let name = format!("{}-seed{seed}", dir_name(combo));
            let dir = sw.out.join("runs").join(&name);
            let spec = RunSpec::new(cfg.clone(), sw.reward, seed, dir.clone());
            let cmd = TrainCommand {
                env: sw.env,
                reward: sw.reward,
                seed,
                dir: dir.clone(),
                config: a.config.clone(),
                sets: sets.clone(),
                env_steps: a.env_steps,
                workers: None,
            };
            plan.jobs.push(Job::train(name.clone(), &spec, &cmd, sw.out.join("logs").join(format!("{name}.log")))?);
            cells.push((combo.clone(), seed));
        }
    }
    let Some(report) = slurm::run_plan(sw.out, &plan, &a.backend, cli::jobs_or_cores(a.jobs), "sweep", 1)? else {
        return Ok(()); // the runs were left to run elsewhere; a later call writes the results
    };
    let mut failures = report.failures();
    let mut rows: Vec<Row> = Vec::new();
    for (((combo, seed), job), o) in cells.into_iter().zip(&plan.jobs).zip(&report.outcomes) {
        if matches!(o, Outcome::Skipped | Outcome::Done) {
            match rundir::read_summary(&job.dir) {
                Ok(s) => rows.push((combo, seed, s)),
                Err(e) => failures.push(format!("{e:#}")),
            }
        }
    }
    write_outputs(&sw, &combos, &rows)?;
    eprintln!(
        "sweep: {} runs ({} already complete), {} failed; wrote {}/sweep.csv and sweep.md",
        plan.jobs.len(),
        report.skipped(),
        failures.len(),
        sw.out.display()
    );
    if let Some(signal) = report.interrupted {
        let done = rows.len();
        return Err(scheduler::SweepInterrupted { signal, done, total: plan.jobs.len() }.into());
    }
    if !failures.is_empty() {
        bail!("{} run(s) failed:\n{}", failures.len(), failures.join("\n"));
    }
    Ok(())
}

/// The columns of `sweep.csv` after the grid's keys.
const SWEEP_COLUMNS: [&str; 10] = [
    "seed",
    "final_episodic_reward",
    "best_episodic_reward",
    "final_steady_state_error",
    "best_steady_state_error",
    "final_rate_peak",
    "best_episode",
    "wall_seconds",
    // Every run has the same step budget; these are the steps taken and the episodes they made.
    "env_steps",
    "episodes",
];

fn write_outputs(a: &Sweep, combos: &[Combo], rows: &[Row]) -> Result<()> {
    let path = a.out.join("sweep.csv");
    let write = || -> Result<()> {
        let mut w = csv::WriterBuilder::new().has_headers(false).from_path(&path)?;
        w.write_record(a.axes.iter().map(|x| x.key.as_str()).chain(SWEEP_COLUMNS))?;
        for (combo, seed, s) in rows {
            let best = s.best.unwrap_or(Metrics::NAN);
            let values: Vec<&str> = combo.iter().map(|(_, v)| v.as_str()).collect();
            w.serialize((
                values,
                seed,
                s.metrics.episodic_reward,
                best.episodic_reward,
                s.metrics.steady_state_error,
                best.steady_state_error,
                s.metrics.rate_peak,
                s.best_episode,
                s.wall_seconds,
                s.env_steps,
                s.episodes,
            ))?;
        }
        w.flush()?;
        Ok(())
    };
    write().with_context(|| format!("cannot write {}", path.display()))?;

    struct Agg {
        name: String,
        n: usize,
        final_med: f64,
        final_mm: (f64, f64),
        best_med: f64,
        best_mm: (f64, f64),
        sse_med: f64,
        best_sse_med: f64,
    }
    let mut aggs = Vec::new();
    for combo in combos {
        let runs: Vec<&Summary> = rows.iter().filter(|(c, _, _)| c == combo).map(|(_, _, s)| s).collect();
        if runs.is_empty() {
            continue;
        }
        let fin: Vec<f64> = runs.iter().map(|s| s.metrics.episodic_reward).collect();
        let best: Vec<f64> = runs.iter().map(|s| s.best.map_or(f64::NEG_INFINITY, |b| b.episodic_reward)).collect();
        aggs.push(Agg {
            name: if combo.is_empty() {
                "(defaults)".into()
            } else {
                combo.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(" ")
            },
            n: runs.len(),
            final_med: median(&fin),
            final_mm: min_max(&fin),
            best_med: median(&best),
            best_mm: min_max(&best),
            sse_med: median(&runs.iter().map(|s| s.metrics.steady_state_error).collect::<Vec<_>>()),
            best_sse_med: median(
                &runs.iter().map(|s| s.best.map_or(f64::NAN, |b| b.steady_state_error)).collect::<Vec<_>>(),
            ),
        });
    }
    aggs.sort_by(|x, y| y.final_med.total_cmp(&x.final_med).then(y.best_med.total_cmp(&x.best_med)));
    let mut md = format!(
        "# sweep: {} {}, seeds {}..{}\n\nSorted by the selection rule: median final base episodic reward (higher is better), ties by the best policy's.\n\n",
        a.env.name(),
        a.reward.name(),
        a.seeds.start,
        a.seeds.end
    );
    md.push_str("| combination | seeds | final reward: median [min, max] | best reward: median [min, max] | final sse (median) | best sse (median) |\n|---|---|---|---|---|---|\n");
    for g in &aggs {
        writeln!(
            md,
            "| {} | {} | {:.3} [{:.3}, {:.3}] | {:.3} [{:.3}, {:.3}] | {:.2e} | {:.2e} |",
            g.name,
            g.n,
            g.final_med,
            g.final_mm.0,
            g.final_mm.1,
            g.best_med,
            g.best_mm.0,
            g.best_mm.1,
            g.sse_med,
            g.best_sse_med
        )
        .ok();
    }
    std::fs::write(a.out.join("sweep.md"), md).with_context(|| format!("cannot write {}/sweep.md", a.out.display()))?;
    Ok(())
}
