//! `pireward pool`: one report from the `table.csv` files of several sweeps of the same cells —
//! seed sets trained in different sessions, on different machines or cluster nodes, whose run
//! directories need not exist any more. A table row holds what the verdicts need (each run's
//! final and best metrics, its config hash, budget and `params_digest`), so the pooled verdicts,
//! tables and per-seed values are computed exactly as `reproduce` computes them from run
//! directories (the same functions of `report`); what needs the curves or trajectories (the
//! learning table, the time-series and learning figures, the recipe selection) is left out; the
//! per-seed dot plots, which need only metrics, are drawn.
//!
//! Pooling is refused where it would mix different experiments: every row's `config_hash` must
//! be the one recomputed from the built-in configuration at the row's step budget with the
//! `--set` overrides the runs were trained with (the hash covers the seed, so it differs from
//! run to run and must be recomputed, not compared), one model and method must have one step
//! budget, a seed present in two tables must have the same `params_digest` and metrics in both
//! (it is then counted once), and the optimal baseline's rows must agree. Every refusal names
//! the file and line.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use pireward::{Config, EnvKind, Metrics, RewardKind};

use crate::cli::{self, Budget, PoolArgs};
use crate::config::Source;
use crate::results::{OptimalData, RunData, Series, SweepData, SweepTiming};
use crate::rundir::{RunSpec, Summary};
use crate::{figures, report};

/// Where a row came from, for the messages.
#[derive(Clone, Debug)]
struct Origin {
    file: PathBuf,
    line: u64,
}

impl std::fmt::Display for Origin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: line {}", self.file.display(), self.line)
    }
}

/// One training run's row.
#[derive(Clone, Debug)]
struct RunRow {
    env: EnvKind,
    kind: RewardKind,
    seed: u64,
    config_hash: String,
    budget: u64,
    summary: Summary,
    origin: Origin,
}

impl RunRow {
    /// `lane qua seed 70`, as the messages name a run.
    fn name(&self) -> String {
        format!("{} {} seed {}", self.env.name(), self.kind.name(), self.seed)
    }
}

/// One table file as read.
#[derive(Clone, Debug)]
pub struct TableFile {
    pub path: PathBuf,
    pub runs: usize,
    pub optimal: usize,
}

/// The pooled cells, ready for the report's functions.
pub struct Pooled {
    pub sweep: SweepData,
    pub files: Vec<TableFile>,
    /// Rows found in more than one table (same seed, digest and metrics), counted once.
    pub duplicates: usize,
}

/// A row's cells by column name.
struct Row<'a> {
    header: &'a csv::StringRecord,
    record: &'a csv::StringRecord,
    origin: &'a Origin,
}

impl Row<'_> {
    /// The cell of `column` (empty where the record is short).
    fn get(&self, column: &str) -> &str {
        let i = self.header.iter().position(|h| h == column).expect("the header was checked");
        self.record.get(i).unwrap_or("")
    }

    fn number<T: std::str::FromStr>(&self, column: &str) -> Result<Option<T>> {
        let v = self.get(column);
        if v.is_empty() {
            return Ok(None);
        }
        match v.parse::<T>() {
            Ok(x) => Ok(Some(x)),
            Err(_) => bail!("{}: column `{column}`: `{v}` is not a number", self.origin),
        }
    }

    fn required<T: std::str::FromStr>(&self, column: &str) -> Result<T> {
        self.number(column)?.with_context(|| format!("{}: column `{column}` is empty", self.origin))
    }

    /// The eight metrics with a column prefix (`final_` or `best_`), or none if all are empty.
    fn metrics(&self, prefix: &str) -> Result<Option<Metrics>> {
        let mut v = [0.0; Metrics::COUNT];
        let mut present = 0;
        for (x, name) in v.iter_mut().zip(Metrics::NAMES) {
            if let Some(n) = self.number::<f64>(&format!("{prefix}{name}"))? {
                *x = n;
                present += 1;
            }
        }
        match present {
            0 => Ok(None),
            Metrics::COUNT => Ok(Some(Metrics::from_values(v))),
            _ => bail!("{}: some `{prefix}*` columns are empty and others are not", self.origin),
        }
    }
}

fn parse_env(name: &str, origin: &Origin) -> Result<EnvKind> {
    match name {
        "acc" => Ok(EnvKind::Acc),
        "lane" => Ok(EnvKind::Lane),
        _ => bail!("{origin}: column `env`: `{name}` is not a model (acc, lane)"),
    }
}

fn parse_kind(name: &str, origin: &Origin) -> Result<RewardKind> {
    RewardKind::parse(name).with_context(|| {
        let known: Vec<&str> = RewardKind::METHODS.iter().map(|k| k.name()).collect();
        format!("{origin}: column `method`: `{name}` is not a method ({})", known.join(", "))
    })
}

/// The optimal baseline's rows of a table, each with where it came from.
type OptimalRows = Vec<(OptimalData, Origin)>;

/// Read one `table.csv` into run rows and optimal rows.
fn read_table(path: &Path) -> Result<(Vec<RunRow>, OptimalRows)> {
    let text = fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut reader = csv::ReaderBuilder::new().has_headers(true).from_reader(text.as_bytes());
    let header = reader.headers().with_context(|| format!("{}: not a CSV file", path.display()))?.clone();
    let expected = report::table_header();
    if header.len() != expected.len() || header.iter().zip(&expected).any(|(a, b)| a != b) {
        let at = header.iter().zip(&expected).position(|(a, b)| a != b).unwrap_or(header.len().min(expected.len()));
        bail!(
            "{}: line 1: not a table.csv of `pireward reproduce` (column {}: `{}` where `{}` was expected)",
            path.display(),
            at + 1,
            header.get(at).unwrap_or("(none)"),
            expected.get(at).map_or("(none)", |s| s.as_str())
        );
    }
    let (mut runs, mut optimal) = (Vec::new(), Vec::new());
    for record in reader.records() {
        let record = record.with_context(|| format!("{}: not a well-formed CSV file", path.display()))?;
        let line = record.position().map_or(0, |p| p.line());
        let origin = Origin { file: path.to_path_buf(), line };
        let row = Row { header: &header, record: &record, origin: &origin };
        let env = parse_env(row.get("env"), &origin)?;
        let method = row.get("method");
        if let Some(name) = method.strip_prefix("optimal-") {
            let kind = parse_kind(name, &origin)?;
            let metrics = row
                .metrics("final_")?
                .with_context(|| format!("{origin}: the optimum's `final_*` columns are empty"))?;
            // `converged` is not in the table; the report prints it only in the section the
            // pooled report leaves out.
            optimal.push((OptimalData { env, kind, metrics, converged: true, traj: Series::default() }, origin));
            continue;
        }
        let kind = parse_kind(method, &origin)?;
        let seed: u64 = row.required("seed")?;
        let metrics = row.metrics("final_")?.with_context(|| format!("{origin}: the `final_*` columns are empty"))?;
        let config_hash = row.get("config_hash").to_string();
        let budget: u64 = row.required("env_steps_budget")?;
        let summary = Summary {
            env: env.name().into(),
            reward: kind.name().into(),
            learner: String::new(),
            seed,
            episodes: row.required("episodes")?,
            env_steps_budget: budget,
            env_steps: row.required("env_steps")?,
            updates: 0,
            rounds: 0,
            metrics,
            best_episode: row.number("best_episode")?,
            best: row.metrics("best_")?,
            average: None,
            params_digest: row.get("params_digest").to_string(),
            curve_digest: String::new(),
            config_hash: config_hash.clone(),
            wall_seconds: row.required("wall_seconds")?,
            updates_per_second: 0.0,
        };
        runs.push(RunRow { env, kind, seed, config_hash, budget, summary, origin });
    }
    Ok((runs, optimal))
}

/// The same numbers, bit for bit (NaN equal to NaN).
fn same_metrics(a: &Metrics, b: &Metrics) -> bool {
    a.values().iter().zip(b.values()).all(|(x, y)| x.to_bits() == y.to_bits())
}

fn same_run(a: &Summary, b: &Summary) -> bool {
    a.params_digest == b.params_digest
        && same_metrics(&a.metrics, &b.metrics)
        && match (&a.best, &b.best) {
            (Some(x), Some(y)) => same_metrics(x, y),
            (None, None) => true,
            _ => false,
        }
        && a.best_episode == b.best_episode
}

/// A sortable key of a model and method: models as `reproduce` orders them (ACC first), methods
/// as `RewardKind::METHODS` does.
fn order(env: EnvKind, kind: RewardKind) -> (u8, usize) {
    let e = match env {
        EnvKind::Acc => 0,
        EnvKind::Lane => 1,
    };
    (e, RewardKind::METHODS.iter().position(|k| *k == kind).unwrap_or(usize::MAX))
}

/// The built-in configuration of `env` with `set` and `budget`, resolved once per model and
/// budget.
fn resolved<'c>(
    cache: &'c mut BTreeMap<(u8, u64), Config>,
    env: EnvKind,
    budget: u64,
    set: &[String],
) -> Result<&'c Config> {
    let key = (order(env, RewardKind::Qua).0, budget);
    match cache.entry(key) {
        std::collections::btree_map::Entry::Occupied(e) => Ok(e.into_mut()),
        std::collections::btree_map::Entry::Vacant(e) => {
            let b = Budget { env_steps: Some(budget), envs: None };
            Ok(e.insert(cli::resolve(env, &Source::Default(env), &cli::model_overrides(env, set), b)?))
        }
    }
}

/// Every table's rows, read and checked: each run's `config_hash` recomputed, the optimum's rows
/// agreeing across tables.
struct Checked {
    files: Vec<TableFile>,
    runs: Vec<RunRow>,
    optimal: OptimalRows,
    configs: BTreeMap<(u8, u64), Config>,
}

/// Read every table and check its rows; `set` are the overrides the runs were trained with.
fn read_checked(paths: &[PathBuf], set: &[String]) -> Result<Checked> {
    if paths.is_empty() {
        bail!("no table.csv given");
    }
    cli::check_model_prefixes(set)?;
    let mut checked = Checked { files: Vec::new(), runs: Vec::new(), optimal: Vec::new(), configs: BTreeMap::new() };
    for path in paths {
        let (rows, opts) = read_table(path)?;
        checked.files.push(TableFile { path: path.clone(), runs: rows.len(), optimal: opts.len() });
        for (o, origin) in opts {
            match checked.optimal.iter().find(|(p, _)| p.env == o.env && p.kind == o.kind) {
                Some((p, first)) if !same_metrics(&p.metrics, &o.metrics) => bail!(
                    "{origin}: the optimum {}-{} differs from {first}'s; the optimal baseline is deterministic, so these tables come from different code or configurations",
                    o.env.name(),
                    o.kind.name()
                ),
                Some(_) => {}
                None => checked.optimal.push((o, origin)),
            }
        }
        for r in rows {
            // The config hash a run of the built-in configuration (with `set` and its budget) has.
            let cfg = resolved(&mut checked.configs, r.env, r.budget, set)?.clone();
            let expected = RunSpec::new(cfg, r.kind, r.seed, PathBuf::new()).config_hash_hex();
            if r.config_hash != expected {
                let with = if set.is_empty() { String::new() } else { format!(" and --set {}", set.join(" --set ")) };
                bail!(
                    "{}: {}: config_hash {} is not that of the built-in configuration with train.env_steps={}{with} ({expected}): the run was trained with other settings; pass them with --set as to `reproduce`",
                    r.origin,
                    r.name(),
                    r.config_hash,
                    r.budget
                );
            }
            checked.runs.push(r);
        }
    }
    if checked.runs.is_empty() {
        bail!("the tables hold no training runs");
    }
    Ok(checked)
}

/// Pool checked rows into one sweep (and the number of rows counted once as duplicates): one
/// step budget per model and method, one result per seed.
fn assemble(
    rows: Vec<RunRow>,
    optimal: &OptimalRows,
    configs: &mut BTreeMap<(u8, u64), Config>,
    set: &[String],
) -> Result<(SweepData, usize)> {
    let mut runs: BTreeMap<((u8, usize), u64), RunRow> = BTreeMap::new();
    let mut cells: BTreeMap<(u8, usize), (u64, Origin, EnvKind)> = BTreeMap::new();
    let mut duplicates = 0;
    for r in rows {
        let cell = order(r.env, r.kind);
        match cells.get(&cell) {
            Some((budget, first, _)) if *budget != r.budget => bail!(
                "{}: {} {} was trained to a budget of {} steps, but {first} to {budget}: runs of one method with different budgets are different experiments and are not pooled (`pireward budgets` compares them)",
                r.origin,
                r.env.name(),
                r.kind.name(),
                r.budget
            ),
            Some(_) => {}
            None => {
                cells.insert(cell, (r.budget, r.origin.clone(), r.env));
            }
        }
        let key = (cell, r.seed);
        if let Some(prev) = runs.get(&key) {
            if !same_run(&prev.summary, &r.summary) {
                bail!(
                    "{}: {} has params_digest {} and these metrics, but {} has {} or other metrics: the same run cannot give two results",
                    r.origin,
                    r.name(),
                    r.summary.params_digest,
                    prev.origin,
                    prev.summary.params_digest
                );
            }
            duplicates += 1;
            continue;
        }
        runs.insert(key, r);
    }
    let mut envs: Vec<EnvKind> = runs.values().map(|r| r.env).collect();
    envs.dedup();
    // Each model's configuration as its runs' hashes were checked against (the budget of its
    // first method); only the model and budget are read from it (`SweepData::envs`).
    let configs = envs
        .iter()
        .map(|&env| -> Result<_> {
            let budget = cells.values().find(|v| v.2 == env).map(|v| v.0).expect("a model with runs has a budget");
            Ok((env, resolved(configs, env, budget, set)?.clone()))
        })
        .collect::<Result<Vec<_>>>()?;
    let seeds = runs.keys().map(|k| k.1);
    let range = seeds.clone().min().unwrap_or(0)..seeds.max().map_or(0, |s| s + 1);
    let sweep = SweepData {
        seeds: range,
        jobs: 1,
        configs,
        overrides: Vec::new(),
        runs: runs
            .into_values()
            .map(|r| RunData {
                env: r.env,
                kind: r.kind,
                seed: r.seed,
                summary: r.summary,
                curve: Vec::new(),
                final_traj: Series::default(),
                best_traj: None,
            })
            .collect(),
        optimal: optimal.iter().filter(|(o, _)| envs.contains(&o.env)).map(|(o, _)| o.clone()).collect(),
        missing: Vec::new(),
        timing: SweepTiming {
            wall_seconds: 0.0,
            trained: 0,
            resumed: 0,
            skipped: 0,
            failed: Vec::new(),
            interrupted: false,
        },
        ablations: Vec::new(),
    };
    Ok((sweep, duplicates))
}

/// Read and check every table, and pool their rows; `set` are the overrides the runs were
/// trained with (`reproduce --set`).
pub fn load(paths: &[PathBuf], set: &[String]) -> Result<Pooled> {
    let mut c = read_checked(paths, set)?;
    let (sweep, duplicates) = assemble(c.runs, &c.optimal, &mut c.configs, set)?;
    Ok(Pooled { sweep, files: c.files, duplicates })
}

/// One model at one step budget, pooled from every table's runs at that budget.
pub struct AtBudget {
    pub env: EnvKind,
    pub budget: u64,
    pub sweep: SweepData,
    /// Rows found in more than one table, counted once.
    pub duplicates: usize,
}

/// Read and check every table as [`load`] does, then pool the runs of each model and step
/// budget separately (models in `reproduce`'s order, budgets ascending).
pub fn load_by_budget(paths: &[PathBuf], set: &[String]) -> Result<(Vec<TableFile>, Vec<AtBudget>)> {
    let mut c = read_checked(paths, set)?;
    let mut groups: BTreeMap<(u8, u64), Vec<RunRow>> = BTreeMap::new();
    for r in c.runs {
        groups.entry((order(r.env, r.kind).0, r.budget)).or_default().push(r);
    }
    let mut out = Vec::new();
    for ((_, budget), rows) in groups {
        let env = rows[0].env;
        let (sweep, duplicates) = assemble(rows, &c.optimal, &mut c.configs, set)?;
        out.push(AtBudget { env, budget, sweep, duplicates });
    }
    Ok((c.files, out))
}

/// The report's opening: what was pooled, from where, under which configurations.
fn header(pooled: &Pooled, set: &[String], command: &str) -> String {
    let mut o = String::new();
    let sweep = &pooled.sweep;
    let _ = writeln!(o, "# Pooled report\n");
    let _ = writeln!(
        o,
        "Written by `{command}`; every number below is computed from the `table.csv` files listed here (their pooled rows are in `table.csv` beside this report). Nothing here is written by hand. The verdicts, tables, per-seed dot plots and per-seed values are those `pireward reproduce` computes from run directories; the learning table, the time-series and learning-curve figures, the recipe selection and the wall time need the run directories themselves and are left out.\n"
    );
    let _ = writeln!(o, "- Tables:");
    for f in &pooled.files {
        let _ = writeln!(o, "  - `{}`: {} runs, {} optimum rows", f.path.display(), f.runs, f.optimal);
    }
    if pooled.duplicates > 0 {
        let _ = writeln!(
            o,
            "- {} runs appear in more than one table, with the same `params_digest` and metrics each time; each is counted once.",
            pooled.duplicates
        );
    }
    let with = if set.is_empty() { String::new() } else { format!(" and `--set {}`", set.join(" --set ")) };
    let _ = writeln!(
        o,
        "- Configuration: every run's `config_hash` equals the one recomputed for its method and seed from the built-in configuration at its step budget{with}.\n"
    );
    let _ = writeln!(o, "| Model | Method | seeds | runs | step budget |");
    let _ = writeln!(o, "| --- | --- | --- | --- | --- |");
    for env in sweep.envs() {
        for kind in RewardKind::METHODS {
            let runs = sweep.runs_of(env, kind);
            let Some(first) = runs.first() else { continue };
            let seeds: Vec<u64> = runs.iter().map(|r| r.seed).collect();
            let _ = writeln!(
                o,
                "| {} | {} | {} | {} | {} |",
                crate::results::model_title(env),
                crate::results::method_label(kind),
                report::seed_list(&seeds),
                runs.len(),
                first.summary.env_steps_budget
            );
        }
    }
    o.push('\n');
    o
}

/// `pireward pool`.
pub fn run(args: &PoolArgs) -> Result<()> {
    let pooled = load(&args.tables, &args.set)?;
    fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let table = args.out.join("table.csv");
    report::write_table_csv(&pooled.sweep, &table)?;
    let figures_dir = args.out.join("figures");
    fs::create_dir_all(&figures_dir).with_context(|| format!("cannot create {}", figures_dir.display()))?;
    let figures = pooled
        .sweep
        .envs()
        .map(|env| figures::seed_dots_figure(&pooled.sweep, env, &figures_dir))
        .collect::<Result<Vec<_>>>()?;
    let text = report::pooled_report_text(&pooled.sweep, &figures, &header(&pooled, &args.set, &args.command_line()));
    let path = args.out.join("report.md");
    fs::write(&path, &text).with_context(|| format!("cannot write {}", path.display()))?;
    let mut counts = Vec::new();
    for env in pooled.sweep.envs() {
        for kind in RewardKind::METHODS {
            let n = pooled.sweep.runs_of(env, kind).len();
            if n > 0 {
                counts.push(format!("{} {} {n}", env.name(), kind.name()));
            }
        }
    }
    println!(
        "pooled {} tables ({} duplicate rows counted once): {} runs → {} and {}",
        pooled.files.len(),
        pooled.duplicates,
        counts.join(", "),
        path.display(),
        table.display()
    );
    Ok(())
}
