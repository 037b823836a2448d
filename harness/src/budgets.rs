//! `pireward budgets`: the paper's claims as a function of the step budget. The tables of sweeps
//! at several budgets (seed sets trained in different sessions or on different machines) are
//! read and checked exactly as `pool` checks them (every `config_hash` recomputed at its row's
//! budget, one result per seed); the runs of each model and budget are pooled across tables and
//! each claim is decided on them by the report's own rule (`report::claims`, the same intervals,
//! drawn from the same named bootstrap streams, as a report of those runs prints). Nothing is
//! compared across budgets: each budget's verdicts stand on its own runs, and which seeds they
//! are is listed beside them, since different budgets were often trained on different seeds.
//! Beside the verdicts, a descriptive table of how far each method's final policies slipped from
//! their best evaluation at each budget (slips.csv has each run's value).

use std::fmt::Write as _;
use std::fs;

use anyhow::{Context, Result};
use pireward::{EnvKind, RewardKind};

use crate::cli::BudgetsArgs;
use crate::pool::{self, AtBudget};
use crate::report::{self, Claim, ClaimOf};
use crate::results::{model_title, Policy, RunData};
use crate::stats::{self, Interval};

/// One model at one budget with its claims on both policies.
pub struct Row<'a> {
    pub at: &'a AtBudget,
    /// The model's default budget in environment steps (its built-in configuration's
    /// `train.env_steps`), read once per row.
    pub default_budget: u64,
    pub claims: [(Policy, Vec<Claim>); 2],
    /// How far each method's final policies fell below its best, methods in `reproduce`'s order.
    pub slips: Vec<Slip>,
}

impl Row<'_> {
    /// The budget as a multiple of the model's default (0 if the default were 0).
    pub fn multiple(&self) -> f64 {
        if self.default_budget == 0 {
            0.0
        } else {
            self.at.budget as f64 / self.default_budget as f64
        }
    }

    /// The budget as a multiple of the model's default, as the tables print it (`4×`, `1.5×`;
    /// `—` without a default).
    pub fn multiple_text(&self) -> String {
        if self.default_budget == 0 {
            return "—".into();
        }
        let m = self.multiple();
        if (m - m.round()).abs() < 1e-9 {
            format!("{}×", m.round())
        } else {
            format!("{m:.2}×")
        }
    }

    /// The row's budget as the tables and the summary line name it: `320000 steps (4×)`.
    pub fn budget_label(&self) -> String {
        format!("{} steps ({})", self.at.budget, self.multiple_text())
    }
}

/// Runs whose final policy fell more than this far below its best evaluation [%] are counted.
pub const SLIP_COUNT_PCT: f64 = 10.0;

/// How far one method's final policies fell below their best evaluations at one budget: per
/// run `100 · (best − final) / |best|` of the evaluated episodic reward (≥ 0, since the best
/// evaluation is at least the last one). Descriptive: which method's final policies slipped is
/// what moved the cost half of ACC's pi2 claim from one seed set to the next (docs/recipe.md).
#[derive(Clone, Debug)]
pub struct Slip {
    pub method: RewardKind,
    /// Runs with a best evaluation.
    pub runs: usize,
    /// The median slip [%] with its 95 % bootstrap interval.
    pub median: Option<Interval>,
    /// Runs that slipped more than [`SLIP_COUNT_PCT`].
    pub over: usize,
    /// For a method other than qua: P(slip < qua's slip) with its 95 % interval (the
    /// probability that a run of this method slipped less than one of qua's at this budget).
    pub less_than_qua: Option<Interval>,
}

/// Each run's slip [%] (final against best evaluated episodic reward), in seed order; runs
/// without a best evaluation are left out.
pub fn slip_pcts(at: &AtBudget, method: RewardKind) -> Vec<f64> {
    at.sweep.runs_of(at.env, method).into_iter().filter_map(slip_pct).collect()
}

/// One run's slip [%]; `None` without a best evaluation or when its reward is 0.
fn slip_pct(r: &RunData) -> Option<f64> {
    let best = r.summary.best?.episodic_reward;
    let last = r.summary.metrics.episodic_reward;
    (best != 0.0).then(|| 100.0 * (best - last) / best.abs())
}

/// The slips of every method with runs at this budget.
fn slips(at: &AtBudget) -> Vec<Slip> {
    let qua = slip_pcts(at, RewardKind::Qua);
    RewardKind::METHODS
        .into_iter()
        .filter_map(|method| {
            let xs = slip_pcts(at, method);
            (!xs.is_empty()).then(|| {
                let label = |stat: &str| format!("{}/budget{}/{}/slip/{stat}", at.env.name(), at.budget, method.name());
                Slip {
                    method,
                    runs: xs.len(),
                    median: stats::interval_of(&xs, stats::median, report::REPS, &label("median")),
                    over: xs.iter().filter(|&&x| x > SLIP_COUNT_PCT).count(),
                    less_than_qua: if method == RewardKind::Qua || qua.is_empty() {
                        None
                    } else {
                        stats::improvement_interval(&xs, &qua, stats::Better::Lower, report::REPS, &label("vs_qua"))
                    },
                }
            })
        })
        .collect()
}

/// The claims of every model and budget.
pub fn rows(groups: &[AtBudget]) -> Vec<Row<'_>> {
    groups
        .iter()
        .map(|at| Row {
            at,
            default_budget: report::default_env_steps(at.env),
            claims: [Policy::Final, Policy::Best].map(|p| (p, report::claims(&at.sweep, at.env, p))),
            slips: slips(at),
        })
        .collect()
}

/// `0.84 [0.76, 0.91]`: an interval's estimate and bounds with `decimals` digits, the estimate
/// followed by `unit` (`10.5 % [5.8, 17.4]`); `—` for none.
fn fmt_iv(i: &Option<Interval>, decimals: usize, unit: &str) -> String {
    match i {
        Some(i) => format!("{:.d$}{unit} [{:.d$}, {:.d$}]", i.estimate, i.lo, i.hi, d = decimals),
        None => "—".into(),
    }
}

/// The runs per method of one budget, `qua 30, pi2 30`.
fn runs_text(at: &AtBudget) -> String {
    let parts: Vec<String> = RewardKind::METHODS
        .into_iter()
        .filter_map(|k| {
            let runs = at.sweep.runs_of(at.env, k);
            (!runs.is_empty()).then(|| {
                let seeds: Vec<u64> = runs.iter().map(|r| r.seed).collect();
                format!("{} {} (seeds {})", k.name(), runs.len(), report::seed_list(&seeds))
            })
        })
        .collect();
    parts.join("; ")
}

/// One verdict cell: the verdict in a few words, then the first probability (and the cost for
/// an error claim).
fn cell(c: &Claim) -> String {
    if c.outcome == report::Outcome::NotAssessable {
        return "—".into();
    }
    let [a, b] = &c.comparisons;
    match (c.of, c.cost) {
        (ClaimOf::LowerError(_), Some(cost)) => {
            format!("**{}**<br>{}, {cost:+.1} %", c.outcome.short(), fmt_iv(&a.improvement, 2, ""))
        }
        _ => format!(
            "**{}**<br>peak {}<br>TV {}",
            c.outcome.short(),
            fmt_iv(&a.improvement, 2, ""),
            fmt_iv(&b.improvement, 2, "")
        ),
    }
}

/// budgets.md.
pub fn text(rows: &[Row<'_>], files: &[pool::TableFile], command: &str, figures: &[(EnvKind, String)]) -> String {
    let mut o = String::new();
    let _ = writeln!(o, "# The claims at each step budget\n");
    let _ = writeln!(
        o,
        "Written by `{command}`; every number below is computed from the `table.csv` files listed here. Nothing here is written by hand. Each budget's runs are pooled across the tables (a seed in two tables must have one result, and is counted once), and each claim is decided on them by the rule of `pireward reproduce`'s Verdict section:\n"
    );
    let _ = writeln!(
        o,
        "- a PI variant's \"lower error at little reward cost\" is **reproduced** when the 95 % interval of P(sse_PI < sse_qua) lies above 0.5 and its median episodic reward is within {} % of qua's; **contradicted** when that interval lies below 0.5, **contradicted on the cost** when the interval of P(reward_PI > reward_qua) lies below 0.5 at a median cost above the limit; otherwise **inconclusive**;",
        report::COST_LIMIT_PCT
    );
    let _ = writeln!(o, "- \"abs fluctuates more than qua\" is reproduced when both intervals of P(abs > qua) on the rate's peak after the transient and its total variation lie above 0.5, contradicted when both lie below;");
    let _ = writeln!(o, "- a PI variant \"avoids abs's jerky control\" is reproduced (smoother) when neither interval of P(PI < abs) lies below 0.5 and at least one above, contradicted (jerkier) when neither lies above and at least one below.\n");
    let _ = writeln!(
        o,
        "Each cell gives the verdict and the probabilities it is decided on with their 95 % intervals: for an error claim P(sse < qua's) and the median reward cost against qua (positive: worse; `budgets.csv` has P(reward > qua's) too); for abs against qua P(abs > qua) on the rate's peak after the transient and its total variation (TV); for a PI variant against abs P(PI < abs) on both. The verdicts of different budgets rest on different runs, often on different seeds: the seeds are listed with each budget.\n"
    );
    let _ = writeln!(o, "- Tables:");
    for f in files {
        let _ = writeln!(o, "  - `{}`: {} runs, {} optimum rows", f.path.display(), f.runs, f.optimal);
    }
    o.push('\n');
    let mut envs: Vec<EnvKind> = rows.iter().map(|r| r.at.env).collect();
    envs.dedup();
    for env in envs {
        let of: Vec<&Row> = rows.iter().filter(|r| r.at.env == env).collect();
        let _ = writeln!(o, "## {} (default budget {} steps)\n", model_title(env), of[0].default_budget);
        for (i, policy) in [Policy::Final, Policy::Best].into_iter().enumerate() {
            let _ = writeln!(o, "### {} policies\n", policy.name());
            // Columns: the claims any budget of this model decides.
            let mut keys: Vec<ClaimOf> = Vec::new();
            for r in &of {
                for c in &r.claims[i].1 {
                    if c.outcome != report::Outcome::NotAssessable && !keys.contains(&c.of) {
                        keys.push(c.of);
                    }
                }
            }
            let header: Vec<String> = keys.iter().map(|k| k.key()).collect();
            let _ = writeln!(o, "| budget | {} |", header.join(" | "));
            let _ = writeln!(o, "| --- |{}", " --- |".repeat(keys.len()));
            for r in &of {
                let cells: Vec<String> =
                    keys.iter().map(|k| r.claims[i].1.iter().find(|c| c.of == *k).map_or("—".into(), cell)).collect();
                let _ = writeln!(o, "| {} | {} |", r.budget_label(), cells.join(" | "));
            }
            o.push('\n');
        }
        let _ = writeln!(o, "Runs at each budget:\n");
        for r in &of {
            let dup = if r.at.duplicates > 0 {
                format!(" ({} rows in more than one table, counted once)", r.at.duplicates)
            } else {
                String::new()
            };
            let _ = writeln!(o, "- {} steps: {}{dup}", r.at.budget, runs_text(r.at));
        }
        o.push('\n');
        slip_table(&mut o, &of);
        for (_, file) in figures.iter().filter(|(e, _)| *e == env) {
            let caption = format!(
                "{}: final policies at each budget — P(sse_PI < sse_qua), the median reward cost against qua, P(TV_PI < TV_abs), and the median slip of qua's and the PI variants' final policies from their best, with 95 % intervals.",
                model_title(env)
            );
            let _ = writeln!(o, "![{caption}](figures/{file})\n\n*{caption}*\n");
        }
    }
    o
}

/// The slip table of one model: a row per budget, a column per method.
fn slip_table(o: &mut String, of: &[&Row<'_>]) {
    let mut methods: Vec<RewardKind> = Vec::new();
    for m in RewardKind::METHODS {
        if of.iter().any(|r| r.slips.iter().any(|s| s.method == m)) {
            methods.push(m);
        }
    }
    if methods.is_empty() {
        return;
    }
    let _ = writeln!(
        o,
        "### How far the final policies slipped from their best
"
    );
    let _ = writeln!(
        o,
        "Per run, the final policy's evaluated episodic reward against the run's best evaluation, `100 · (best − final) / |best|` (0 when the last evaluation was the best). Each cell: the median over the runs with its 95 % interval, then how many runs slipped by more than {SLIP_COUNT_PCT} %, and for a method other than qua the probability that one of its runs slipped less than one of qua's, P(< qua's), with its 95 % interval. Descriptive, no claim rests on it: the cost half of an error claim compares final policies, so it moves with whichever method's final policies slipped further on a seed set. The best is the maximum over the run's evaluations (one every `train.eval_every_steps`), so the slip grows with the number of evaluations as well: methods compare fairly within a budget, budgets less so. `slips.csv` has each run's value.\n"
    );
    let names: Vec<&str> = methods.iter().map(|m| m.name()).collect();
    let _ = writeln!(o, "| budget | {} |", names.join(" | "));
    let _ = writeln!(o, "| --- |{}", " --- |".repeat(methods.len()));
    for r in of {
        let cells: Vec<String> = methods
            .iter()
            .map(|m| match r.slips.iter().find(|s| s.method == *m) {
                Some(s) => {
                    let vs = match s.less_than_qua {
                        Some(_) => format!("<br>P(< qua's) {}", fmt_iv(&s.less_than_qua, 2, "")),
                        None => String::new(),
                    };
                    format!("{}<br>{} of {} over {SLIP_COUNT_PCT} %{vs}", fmt_iv(&s.median, 1, " %"), s.over, s.runs)
                }
                None => "—".into(),
            })
            .collect();
        let _ = writeln!(o, "| {} | {} |", r.budget_label(), cells.join(" | "));
    }
    o.push('\n');
}

/// slips.csv: one row per run, its final and best evaluated episodic reward and its slip.
pub fn write_slips_csv(rows: &[Row<'_>], path: &std::path::Path) -> Result<()> {
    let write = || -> Result<()> {
        let mut w = csv::Writer::from_path(path)?;
        w.write_record([
            "env",
            "env_steps",
            "method",
            "seed",
            "final_episodic_reward",
            "best_episodic_reward",
            "best_episode",
            "slip_pct",
        ])?;
        for r in rows {
            for m in RewardKind::METHODS {
                for run in r.at.sweep.runs_of(r.at.env, m) {
                    let Some(best) = run.summary.best else { continue };
                    let slip = slip_pct(run).map_or(String::new(), |x| x.to_string());
                    w.write_record([
                        r.at.env.name().to_string(),
                        r.at.budget.to_string(),
                        m.name().to_string(),
                        run.seed.to_string(),
                        run.summary.metrics.episodic_reward.to_string(),
                        best.episodic_reward.to_string(),
                        run.summary.best_episode.map_or(String::new(), |e| e.to_string()),
                        slip,
                    ])?;
                }
            }
        }
        w.flush()?;
        Ok(())
    };
    write().with_context(|| format!("cannot write {}", path.display()))
}

/// budgets.csv: one row per model, budget, policy and claim.
pub fn write_csv(rows: &[Row<'_>], path: &std::path::Path) -> Result<()> {
    let write = || -> Result<()> {
        let mut w = csv::Writer::from_path(path)?;
        w.write_record([
            "env",
            "env_steps",
            "multiple",
            "policy",
            "claim",
            "method",
            "runs",
            "base_runs",
            "metric_1",
            "p_1",
            "lo_1",
            "hi_1",
            "metric_2",
            "p_2",
            "lo_2",
            "hi_2",
            "cost_pct",
            "verdict",
        ])?;
        for r in rows {
            for (policy, claims) in &r.claims {
                for c in claims {
                    let method = match c.of {
                        ClaimOf::LowerError(k) | ClaimOf::SmootherThanAbs(k) => k.name(),
                        ClaimOf::AbsJerkier => RewardKind::Abs.name(),
                    };
                    let [m1, m2] = c.of.metrics();
                    let iv = |i: &Option<Interval>| match i {
                        Some(i) => [i.estimate.to_string(), i.lo.to_string(), i.hi.to_string()],
                        None => [String::new(), String::new(), String::new()],
                    };
                    let [p1, l1, h1] = iv(&c.comparisons[0].improvement);
                    let [p2, l2, h2] = iv(&c.comparisons[1].improvement);
                    w.write_record([
                        r.at.env.name().to_string(),
                        r.at.budget.to_string(),
                        r.multiple().to_string(),
                        policy.name().to_string(),
                        c.of.key(),
                        method.to_string(),
                        c.comparisons[0].n.0.to_string(),
                        c.comparisons[0].n.1.to_string(),
                        m1.to_string(),
                        p1,
                        l1,
                        h1,
                        m2.to_string(),
                        p2,
                        l2,
                        h2,
                        c.cost.map_or(String::new(), |x| x.to_string()),
                        c.outcome.short().to_string(),
                    ])?;
                }
            }
        }
        w.flush()?;
        Ok(())
    };
    write().with_context(|| format!("cannot write {}", path.display()))
}

/// `pireward budgets`.
pub fn run(args: &BudgetsArgs) -> Result<()> {
    let (files, groups) = pool::load_by_budget(&args.tables, &args.set)?;
    let rows = rows(&groups);
    fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let figures_dir = args.out.join("figures");
    fs::create_dir_all(&figures_dir).with_context(|| format!("cannot create {}", figures_dir.display()))?;
    let mut envs: Vec<EnvKind> = rows.iter().map(|r| r.at.env).collect();
    envs.dedup();
    let mut figures = Vec::new();
    for env in envs {
        let file = format!("budgets_{}.svg", env.name());
        let of: Vec<&Row> = rows.iter().filter(|r| r.at.env == env).collect();
        crate::figures::budget_chart(&figures_dir.join(&file), env, &of)?;
        figures.push((env, file));
    }
    let csv = args.out.join("budgets.csv");
    write_csv(&rows, &csv)?;
    let slips_csv = args.out.join("slips.csv");
    write_slips_csv(&rows, &slips_csv)?;
    let md = args.out.join("budgets.md");
    fs::write(&md, text(&rows, &files, &args.command_line(), &figures))
        .with_context(|| format!("cannot write {}", md.display()))?;
    for r in &rows {
        let finals: Vec<String> = r.claims[0]
            .1
            .iter()
            .filter(|c| c.outcome != report::Outcome::NotAssessable)
            .map(|c| format!("{} {}", c.of.key(), c.outcome.short()))
            .collect();
        println!("{} {}: {}", r.at.env.name(), r.budget_label(), finals.join(", "));
    }
    println!("→ {}, {} and {}", md.display(), csv.display(), slips_csv.display());
    Ok(())
}
