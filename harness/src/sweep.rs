//! `pireward sweep`: a grid of configuration values × seeds, run as child processes (`jobs.rs`),
//! summarised as `sweep.csv` (one row per run) and `sweep.md` (one row per combination, median
//! and min–max over seeds, sorted by the selection rule fixed before searching: best median
//! final base episodic reward, ties broken by the best policy's).

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{anyhow, bail, Result};
use pireward::{EnvKind, RewardKind};

use crate::jobs::{self, Job, Outcome};
use crate::train_cmd::{RunSpec, Summary};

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

pub struct SweepArgs {
    pub env: EnvKind,
    pub reward: RewardKind,
    pub seeds: u64,
    pub axes: Vec<Axis>,
    pub jobs: usize,
    pub out: PathBuf,
    pub config: Option<PathBuf>,
    pub episodes: Option<u64>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn min_max(v: &[f64]) -> (f64, f64) {
    v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| (lo.min(x), hi.max(x)))
}

pub fn run(a: SweepArgs) -> Result<()> {
    let combos = combinations(&a.axes);
    let mut list = Vec::new();
    for combo in &combos {
        let sets: Vec<String> = combo.iter().map(|(k, v)| format!("{k}={v}")).collect();
        // Resolve here, so a bad key or value is refused before anything runs.
        let mut cfg = crate::config::load(a.env, a.config.as_deref(), &sets)
            .map_err(|e| anyhow!("--set {}: {e:#}", sets.join(" --set ")))?;
        if let Some(e) = a.episodes {
            cfg.train.episodes = e;
            cfg.validate().map_err(|e| anyhow!("--episodes: {e}"))?;
        }
        for seed in 0..a.seeds {
            let out = a.out.join("runs").join(format!("{}-seed{seed}", dir_name(combo)));
            let spec = RunSpec { cfg: cfg.clone(), kind: a.reward, seed, out: out.clone() };
            list.push((
                combo.clone(),
                Job {
                    env: a.env,
                    reward: a.reward,
                    seed,
                    out,
                    config: a.config.clone(),
                    sets: sets.clone(),
                    episodes: a.episodes,
                    config_hash: crate::checkpoint::hex(&spec.config_hash()),
                },
            ));
        }
    }
    std::fs::create_dir_all(&a.out)?;
    let bar = indicatif::ProgressBar::new(list.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("sweep [{bar:30}] {pos}/{len} runs {elapsed_precise} eta {eta} {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let jobs_only: Vec<Job> = list.iter().map(|(_, j)| j.clone()).collect();
    let mut skipped = 0;
    let outcomes = jobs::run_all(&jobs_only, a.jobs, |i, o| {
        bar.inc(1);
        match o {
            Outcome::Skipped(_) => skipped += 1,
            Outcome::Trained(s) => {
                bar.set_message(format!("{}: final {:.3}", jobs_only[i].out.display(), s.episodic_reward))
            }
            Outcome::Failed(e) => bar.println(format!("failed: {e}")),
        }
    });
    bar.finish();
    let mut failures = Vec::new();
    let mut rows: Vec<Row> = Vec::new();
    for ((combo, job), o) in list.iter().zip(outcomes) {
        match o {
            Outcome::Skipped(s) | Outcome::Trained(s) => rows.push((combo.clone(), job.seed, s)),
            Outcome::Failed(e) => failures.push(e),
        }
    }
    write_outputs(&a, &combos, &rows)?;
    eprintln!(
        "sweep: {} runs ({} already complete), {} failed; wrote {}/sweep.csv and sweep.md",
        list.len(),
        skipped,
        failures.len(),
        a.out.display()
    );
    if !failures.is_empty() {
        bail!("{} run(s) failed:\n{}", failures.len(), failures.join("\n"));
    }
    Ok(())
}

fn write_outputs(a: &SweepArgs, combos: &[Combo], rows: &[Row]) -> Result<()> {
    let keys: Vec<&str> = a.axes.iter().map(|x| x.key.as_str()).collect();
    let mut csv = String::new();
    for k in &keys {
        write!(csv, "{k},").ok();
    }
    csv.push_str("seed,final_episodic_reward,best_episodic_reward,final_steady_state_error,best_steady_state_error,final_rate_peak,best_episode,wall_seconds\n");
    for (combo, seed, s) in rows {
        for (_, v) in combo {
            write!(csv, "\"{v}\",").ok();
        }
        let best = s.best.unwrap_or(pireward::Metrics {
            steady_state_error: f64::NAN,
            steady_state_error_tail: f64::NAN,
            episodic_reward: f64::NAN,
            training_return: f64::NAN,
            rate_peak: f64::NAN,
            rate_rms: f64::NAN,
        });
        writeln!(
            csv,
            "{seed},{:e},{:e},{:e},{:e},{:e},{},{:.3}",
            s.episodic_reward,
            best.episodic_reward,
            s.steady_state_error,
            best.steady_state_error,
            s.rate_peak,
            s.best_episode.map(|e| e.to_string()).unwrap_or_default(),
            s.wall_seconds
        )
        .ok();
    }
    std::fs::write(a.out.join("sweep.csv"), csv)?;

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
        let fin: Vec<f64> = runs.iter().map(|s| s.episodic_reward).collect();
        let best: Vec<f64> = runs.iter().map(|s| s.best.map_or(f64::NEG_INFINITY, |b| b.episodic_reward)).collect();
        aggs.push(Agg {
            name: if combo.is_empty() {
                "(defaults)".into()
            } else {
                combo.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(" ")
            },
            n: runs.len(),
            final_med: median(fin.clone()),
            final_mm: min_max(&fin),
            best_med: median(best.clone()),
            best_mm: min_max(&best),
            sse_med: median(runs.iter().map(|s| s.steady_state_error).collect()),
            best_sse_med: median(runs.iter().map(|s| s.best.map_or(f64::NAN, |b| b.steady_state_error)).collect()),
        });
    }
    aggs.sort_by(|x, y| y.final_med.total_cmp(&x.final_med).then(y.best_med.total_cmp(&x.best_med)));
    let mut md = format!(
        "# sweep: {} {}, seeds 0..{}\n\nSorted by the selection rule: median final base episodic reward (higher is better), ties by the best policy's.\n\n",
        a.env.name(),
        a.reward.name(),
        a.seeds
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
    std::fs::write(a.out.join("sweep.md"), md)?;
    Ok(())
}
