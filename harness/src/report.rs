//! The sweep's results as the paper shows them, with the statistics of Agarwal et al. 2021
//! (`stats`): `table.csv` (every number, one row per model, method and seed) and `report.md` —
//! the paper's Tables III and IV beside per-cell median and IQM with 95 % stratified-bootstrap
//! percentile intervals, the probability of improvement of each PI variant over qua (and of abs
//! over qua on the fluctuation metrics) with intervals, per-seed success rates, the optimum under
//! each objective (IPO-pi1, IPO-pi2), the ablation table, and a verdict computed from the
//! intervals. When the sweep holds runs of the rival method IASA (docs/spec.md §12), it gets
//! "DDPG-IASA" rows in every table with the same statistics, its probability of improvement over
//! qua, pi1 and pi2, and its own verdict line; without them the report is what it was before.

use std::fmt::Write as _;
use std::fs;
use std::path::Path;

use anyhow::{Context, Result};
use pireward::{EnvKind, Metrics, RewardKind};

use crate::results::{
    is_success, method_label, model_title, paper_ddpg, paper_ipo, rate_unit, Figure, Place, Policy, RunData, SweepData,
    SUCCESS_GAP,
};
use crate::stats::{self, Better, Direction, Interval};

/// Bootstrap resamples per interval (rliable's examples use 2000 to 50000; 2000 keeps the report
/// fast and the percentile ends stable to about a percent of the interval).
pub const REPS: usize = 2000;

/// The paper's "little reward cost": its PI variants' episodic reward is within about 2.5 % of
/// qua's (ACC pi2 −9.44 vs −9.24 is 2.2 %).
pub const COST_LIMIT_PCT: f64 = 2.5;

fn sse(m: &Metrics) -> f64 {
    m.steady_state_error
}
fn reward(m: &Metrics) -> f64 {
    m.episodic_reward
}
fn peak_after(m: &Metrics) -> f64 {
    m.rate_peak_after_transient
}
fn total_variation(m: &Metrics) -> f64 {
    m.rate_total_variation
}
fn mean(xs: &[f64]) -> Option<f64> {
    (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
}

/// Steady-state errors as the paper prints them (`2.7e-1`).
fn fmt_e(x: f64) -> String {
    format!("{x:.1e}")
}
fn fmt_r(x: f64) -> String {
    format!("{x:.3}")
}
fn fmt_p(x: f64) -> String {
    format!("{x:.2}")
}
/// A percentage with `digits` decimals, never "-0.000".
fn fmt_pct(x: f64, digits: usize, signed: bool) -> String {
    let x = if x.abs() < 0.5 * 10f64.powi(-(digits as i32)) { 0.0 } else { x };
    if signed {
        format!("{x:+.digits$} %")
    } else {
        format!("{x:.digits$} %")
    }
}

/// `estimate [lo, hi]`, or the estimate alone for a single run (an interval of one value says
/// nothing), or a dash.
fn fmt_interval(i: Option<Interval>, n: usize, f: fn(f64) -> String) -> String {
    match i {
        None => "—".into(),
        Some(i) if n == 1 => f(i.estimate),
        Some(i) => format!("{} [{}, {}]", f(i.estimate), f(i.lo), f(i.hi)),
    }
}

/// The label of a cell's interval: it names the cell, so each interval draws its own stream and
/// adding or removing a cell moves no other (`stats::stream_for`).
fn label(env: EnvKind, what: &str, policy: Policy, metric: &str, stat: &str) -> String {
    format!("{}/{what}/{}/{metric}/{stat}", env.name(), policy.name())
}

/// qua, then the variants with an integral term, in the paper's order (the rows of Tables III and
/// IV above abs).
fn qua_and_integral() -> impl Iterator<Item = RewardKind> {
    [RewardKind::Qua].into_iter().chain(RewardKind::INTEGRAL)
}

/// The methods a model's tables show: the paper's four variants, then IASA when the sweep has
/// runs of it (a report of the four alone stays as it was).
fn methods(sweep: &SweepData, env: EnvKind) -> Vec<RewardKind> {
    RewardKind::METHODS.into_iter().filter(|k| !k.is_iasa() || !sweep.runs_of(env, *k).is_empty()).collect()
}

/// A paper number, or nothing where the paper has none (its NaN for IASA).
fn paper_value(x: f64) -> Option<f64> {
    Some(x).filter(|x| !x.is_nan())
}

/// The step budget of a model's default configuration (configs/*.toml `train.env_steps`).
pub(crate) fn default_env_steps(env: EnvKind) -> u64 {
    crate::config::parse(crate::config::default_text(env), "the built-in default").map_or(0, |c| c.train.env_steps)
}

// ---------------------------------------------------------------------------------------------
// table.csv

/// The columns of `table.csv`: the run, the final policy's metrics, the best policy's, the wall
/// time, the paper's two numbers, then the run's step budget, the steps it took and its
/// `params_digest` (so anyone can recompute the statistics and check a run against a rerun).
pub(crate) fn table_header() -> Vec<String> {
    let mut h: Vec<String> = ["env", "method", "seed", "episodes", "config_hash"].map(String::from).to_vec();
    h.extend(Metrics::NAMES.iter().map(|n| format!("final_{n}")));
    h.push("best_episode".into());
    h.extend(Metrics::NAMES.iter().map(|n| format!("best_{n}")));
    h.extend(["wall_seconds", "paper_steady_state_error", "paper_episodic_reward"].map(String::from));
    h.extend(["env_steps_budget", "env_steps", "params_digest"].map(String::from));
    h
}

/// One row of `table.csv` (absent values are empty cells; numbers in shortest round-trip form,
/// so they read back as the same `f64`).
type TableRow<'a> = (
    &'a str,
    String,
    Option<u64>,
    Option<u64>,
    Option<&'a str>,
    [Option<f64>; Metrics::COUNT],
    Option<u64>,
    [Option<f64>; Metrics::COUNT],
    Option<f64>,
    Option<f64>,
    Option<f64>,
    Option<u64>,
    Option<u64>,
    Option<&'a str>,
);

/// The cells of an optional metrics block.
fn cells(m: Option<Metrics>) -> [Option<f64>; Metrics::COUNT] {
    m.map_or([None; Metrics::COUNT], |m| m.values().map(Some))
}

/// Write `table.csv`: one row per (model, method, seed); the optimal baseline's rows have method
/// `optimal-qua` / `optimal-abs`, no seed, and only the `final_*` columns.
pub fn write_table_csv(sweep: &SweepData, path: &Path) -> Result<()> {
    let write = || -> Result<()> {
        let mut w = csv::WriterBuilder::new().has_headers(false).from_path(path)?;
        w.write_record(table_header())?;
        for env in sweep.envs() {
            for o in sweep.optimal.iter().filter(|o| o.env == env) {
                let paper = paper_ipo(env, o.kind);
                let row: TableRow = (
                    env.name(),
                    format!("optimal-{}", o.kind.name()),
                    None,
                    None,
                    None,
                    cells(Some(o.metrics)),
                    None,
                    [None; Metrics::COUNT],
                    None,
                    paper.map(|p| p.0),
                    paper.map(|p| p.1),
                    None,
                    None,
                    None,
                );
                w.serialize(row)?;
            }
            for kind in methods(sweep, env) {
                let paper = paper_ddpg(env, kind);
                for r in sweep.runs_of(env, kind) {
                    let sm = &r.summary;
                    let row: TableRow = (
                        env.name(),
                        kind.name().to_string(),
                        Some(r.seed),
                        Some(sm.episodes),
                        Some(&sm.config_hash),
                        cells(r.metrics(Policy::Final)),
                        sm.best_episode,
                        cells(r.metrics(Policy::Best)),
                        Some(sm.wall_seconds),
                        paper_value(paper.0),
                        paper_value(paper.1),
                        Some(sm.env_steps_budget),
                        Some(sm.env_steps),
                        Some(&sm.params_digest),
                    );
                    w.serialize(row)?;
                }
            }
        }
        w.flush()?;
        Ok(())
    };
    write().with_context(|| format!("cannot write {}", path.display()))
}

// ---------------------------------------------------------------------------------------------
// learning.csv and the learning table: where the runs stand over the budget (descriptive)

/// One evaluation step of a method's learning curves, summarised over the seeds evaluated there.
#[derive(Clone, Debug, PartialEq)]
pub struct LearningPoint {
    /// Environment steps taken when the evaluations ran.
    pub env_steps: u64,
    /// Seeds with an evaluation at this step.
    pub seeds: usize,
    /// Base episodic reward of the evaluated policies: 25 % quantile, median, 75 % quantile.
    pub reward: [f64; 3],
    /// Steady-state error of the evaluated policies: the same three quantiles.
    pub sse: [f64; 3],
}

/// The quartiles and the median (`numpy.percentile`'s interpolation); NaN for no values.
fn quartiles(xs: &[f64]) -> [f64; 3] {
    [0.25, 0.5, 0.75].map(|q| stats::quantile(xs, q).unwrap_or(f64::NAN))
}

/// A method's learning curves over its seeds, one point per evaluation step, in step order:
/// the median and the quartiles across seeds of each evaluation's base episodic reward and
/// steady-state error (the figure `learning_<model>.svg` draws one seed and the band of all).
pub fn learning_points(sweep: &SweepData, env: EnvKind, kind: RewardKind) -> Vec<LearningPoint> {
    let mut at: std::collections::BTreeMap<u64, (Vec<f64>, Vec<f64>)> = std::collections::BTreeMap::new();
    for r in sweep.runs_of(env, kind) {
        for c in &r.curve {
            let cell = at.entry(c.env_steps).or_default();
            cell.0.push(c.metrics.episodic_reward);
            cell.1.push(c.metrics.steady_state_error);
        }
    }
    at.into_iter()
        .map(|(env_steps, (reward, sse))| LearningPoint {
            env_steps,
            seeds: reward.len(),
            reward: quartiles(&reward),
            sse: quartiles(&sse),
        })
        .collect()
}

/// The environment steps of a run's best evaluation by base episodic reward (the first of equal
/// ones, as training keeps its best policy), or `None` for a run without evaluations.
pub fn best_evaluation_steps(r: &RunData) -> Option<u64> {
    let mut best: Option<(u64, f64)> = None;
    for c in &r.curve {
        let x = c.metrics.episodic_reward;
        if best.is_none_or(|(_, b)| x > b) {
            best = Some((c.env_steps, x));
        }
    }
    best.map(|(steps, _)| steps)
}

/// The columns of `learning.csv`.
pub const LEARNING_CSV_HEADER: [&str; 10] = [
    "env",
    "method",
    "env_steps",
    "seeds",
    "reward_q25",
    "reward_median",
    "reward_q75",
    "sse_q25",
    "sse_median",
    "sse_q75",
];

/// Write `learning.csv`: per model, method and evaluation step, [`learning_points`] at full
/// precision, for plotting the curves over seeds elsewhere.
pub fn write_learning_csv(sweep: &SweepData, path: &Path) -> Result<()> {
    let write = || -> Result<()> {
        let mut w = csv::Writer::from_path(path)?;
        w.write_record(LEARNING_CSV_HEADER)?;
        for env in sweep.envs() {
            for kind in methods(sweep, env) {
                for p in learning_points(sweep, env, kind) {
                    let mut rec = vec![
                        env.name().to_string(),
                        kind.name().to_string(),
                        p.env_steps.to_string(),
                        p.seeds.to_string(),
                    ];
                    rec.extend(p.reward.iter().chain(&p.sse).map(f64::to_string));
                    w.write_record(&rec)?;
                }
            }
        }
        w.flush()?;
        Ok(())
    };
    write().with_context(|| format!("cannot write {}", path.display()))
}

/// The fractions of the budget the learning table shows before the end.
const LEARNING_FRACTIONS: [(u64, u64, &str); 4] = [(1, 8, "1/8"), (1, 4, "1/4"), (1, 2, "1/2"), (3, 4, "3/4")];

/// The learning table: per method, the median over seeds of the evaluated reward at fractions of
/// the budget (the last evaluation at or before each), the final and the best policies' medians,
/// and where the best evaluations came. Descriptive; nothing is decided on it.
fn learning_section(out: &mut String, sweep: &SweepData, envs: &[EnvKind]) {
    let _ = writeln!(out, "## Learning over the budget\n");
    let _ = writeln!(
        out,
        "Descriptive, nothing is decided on it. Median over seeds of the deterministic evaluation's base episodic reward at fractions of the step budget (the last evaluation at or before each), of the final policy's and of each seed's best evaluation, and the median step at which the best evaluation came. A final median below the earlier ones is drift after the best. Every evaluation step's median and quartiles, with the steady-state error's, are in `learning.csv`.\n"
    );
    let fractions: Vec<&str> = LEARNING_FRACTIONS.iter().map(|f| f.2).collect();
    let _ = writeln!(out, "| Model | Method | seeds | {} | final | best | best at (steps) |", fractions.join(" | "));
    let _ = writeln!(out, "|{}", " --- |".repeat(6 + fractions.len()));
    let cell = |x: Option<f64>| x.filter(|x| !x.is_nan()).map_or("—".into(), fmt_r);
    for env in envs {
        let budget = sweep.config(*env).train.env_steps;
        for kind in methods(sweep, *env) {
            let runs = sweep.runs_of(*env, kind);
            if runs.is_empty() {
                continue;
            }
            let points = learning_points(sweep, *env, kind);
            let at = |a: u64, b: u64| points.iter().rfind(|p| p.env_steps <= budget * a / b).map(|p| p.reward[1]);
            let best_at: Vec<f64> = runs.iter().filter_map(|r| best_evaluation_steps(r)).map(|s| s as f64).collect();
            let mut row = vec![model_title(*env).to_string(), method_label(kind).to_string(), runs.len().to_string()];
            row.extend(LEARNING_FRACTIONS.iter().map(|&(a, b, _)| cell(at(a, b))));
            row.push(cell(stats::median(&sweep.sample(*env, kind, Policy::Final, reward))));
            row.push(cell(stats::median(&sweep.sample(*env, kind, Policy::Best, reward))));
            row.push(stats::median(&best_at).map_or("—".into(), |s| format!("{s:.0}")));
            let _ = writeln!(out, "| {} |", row.join(" | "));
        }
    }
    out.push('\n');
}

// ---------------------------------------------------------------------------------------------
// report.md: the statistics

/// A PI variant's (or abs's) comparison with qua on one model and policy.
#[derive(Clone, Debug, PartialEq)]
pub struct Comparison {
    /// P(candidate improves on qua) with its interval; `None` when either side has no runs.
    pub improvement: Option<Interval>,
    /// Runs per side (candidate, qua).
    pub n: (usize, usize),
}

fn compare(
    sweep: &SweepData,
    env: EnvKind,
    kind: RewardKind,
    policy: Policy,
    f: fn(&Metrics) -> f64,
    better: Better,
    metric: &str,
) -> Comparison {
    compare_with(sweep, env, kind, RewardKind::Qua, policy, f, better, metric)
}

/// [`compare`] against another method than qua (IASA against pi1 and pi2); the bootstrap stream
/// is named after both.
#[allow(clippy::too_many_arguments)]
fn compare_with(
    sweep: &SweepData,
    env: EnvKind,
    kind: RewardKind,
    base: RewardKind,
    policy: Policy,
    f: fn(&Metrics) -> f64,
    better: Better,
    metric: &str,
) -> Comparison {
    let c = sweep.sample(env, kind, policy, f);
    let q = sweep.sample(env, base, policy, f);
    let what = format!("{}-vs-{}", kind.name(), base.name());
    Comparison {
        improvement: stats::improvement_interval(&c, &q, better, REPS, &label(env, &what, policy, metric, "poi")),
        n: (c.len(), q.len()),
    }
}

/// The verdict on one claim.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    Reproduced,
    Contradicted,
    /// The claim "lower error at little reward cost" fails on its cost: the reward is reliably
    /// worse than qua's by more than the limit. `error_lower` says whether the error half held
    /// (the interval of P(sse < qua's) above 0.5) or was undecided, so a reader sees which half
    /// of the claim the data support.
    ContradictedOnCost {
        error_lower: bool,
    },
    /// Undecided; the number of seeds per variant that would be expected to decide it (`None`:
    /// a tie, which no number of seeds separates).
    Inconclusive(Option<usize>),
    /// A two-metric claim held reliably on one metric and failed reliably on the other.
    Mixed,
    /// No runs to compare.
    NotAssessable,
}

impl Outcome {
    pub fn text(&self) -> String {
        match self {
            Outcome::Reproduced => "reproduced".into(),
            Outcome::Contradicted => "contradicted".into(),
            Outcome::ContradictedOnCost { error_lower: true } => format!(
                "contradicted on the cost (the error is reliably lower than qua's, but the reward reliably worse by more than {COST_LIMIT_PCT} %)"
            ),
            Outcome::ContradictedOnCost { error_lower: false } => format!(
                "contradicted on the cost (the error undecided, the reward reliably worse by more than {COST_LIMIT_PCT} %)"
            ),
            Outcome::Inconclusive(Some(n)) => format!("inconclusive (≈ {n} seeds per variant would decide it)"),
            Outcome::Inconclusive(None) => {
                "inconclusive (the estimate is exactly 0.5: no seed count can be extrapolated from it)".into()
            }
            Outcome::Mixed => {
                "mixed (reliably better on one fluctuation metric, reliably worse on the other)".into()
            }
            Outcome::NotAssessable => "not assessable (no runs)".into(),
        }
    }

    /// The verdict in a few words, for a table cell: the seed estimate and the half that held
    /// are left to [`Outcome::text`].
    pub fn short(&self) -> &'static str {
        match self {
            Outcome::Reproduced => "reproduced",
            Outcome::Contradicted => "contradicted",
            Outcome::ContradictedOnCost { .. } => "contradicted on the cost",
            Outcome::Inconclusive(_) => "inconclusive",
            Outcome::Mixed => "mixed",
            Outcome::NotAssessable => "—",
        }
    }
}

/// The relative cost of an episodic reward against a base one in percent (positive: `variant`
/// is worse than `base`).
fn cost_pct(variant: f64, base: f64) -> f64 {
    (base - variant) / base.abs() * 100.0
}

/// The relative episodic-reward cost of `kind` against qua in percent, from the medians
/// (positive: the variant's reward is worse).
fn reward_cost_pct(sweep: &SweepData, env: EnvKind, kind: RewardKind, policy: Policy) -> Option<f64> {
    let p = stats::median(&sweep.sample(env, kind, policy, reward))?;
    let q = stats::median(&sweep.sample(env, RewardKind::Qua, policy, reward))?;
    Some(cost_pct(p, q))
}

/// The PI claim for one variant: "reproduced" only when the interval of P(sse_PI < sse_qua) lies
/// above 0.5 and the median reward cost is at most [`COST_LIMIT_PCT`]; "contradicted" when that
/// interval lies below 0.5, or when — whatever the error interval says — the interval of
/// P(reward_PI > reward_qua) lies below 0.5 at a median cost above the limit: the claim is "lower
/// error *at little reward cost*", and its cost half is then reliably false; otherwise
/// "inconclusive" with the seeds that would decide the undecided interval.
/// (The verdict itself decides on [`claims`], which use the same rule.)
#[cfg(test)]
pub fn pi_outcome(sweep: &SweepData, env: EnvKind, kind: RewardKind, policy: Policy) -> Outcome {
    lower_error_claim(sweep, env, kind, policy).outcome
}

/// The claim of [`pi_outcome`] with the intervals and the cost it is decided on.
fn lower_error_claim(sweep: &SweepData, env: EnvKind, kind: RewardKind, policy: Policy) -> Claim {
    let e = compare(sweep, env, kind, policy, sse, Better::Lower, "steady_state_error");
    let r = compare(sweep, env, kind, policy, reward, Better::Higher, "episodic_reward");
    let cost = reward_cost_pct(sweep, env, kind, policy);
    let outcome = match (&e.improvement, &r.improvement, cost) {
        (Some(ei), Some(ri), Some(c)) => pi_decision(ei, ri, c, e.n.0.min(e.n.1)),
        _ => Outcome::NotAssessable,
    };
    Claim { of: ClaimOf::LowerError(kind), comparisons: [e, r], cost, outcome }
}

/// Which of the paper's claims a [`Claim`] is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClaimOf {
    /// The method (an integral variant, or IASA) cuts qua's steady-state error at little reward
    /// cost: [`pi_outcome`].
    LowerError(RewardKind),
    /// abs fluctuates more than qua: [`abs_decision`].
    AbsJerkier,
    /// The integral variant avoids abs's jerky control: [`smoother_than_abs_decision`].
    SmootherThanAbs(RewardKind),
}

impl ClaimOf {
    /// The claim as the report's Outcome lines state it.
    pub fn text(&self) -> String {
        match self {
            ClaimOf::LowerError(k) => {
                format!("{} cuts qua's steady-state error at little reward cost", method_label(*k))
            }
            ClaimOf::AbsJerkier => "DDPG-abs fluctuates more than DDPG-qua".into(),
            ClaimOf::SmootherThanAbs(k) => format!("{} avoids DDPG-abs's jerky control", method_label(*k)),
        }
    }

    /// A short name for a CSV column or a table header: `pi1 error`, `abs jerk`, `pi1 vs abs`.
    pub fn key(&self) -> String {
        match self {
            ClaimOf::LowerError(k) => format!("{} error", k.name()),
            ClaimOf::AbsJerkier => "abs jerk".into(),
            ClaimOf::SmootherThanAbs(k) => format!("{} vs abs", k.name()),
        }
    }

    /// What the two comparisons of the claim estimate, in [`Claim::comparisons`]'s order.
    pub fn metrics(&self) -> [&'static str; 2] {
        match self {
            ClaimOf::LowerError(_) => ["P(sse < qua's)", "P(reward > qua's)"],
            ClaimOf::AbsJerkier => ["P(rate peak after the transient > qua's)", "P(rate total variation > qua's)"],
            ClaimOf::SmootherThanAbs(_) => {
                ["P(rate peak after the transient < abs's)", "P(rate total variation < abs's)"]
            }
        }
    }
}

/// One claim on one model and policy: the two probabilities of improvement it is decided on
/// (see [`ClaimOf::metrics`]), the median reward cost for the error claims, and the verdict —
/// exactly what the report's Verdict lines print.
#[derive(Clone, Debug)]
pub struct Claim {
    pub of: ClaimOf,
    pub comparisons: [Comparison; 2],
    /// The median reward cost against qua in percent (positive: worse); error claims only.
    pub cost: Option<f64>,
    pub outcome: Outcome,
}

/// Every claim the report decides on `env` and `policy`, in the Verdict section's order: the
/// error claim of each integral variant (and of IASA when the sweep has its runs), abs against
/// qua, then each integral variant against abs.
pub fn claims(sweep: &SweepData, env: EnvKind, policy: Policy) -> Vec<Claim> {
    let mut out: Vec<Claim> = methods(sweep, env)
        .into_iter()
        .filter(|k| k.has_integral() || k.is_iasa())
        .map(|kind| lower_error_claim(sweep, env, kind, policy))
        .collect();
    let comparisons = abs_comparisons(sweep, env, policy);
    out.push(Claim { of: ClaimOf::AbsJerkier, outcome: abs_decision(&comparisons), comparisons, cost: None });
    for kind in RewardKind::INTEGRAL {
        let comparisons = fluctuation_comparisons(sweep, env, kind, RewardKind::Abs, policy, Better::Lower);
        out.push(Claim {
            of: ClaimOf::SmootherThanAbs(kind),
            outcome: smoother_than_abs_decision(&comparisons),
            comparisons,
            cost: None,
        });
    }
    out
}

/// The rule of [`pi_outcome`] on its inputs: the intervals of P(sse_PI < sse_qua) and
/// P(reward_PI > reward_qua), the median reward cost in percent and the smaller sample size.
/// The ablation table decides each option's rows by it too.
fn pi_decision(ei: &Interval, ri: &Interval, cost: f64, n: usize) -> Outcome {
    match stats::direction(ei) {
        Direction::Worse => Outcome::Contradicted,
        Direction::Better if cost <= COST_LIMIT_PCT => Outcome::Reproduced,
        Direction::Better => match stats::direction(ri) {
            Direction::Worse => Outcome::ContradictedOnCost { error_lower: true },
            _ => Outcome::Inconclusive(stats::seeds_needed(n, ri)),
        },
        Direction::Undecided => match stats::direction(ri) {
            Direction::Worse if cost > COST_LIMIT_PCT => Outcome::ContradictedOnCost { error_lower: false },
            _ => Outcome::Inconclusive(stats::seeds_needed(n, ei)),
        },
    }
}

/// `kind` against `base` on both fluctuation metrics (docs/spec.md §5), `better` the claimed
/// direction: the rate's peak after the transient, then its total variation. The verdict lines
/// print these intervals and decide on them, so each is drawn once.
fn fluctuation_comparisons(
    sweep: &SweepData,
    env: EnvKind,
    kind: RewardKind,
    base: RewardKind,
    policy: Policy,
    better: Better,
) -> [Comparison; 2] {
    [
        compare_with(sweep, env, kind, base, policy, peak_after, better, "rate_peak_after_transient"),
        compare_with(sweep, env, kind, base, policy, total_variation, better, "rate_total_variation"),
    ]
}

/// The directions of [`fluctuation_comparisons`], then for the undecided ones the largest seed
/// estimate and whether one was a tie (no estimate). `None` when either side has no runs.
fn fluctuation_directions(comparisons: &[Comparison; 2]) -> Option<([Direction; 2], Option<usize>, bool)> {
    let mut dirs = [Direction::Undecided; 2];
    let mut needed: Option<usize> = None;
    let mut tie = false;
    for (d, c) in dirs.iter_mut().zip(comparisons) {
        let i = c.improvement.as_ref()?;
        *d = stats::direction(i);
        if *d == Direction::Undecided {
            match stats::seeds_needed(c.n.0.min(c.n.1), i) {
                Some(k) => needed = Some(needed.map_or(k, |m| m.max(k))),
                None => tie = true,
            }
        }
    }
    Some((dirs, needed, tie))
}

/// The abs claim: abs fluctuates more than qua, on both fluctuation metrics (docs/spec.md §5):
/// "reproduced" when both intervals of P(abs > qua) lie above 0.5, "contradicted" when both lie
/// below, otherwise "inconclusive" (with the larger of the seed counts of the undecided ones).
/// (The verdict itself calls [`abs_decision`] on the comparisons it prints.)
#[cfg(test)]
pub fn abs_outcome(sweep: &SweepData, env: EnvKind, policy: Policy) -> Outcome {
    abs_decision(&abs_comparisons(sweep, env, policy))
}

/// abs against qua on both fluctuation metrics; "improvement" here is the paper's claimed
/// direction: abs larger.
fn abs_comparisons(sweep: &SweepData, env: EnvKind, policy: Policy) -> [Comparison; 2] {
    fluctuation_comparisons(sweep, env, RewardKind::Abs, RewardKind::Qua, policy, Better::Higher)
}

/// The rule of [`abs_outcome`] on its comparisons.
fn abs_decision(comparisons: &[Comparison; 2]) -> Outcome {
    let Some((dirs, needed, tie)) = fluctuation_directions(comparisons) else {
        return Outcome::NotAssessable;
    };
    if dirs.iter().all(|d| *d == Direction::Better) {
        Outcome::Reproduced
    } else if dirs.iter().all(|d| *d == Direction::Worse) {
        Outcome::Contradicted
    } else {
        Outcome::Inconclusive(if tie { None } else { needed })
    }
}

/// The paper's "without the jerky control of abs" for one integral variant: its fluctuation
/// against abs's on both metrics, P(PI < abs). "reproduced" (smoother than abs) when neither
/// interval lies below 0.5 and at least one above; "contradicted" (jerkier) when neither lies
/// above and at least one below; "mixed" when one lies above and the other below; otherwise
/// "inconclusive" (both contain 0.5). This is the rule docs/recipe.md fixed before session 15's
/// fresh-seed test, weaker than [`abs_outcome`]'s "both": the paper claims only that the PI
/// rewards avoid abs's jerk, not that they beat it on every measure.
/// (The verdict itself calls [`smoother_than_abs_decision`] on the comparisons it prints.)
#[cfg(test)]
pub fn smoother_than_abs_outcome(sweep: &SweepData, env: EnvKind, kind: RewardKind, policy: Policy) -> Outcome {
    smoother_than_abs_decision(&fluctuation_comparisons(sweep, env, kind, RewardKind::Abs, policy, Better::Lower))
}

/// The rule of [`smoother_than_abs_outcome`] on its comparisons (P(PI < abs)).
fn smoother_than_abs_decision(comparisons: &[Comparison; 2]) -> Outcome {
    let Some((dirs, needed, tie)) = fluctuation_directions(comparisons) else {
        return Outcome::NotAssessable;
    };
    let better = dirs.contains(&Direction::Better);
    let worse = dirs.contains(&Direction::Worse);
    match (better, worse) {
        (false, false) => Outcome::Inconclusive(if tie { None } else { needed }),
        (true, false) => Outcome::Reproduced,
        (false, true) => Outcome::Contradicted,
        (true, true) => Outcome::Mixed,
    }
}

// ---------------------------------------------------------------------------------------------
// report.md: the sections

/// Median and IQM with intervals of one cell.
fn cell_stats(
    sweep: &SweepData,
    env: EnvKind,
    kind: RewardKind,
    policy: Policy,
    metric: &str,
    f: fn(&Metrics) -> f64,
    fmt: fn(f64) -> String,
) -> (String, String, usize) {
    let xs = sweep.sample(env, kind, policy, f);
    let what = kind.name();
    let med = stats::interval_of(&xs, stats::median, REPS, &label(env, what, policy, metric, "median"));
    let iqm = stats::interval_of(&xs, stats::iqm, REPS, &label(env, what, policy, metric, "iqm"));
    (fmt_interval(med, xs.len(), fmt), fmt_interval(iqm, xs.len(), fmt), xs.len())
}

fn paper_table(out: &mut String, sweep: &SweepData, env: EnvKind, policy: Policy) {
    let _ = writeln!(
        out,
        "| Method | Steady-state error [m]: median [95 % CI] | IQM [95 % CI] | paper | Episodic reward: median [95 % CI] | IQM [95 % CI] | paper | seeds |"
    );
    let _ = writeln!(out, "| --- | --- | --- | --- | --- | --- | --- | --- |");
    let ipo_row = |out: &mut String, kind: RewardKind| {
        let paper = paper_ipo(env, kind);
        let pe = paper.map_or("—".into(), |p| fmt_e(p.0));
        let pr = paper.map_or("—".into(), |p| format!("{:.2}", p.1));
        let (e, r) = match sweep.optimal_of(env, kind) {
            Some(o) => (fmt_e(o.metrics.steady_state_error), fmt_r(o.metrics.episodic_reward)),
            None => return,
        };
        let _ = writeln!(out, "| IPO-{} (optimal) | {e} | — | {pe} | {r} | — | {pr} | — |", kind.name());
    };
    let ddpg_row = |out: &mut String, kind: RewardKind| {
        let (pe, pr) = paper_ddpg(env, kind);
        let (pe, pr) = match (paper_value(pe), paper_value(pr)) {
            (Some(e), Some(r)) => (fmt_e(e), format!("{r:.2}")),
            _ => ("—".to_string(), "—".to_string()),
        };
        let (em, ei, n) = cell_stats(sweep, env, kind, policy, "steady_state_error", sse, fmt_e);
        let (rm, ri, _) = cell_stats(sweep, env, kind, policy, "episodic_reward", reward, fmt_r);
        let _ = writeln!(out, "| {} | {em} | {ei} | {pe} | {rm} | {ri} | {pr} | {n} |", method_label(kind));
    };
    for k in qua_and_integral() {
        ipo_row(out, k);
    }
    for k in qua_and_integral() {
        ddpg_row(out, k);
    }
    ipo_row(out, RewardKind::Abs);
    ddpg_row(out, RewardKind::Abs);
    if methods(sweep, env).contains(&RewardKind::Iasa) {
        // The rival method on the quadratic task reward (not in the paper).
        ddpg_row(out, RewardKind::Iasa);
    }
    out.push('\n');
}

/// One row of the improvement table: candidate, the method it is compared with, its wording,
/// metric name, metric, direction.
type ImprovementRow = (RewardKind, RewardKind, String, &'static str, fn(&Metrics) -> f64, Better);

/// One option's runs of one model: per variant, (seed, metrics) in seed order.
type OptionRuns = (String, Vec<(RewardKind, Vec<(u64, Metrics)>)>);

/// The probability-of-improvement table of one model.
fn improvement_table(out: &mut String, sweep: &SweepData, env: EnvKind) {
    let _ = writeln!(out, "| Comparison | Metric | Policy | probability of improvement [95 % CI] | runs |");
    let _ = writeln!(out, "| --- | --- | --- | --- | --- |");
    use RewardKind::{Abs, Iasa, Qua};
    // A candidate's two questions against a base: its error lower, its reward higher.
    let error_and_reward = |kind: RewardKind, base: RewardKind| -> [ImprovementRow; 2] {
        let (k, b) = (kind.name(), base.name());
        [
            (kind, base, format!("P(sse_{k} < sse_{b})"), "steady_state_error", sse, Better::Lower),
            (kind, base, format!("P(reward_{k} > reward_{b})"), "episodic_reward", reward, Better::Higher),
        ]
    };
    let mut rows: Vec<ImprovementRow> =
        RewardKind::INTEGRAL.into_iter().flat_map(|k| error_and_reward(k, Qua)).collect();
    rows.extend([
        (
            Abs,
            Qua,
            "P(peak_abs > peak_qua)".into(),
            "rate_peak_after_transient",
            peak_after as fn(&Metrics) -> f64,
            Better::Higher,
        ),
        (Abs, Qua, "P(TV_abs > TV_qua)".into(), "rate_total_variation", total_variation, Better::Higher),
    ]);
    // The paper's "without the jerky control of abs": each integral variant's fluctuation
    // against abs's (the verdict's `smoother_than_abs_decision` decides on the same intervals:
    // one named stream each).
    for k in RewardKind::INTEGRAL {
        let n = k.name();
        rows.extend([
            (
                k,
                Abs,
                format!("P(peak_{n} < peak_abs)"),
                "rate_peak_after_transient",
                peak_after as fn(&Metrics) -> f64,
                Better::Lower,
            ),
            (k, Abs, format!("P(TV_{n} < TV_abs)"), "rate_total_variation", total_variation, Better::Lower),
        ]);
    }
    if methods(sweep, env).contains(&Iasa) {
        // The rival's question: an integrator in the policy against qua alone and against the
        // integral term in the reward.
        for base in [Qua].into_iter().chain(RewardKind::INTEGRAL) {
            rows.extend(error_and_reward(Iasa, base));
        }
    }
    for (kind, base, what, metric, f, better) in rows {
        for policy in [Policy::Final, Policy::Best] {
            let c = compare_with(sweep, env, kind, base, policy, f, better, metric);
            let _ = writeln!(
                out,
                "| {} vs {} | {what} (`{metric}`) | {} | {} | {} vs {} |",
                method_label(kind),
                method_label(base),
                policy.name(),
                fmt_interval(c.improvement, 2, fmt_p),
                c.n.0,
                c.n.1
            );
        }
    }
    out.push('\n');
}

/// Success rates of one model: final and best policies.
fn success_table(out: &mut String, sweep: &SweepData, env: EnvKind) {
    let _ = writeln!(
        out,
        "| Method | base optimum | final: successes (rate [95 % CI]) | best: successes (rate [95 % CI]) |"
    );
    let _ = writeln!(out, "| --- | --- | --- | --- |");
    for kind in methods(sweep, env) {
        let Some(opt) = sweep.base_optimum(env, kind) else { continue };
        let o = opt.metrics.episodic_reward;
        let cell = |policy: Policy| {
            let hits: Vec<f64> = sweep
                .sample(env, kind, policy, reward)
                .iter()
                .map(|&r| f64::from(u8::from(is_success(r, o))))
                .collect();
            if hits.is_empty() {
                return "—".to_string();
            }
            let k = hits.iter().sum::<f64>() as usize;
            let i = stats::interval_of(&hits, mean, REPS, &label(env, kind.name(), policy, "success", "rate"));
            format!("{k} of {} ({})", hits.len(), fmt_interval(i, 2, fmt_p))
        };
        let _ = writeln!(
            out,
            "| {} | IPO-{} {} | {} | {} |",
            method_label(kind),
            opt.kind.name(),
            fmt_r(o),
            cell(Policy::Final),
            cell(Policy::Best)
        );
    }
    out.push('\n');
}

/// The optimum under each objective (issue 13 item 7): what the integral term costs at the
/// optimum, the yardstick for "at little reward cost".
fn optimum_table(out: &mut String, sweep: &SweepData, env: EnvKind) {
    let Some(q) = sweep.optimal_of(env, RewardKind::Qua) else { return };
    let _ = writeln!(out, "| Problem | base episodic reward (−Σ C_qua) | cost vs IPO-qua | objective Σ r_t (training_return) | steady-state error [m] |");
    let _ = writeln!(out, "| --- | --- | --- | --- | --- |");
    for kind in qua_and_integral() {
        let Some(o) = sweep.optimal_of(env, kind) else { continue };
        let m = &o.metrics;
        let cost = cost_pct(m.episodic_reward, q.metrics.episodic_reward);
        let _ = writeln!(
            out,
            "| IPO-{} | {:.6} | {} | {:.6} | {:.1e} |",
            kind.name(),
            m.episodic_reward,
            fmt_pct(cost, 3, false),
            m.training_return,
            m.steady_state_error
        );
    }
    out.push('\n');
}

/// The verdict of one model and policy, one line per claim.
fn verdict(out: &mut String, sweep: &SweepData, env: EnvKind, policy: Policy) -> Vec<(String, Outcome)> {
    let mut outcomes = Vec::new();
    if let (Some(o), Some(q)) =
        (sweep.optimal_of(env, RewardKind::Qua), stats::median(&sweep.sample(env, RewardKind::Qua, policy, reward)))
    {
        let gap = (q - o.metrics.episodic_reward) / o.metrics.episodic_reward.abs() * 100.0;
        let _ = writeln!(
            out,
            "- Learning: DDPG-qua's median episodic reward is {} against the optimum's {} ({gap:+.1} %; the issue's goal: within 10 % for the final policy, 5 % for the best).",
            fmt_r(q),
            fmt_r(o.metrics.episodic_reward)
        );
    }
    for claim in claims(sweep, env, policy) {
        let [a, b] = &claim.comparisons;
        let (pa, pb) = (fmt_interval(a.improvement, 2, fmt_p), fmt_interval(b.improvement, 2, fmt_p));
        let [ma, mb] = claim.of.metrics();
        let verdict = claim.outcome.text();
        match claim.of {
            ClaimOf::LowerError(kind) => {
                let ipo = match (sweep.optimal_of(env, kind), sweep.optimal_of(env, RewardKind::Qua)) {
                    (Some(p), Some(q)) => format!(
                        "; at the optimum the integral term costs {} (IPO-{} vs IPO-qua)",
                        fmt_pct(cost_pct(p.metrics.episodic_reward, q.metrics.episodic_reward), 3, false),
                        kind.name()
                    ),
                    _ => String::new(),
                };
                // IASA against the integral term in the reward, on both metrics.
                let rival = if kind.is_iasa() {
                    let against = |base: RewardKind| {
                        let e = compare_with(sweep, env, kind, base, policy, sse, Better::Lower, "steady_state_error");
                        let r = compare_with(sweep, env, kind, base, policy, reward, Better::Higher, "episodic_reward");
                        format!(
                            "P(sse < {b}'s) = {}, P(reward > {b}'s) = {}",
                            fmt_interval(e.improvement, 2, fmt_p),
                            fmt_interval(r.improvement, 2, fmt_p),
                            b = base.name()
                        )
                    };
                    let each: Vec<String> = RewardKind::INTEGRAL.into_iter().map(against).collect();
                    format!("; against the integral term in the reward: {}", each.join("; "))
                } else {
                    String::new()
                };
                let _ = writeln!(
                    out,
                    "- {}: {ma} = {pa}, {mb} = {pb}, median reward cost against qua {} (positive: worse){ipo}{rival} — **{verdict}**.",
                    method_label(kind),
                    claim.cost.map_or("—".into(), |c| fmt_pct(c, 2, true)),
                );
            }
            ClaimOf::AbsJerkier => {
                let ipo = match (sweep.optimal_of(env, RewardKind::Abs), sweep.optimal_of(env, RewardKind::Qua)) {
                    (Some(a), Some(q)) => format!(
                        "; the optimal baselines: peak {:.3} vs {:.3}, total variation {:.3} vs {:.3} {}",
                        a.metrics.rate_peak_after_transient,
                        q.metrics.rate_peak_after_transient,
                        a.metrics.rate_total_variation,
                        q.metrics.rate_total_variation,
                        rate_unit(env)
                    ),
                    _ => String::new(),
                };
                let _ = writeln!(out, "- DDPG-abs: {ma} = {pa}, {mb} = {pb}{ipo} — **{verdict}**.");
            }
            ClaimOf::SmootherThanAbs(kind) => {
                let _ = writeln!(
                    out,
                    "- {} against DDPG-abs: {ma} = {pa}, {mb} = {pb} — **{verdict}**.",
                    method_label(kind)
                );
            }
        }
        outcomes.push((claim.of.text(), claim.outcome));
    }
    out.push('\n');
    outcomes
}

/// One row of the ablation table and of its figure: one option's runs of one method, final
/// policies.
pub struct AblationRow {
    /// The option as shown: "main runs", or the ablation directory's name ("(beyond the paper)"
    /// appended for such options).
    pub option: String,
    pub kind: RewardKind,
    /// The seeds of the runs, ascending (their count is the row's runs).
    pub seeds: Vec<u64>,
    /// Empty for the main seeds, " (seeds …)" for a subset of them, " (not the main seeds)".
    pub seeds_note: String,
    pub sse: Option<Interval>,
    pub reward: Option<Interval>,
    /// P(sse < qua's) against DDPG-qua of the same option; `None` for qua itself.
    pub poi: Option<Interval>,
    /// P(reward > qua's) against DDPG-qua of the same option; `None` for qua itself and for abs,
    /// whose reward is on another scale (−Σ C_abs).
    pub por: Option<Interval>,
    /// The median reward cost against qua's of the same option in percent (positive: worse);
    /// `None` for qua itself and for abs.
    pub cost_pct: Option<f64>,
    /// The PI claim decided on this option's runs by the main verdict's rule ([`pi_outcome`]),
    /// for pi1, pi2 and IASA; `None` for qua and abs.
    pub outcome: Option<Outcome>,
    /// Runs within the success gap of the variant's base optimum (`None`: no optimum).
    pub successes: Option<usize>,
}

impl AblationRow {
    /// The number of runs (seeds) in the row.
    pub fn runs(&self) -> usize {
        self.seeds.len()
    }
}

/// The columns of `ablations.csv`, one row per row of the ablation table.
const ABLATIONS_CSV_HEADER: [&str; 20] = [
    "env",
    "option",
    "method",
    "seeds",
    "seed_list",
    "sse_median",
    "sse_lo",
    "sse_hi",
    "reward_median",
    "reward_lo",
    "reward_hi",
    "cost_pct",
    "p_sse_lower",
    "p_sse_lower_lo",
    "p_sse_lower_hi",
    "p_reward_higher",
    "p_reward_higher_lo",
    "p_reward_higher_hi",
    "pi_claim",
    "successes",
];

/// Write the ablation table as `ablations.csv` (columns [`ABLATIONS_CSV_HEADER`]; an empty cell
/// where the table shows "—"; numbers at full precision; `seed_list` as in the table, with ASCII
/// hyphens for ranges).
pub fn write_ablations_csv(table: &[(EnvKind, Vec<AblationRow>)], path: &Path) -> Result<()> {
    let write = || -> Result<()> {
        let mut w = csv::Writer::from_path(path)?;
        w.write_record(ABLATIONS_CSV_HEADER)?;
        let num = |x: Option<f64>| x.map_or(String::new(), |v| v.to_string());
        let three = |i: Option<Interval>| [num(i.map(|i| i.estimate)), num(i.map(|i| i.lo)), num(i.map(|i| i.hi))];
        for (env, rows) in table {
            for row in rows {
                let mut rec = vec![
                    env.name().to_string(),
                    row.option.clone(),
                    row.kind.name().to_string(),
                    row.runs().to_string(),
                    seed_list(&row.seeds).replace('–', "-"),
                ];
                rec.extend(three(row.sse));
                rec.extend(three(row.reward));
                rec.push(num(row.cost_pct));
                rec.extend(three(row.poi));
                rec.extend(three(row.por));
                rec.push(
                    row.outcome.as_ref().filter(|o| **o != Outcome::NotAssessable).map_or("", Outcome::short).into(),
                );
                rec.push(row.successes.map_or(String::new(), |n| n.to_string()));
                w.write_record(&rec)?;
            }
        }
        w.flush()?;
        Ok(())
    };
    write().with_context(|| format!("cannot write {}", path.display()))
}

/// Every model's ablation rows ([`ablation_rows`]), computed once per report and shared by the
/// table, its figure and `ablations.csv`.
pub fn ablation_table(sweep: &SweepData) -> Vec<(EnvKind, Vec<AblationRow>)> {
    sweep.envs().map(|env| (env, ablation_rows(sweep, env))).collect()
}

/// The ablation rows of one model, in the table's order: the main runs, then each ablation sweep
/// (by directory name), each with its methods in `RewardKind::METHODS` order; a method without
/// runs in an option has no row. Every interval is drawn from a stream named after its row,
/// except the main runs': their medians draw the streams of Tables III/IV and their P(sse <
/// qua's) and P(reward > qua's) the verdict's, so they equal those numbers.
pub fn ablation_rows(sweep: &SweepData, env: EnvKind) -> Vec<AblationRow> {
    let policy = Policy::Final;
    let main_seeds: Vec<u64> = sweep.seeds.clone().collect();
    let mut options: Vec<OptionRuns> = vec![(
        "main runs".into(),
        RewardKind::METHODS
            .into_iter()
            .map(|k| {
                let v = sweep.runs_of(env, k).iter().filter_map(|r| Some((r.seed, r.metrics(policy)?))).collect();
                (k, v)
            })
            .collect(),
    )];
    for a in &sweep.ablations {
        options.push((
            if a.beyond_paper { format!("{} (beyond the paper)", a.option) } else { a.option.clone() },
            RewardKind::METHODS.into_iter().map(|k| (k, a.metrics(env, k, policy))).collect(),
        ));
    }
    let mut rows = Vec::new();
    for (option, cells) in &options {
        let qua_runs = cells.iter().find(|(k, _)| *k == RewardKind::Qua).map_or(&[][..], |(_, v)| &v[..]);
        let qua: Vec<f64> = qua_runs.iter().map(|(_, m)| sse(m)).collect();
        let qua_r: Vec<f64> = qua_runs.iter().map(|(_, m)| reward(m)).collect();
        let main = option == "main runs";
        for (kind, runs) in cells {
            if runs.is_empty() {
                continue;
            }
            let seeds: Vec<u64> = runs.iter().map(|(s, _)| *s).collect();
            let seeds_note = if seeds == main_seeds {
                String::new()
            } else if seeds.iter().all(|x| main_seeds.contains(x)) {
                format!(" (seeds {})", seed_list(&seeds))
            } else {
                " (not the main seeds)".into()
            };
            let e: Vec<f64> = runs.iter().map(|(_, m)| sse(m)).collect();
            let r: Vec<f64> = runs.iter().map(|(_, m)| reward(m)).collect();
            let what = format!("ablation-{option}-{}", kind.name());
            // The main runs' medians draw Table III/IV's streams (`cell_stats`' labels) and their
            // comparisons the verdict's (`compare`'s), so they repeat those numbers exactly.
            let cell = if main { kind.name().to_string() } else { what.clone() };
            let interval = |xs: &[f64], metric: &str| {
                stats::interval_of(xs, stats::median, REPS, &label(env, &cell, policy, metric, "median"))
            };
            let vs = if main { format!("{}-vs-qua", kind.name()) } else { what.clone() };
            let compare_qua = |c: &[f64], base: &[f64], better: Better, metric: &str| {
                if *kind == RewardKind::Qua {
                    return None;
                }
                stats::improvement_interval(c, base, better, REPS, &label(env, &vs, policy, metric, "poi"))
            };
            let poi = compare_qua(&e, &qua, Better::Lower, "steady_state_error");
            // abs's reward is −Σ C_abs, another scale: its reward is not compared with qua's.
            let same_base = *kind != RewardKind::Abs;
            let por = compare_qua(&r, &qua_r, Better::Higher, "episodic_reward").filter(|_| same_base);
            let cost_pct = match (*kind != RewardKind::Qua && same_base, stats::median(&r), stats::median(&qua_r)) {
                (true, Some(p), Some(q)) => Some(cost_pct(p, q)),
                _ => None,
            };
            let outcome = (kind.has_integral() || kind.is_iasa()).then(|| match (&poi, &por, cost_pct) {
                (Some(ei), Some(ri), Some(c)) => pi_decision(ei, ri, c, e.len().min(qua.len())),
                _ => Outcome::NotAssessable,
            });
            rows.push(AblationRow {
                option: option.clone(),
                kind: *kind,
                seeds,
                seeds_note,
                sse: interval(&e, "steady_state_error"),
                reward: interval(&r, "episodic_reward"),
                poi,
                por,
                cost_pct,
                outcome,
                successes: sweep
                    .base_optimum(env, *kind)
                    .map(|o| r.iter().filter(|&&x| is_success(x, o.metrics.episodic_reward)).count()),
            });
        }
    }
    rows
}

/// The ablation table: each option's sweep × variant, beside the main runs; below each model's
/// rows its figure, when `figures` holds one.
fn ablation_section(out: &mut String, sweep: &SweepData, table: &[(EnvKind, Vec<AblationRow>)], figures: &[Figure]) {
    let _ = writeln!(out, "## Ablations\n");
    if sweep.ablations.is_empty() {
        let _ = writeln!(
            out,
            "No ablation sweeps were found (a directory `ablations/<option>/` beside `runs/`, each a `pireward reproduce --out DIR/ablations/<option> --set <option's key>=…` over the same seeds): no numbers.\n"
        );
        return;
    }
    let _ = writeln!(
        out,
        "Each option switched on for all four variants, final policies; `main runs` are this sweep's own. The cost (of the median reward, positive: worse), P(sse < qua's) and P(reward > qua's) compare with DDPG-qua **of the same option**, and the PI claim is decided on them by the verdict's rule (above); the main runs' intervals are the verdict's. Also in `ablations.csv`.\n"
    );
    let _ = writeln!(out, "| Model | Option | Method | seeds | sse median [95 % CI] | reward median [95 % CI] | cost vs qua's | P(sse < qua's) [95 % CI] | P(reward > qua's) [95 % CI] | PI claim | successes |");
    let _ = writeln!(out, "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for (env, rows) in table {
        for row in rows {
            let vs = |i: Option<Interval>| {
                if row.kind == RewardKind::Qua {
                    "—".into()
                } else {
                    fmt_interval(i, 2, fmt_p)
                }
            };
            let ok = row.successes.map_or("—".into(), |n| format!("{n} of {}", row.runs()));
            let cost = row.cost_pct.map_or("—".into(), |c| fmt_pct(c, 1, true));
            let claim = row.outcome.as_ref().map_or("—", Outcome::short);
            let _ = writeln!(
                out,
                "| {} | {} | {} | {}{} | {} | {} | {cost} | {} | {} | {claim} | {ok} |",
                model_title(*env),
                row.option,
                method_label(row.kind),
                row.runs(),
                row.seeds_note,
                fmt_interval(row.sse, row.runs(), fmt_e),
                fmt_interval(row.reward, row.runs(), fmt_r),
                vs(row.poi),
                vs(row.por),
            );
        }
    }
    out.push('\n');
    for f in figures.iter().filter(|f| matches!(f.place, Place::Ablations(_))) {
        let _ = writeln!(out, "![{}](figures/{})\n\n*{}*\n", f.caption, f.file, f.caption);
    }
}

/// One option's cells for the selection rule: per variant, its runs' (seed, metrics).
type Cells = Vec<(RewardKind, Vec<(u64, Metrics)>)>;

/// One row of the selection table: option, seeds, (gaps per variant, final score), best score.
type SelectionRow = (String, usize, Option<(Vec<f64>, f64)>, Option<f64>);

/// The selection rule's score of one option (docs/recipe.md): per variant the median over seeds
/// of the normalised gap `(J_opt − J)/|J_opt|` of the base episodic reward against the variant's
/// base optimum, then the median over the variants. `None` when a variant has no runs or no
/// optimum (the rule needs all of them).
pub fn selection_score(sweep: &SweepData, env: EnvKind, cells: &Cells) -> Option<(Vec<f64>, f64)> {
    let mut gaps = Vec::new();
    for (kind, runs) in cells {
        let opt = sweep.base_optimum(env, *kind)?.metrics.episodic_reward;
        if runs.is_empty() {
            return None;
        }
        let g: Vec<f64> = runs.iter().map(|(_, m)| (opt - m.episodic_reward) / opt.abs()).collect();
        gaps.push(stats::median(&g)?);
    }
    let score = stats::median(&gaps)?;
    Some((gaps, score))
}

/// The recipe selection of docs/recipe.md, computed: for the main runs (restricted to the seeds
/// the options were run on, so every row compares the same seeds) and each option, the
/// normalised final gap per variant, its median over the variants (the score, lower is
/// better) and the same on the best policies (the tie-break: scores within 1 % of the
/// winner's). The winner is marked; the chosen values then apply to all variants of that model.
fn selection_section(out: &mut String, sweep: &SweepData, envs: &[EnvKind]) {
    if sweep.ablations.is_empty() {
        return;
    }
    let _ = writeln!(
        out,
        "## Recipe selection (the rule of docs/recipe.md, computed)
"
    );
    let _ = writeln!(
        out,
        "Per option: each variant's median over seeds of the normalised final gap (J_opt − J)/|J_opt| of the base episodic reward (qua, pi1, pi2 against IPO-qua; abs against IPO-abs; the rival IASA, when the options were run with it, as a fifth variant against IPO-qua), then the **score**, the median over the variants (lower is better); scores within 1 % of the lowest are tied and broken by the same score on the best policies. Every row is restricted to the seeds all options share (`seeds`: the fewest a variant has in that row; 0 = a variant missing, no score); an option that shares no seed with the main runs (a test on fresh seeds) is not an option of the search and is named below the table. Options beyond the paper (warm start, observing t/T and c_I) are never candidates and are left out.\n"
    );
    // IASA counts as a fifth variant (docs/recipe.md) once the search ran it; a search of the
    // four variants alone is scored over those four, as it was planned.
    // Only when every candidate option holds IASA runs (on every model it covers): a row without
    // them would have no score.
    let candidates: Vec<&crate::results::Ablation> = sweep.ablations.iter().filter(|a| !a.beyond_paper).collect();
    let covers = |a: &crate::results::Ablation, env: EnvKind| a.runs.iter().any(|r| r.0 == env);
    let with_iasa = !candidates.is_empty()
        && candidates.iter().all(|a| {
            envs.iter()
                .filter(|env| covers(a, **env))
                .all(|env| !a.metrics(*env, RewardKind::Iasa, Policy::Final).is_empty())
        });
    let kinds: Vec<RewardKind> = RewardKind::METHODS.into_iter().filter(|k| with_iasa || !k.is_iasa()).collect();
    let head: Vec<String> = kinds.iter().map(|k| format!("gap {}", k.name())).collect();
    let mut held_out: Vec<String> = Vec::new();
    let mut confirm: Vec<String> = Vec::new();
    let mut no_common: Vec<&str> = Vec::new();
    let mut apart_lines: Vec<String> = Vec::new();
    let mut table: Vec<String> = Vec::new();
    let seeds_of = |a: &crate::results::Ablation, env: EnvKind| -> Vec<u64> {
        let mut s: Vec<u64> = a.runs.iter().filter(|r| r.0 == env).map(|r| r.2).collect();
        s.sort_unstable();
        s.dedup();
        s
    };
    for env in envs {
        // An option sharing no seed with the main runs (a test on fresh seeds) is not an option
        // of this search: it is left out, named, rather than emptying every row's shared seeds.
        let main_seeds: Vec<u64> = {
            let mut s: Vec<u64> = sweep.runs.iter().filter(|r| r.env == *env).map(|r| r.seed).collect();
            s.sort_unstable();
            s.dedup();
            s
        };
        let (search, apart): (Vec<&crate::results::Ablation>, Vec<&crate::results::Ablation>) = candidates
            .iter()
            .filter(|a| covers(a, *env))
            .partition(|a| main_seeds.is_empty() || seeds_of(a, *env).iter().any(|s| main_seeds.contains(s)));
        if !apart.is_empty() {
            let named: Vec<String> =
                apart.iter().map(|a| format!("`{}` (seeds {})", a.option, seed_list(&seeds_of(a, *env)))).collect();
            apart_lines.push(format!(
                "{}: left out of the search, sharing no seed with the main runs (seeds {}): {}. An option on other seeds is a test, read in the ablation table above.{}",
                model_title(*env),
                seed_list(&main_seeds),
                named.join(", "),
                if search.is_empty() { " No option is left, so the rule has nothing to choose." } else { "" }
            ));
        }
        if search.is_empty() {
            continue;
        }
        // The seeds every option of the search was run on, so every row compares the same
        // seeds (an option run on more seeds is restricted too).
        let seeds: Vec<u64> = {
            let mut common: Option<Vec<u64>> = None;
            for a in &search {
                let s = seeds_of(a, *env);
                common = Some(match common {
                    None => s,
                    Some(c) => c.into_iter().filter(|x| s.contains(x)).collect(),
                });
            }
            common.unwrap_or_default()
        };
        // Every row's cells on the given seeds: the main runs first, then each candidate.
        let cells_on = |seeds: &[u64], policy: Policy| -> Vec<(String, Cells)> {
            let mut v: Vec<(String, Cells)> = vec![(
                "main runs".into(),
                kinds
                    .iter()
                    .map(|&k| {
                        let r = sweep
                            .runs_of(*env, k)
                            .iter()
                            .filter(|r| seeds.contains(&r.seed))
                            .filter_map(|r| Some((r.seed, r.metrics(policy)?)))
                            .collect();
                        (k, r)
                    })
                    .collect(),
            )];
            for a in &search {
                let cells = kinds
                    .iter()
                    .map(|&k| {
                        let r = a.metrics(*env, k, policy).into_iter().filter(|(s, _)| seeds.contains(s)).collect();
                        (k, r)
                    })
                    .collect();
                v.push((a.option.clone(), cells));
            }
            v
        };
        if seeds.is_empty() {
            no_common.push(model_title(*env));
        }
        let cells_of = |policy: Policy| cells_on(&seeds, policy);
        let finals = cells_of(Policy::Final);
        let bests = cells_of(Policy::Best);
        let rows: Vec<SelectionRow> = finals
            .iter()
            .zip(&bests)
            .map(|((name, f), (_, b))| {
                let n = f.iter().map(|(_, r)| r.len()).min().unwrap_or(0);
                (name.clone(), n, selection_score(sweep, *env, f), selection_score(sweep, *env, b).map(|x| x.1))
            })
            .collect();
        let chosen = choose(&rows.iter().map(|r| (r.2.as_ref().map(|x| x.1), r.3)).collect::<Vec<_>>());
        for (i, (name, n, fin, best)) in rows.iter().enumerate() {
            let gaps = match fin {
                Some((g, _)) => g.iter().map(|x| format!("{x:.3}")).collect::<Vec<_>>().join(" | "),
                None => vec!["—"; kinds.len()].join(" | "),
            };
            table.push(format!(
                "| {} | {name} | {n} | {gaps} | {} | {} | {} |",
                model_title(*env),
                fin.as_ref().map_or("—".into(), |x| format!("{:.3}", x.1)),
                best.map_or("—".into(), |x| format!("{x:.3}")),
                if chosen == Some(i) { "**yes**" } else { "" }
            ));
        }
        // The held-out check: the rows run on more seeds than the shared ones, scored by the
        // same rule on the extra seeds they all have, which took no part in the choice.
        let mut every: Vec<u64> = main_seeds.clone();
        for a in &search {
            every.extend(a.runs.iter().filter(|r| r.0 == *env).map(|r| r.2));
        }
        every.sort_unstable();
        every.dedup();
        let extra: Vec<Vec<u64>> = cells_on(&every, Policy::Final)
            .iter()
            .map(|(_, cells)| {
                let mut have: Vec<u64> = every.iter().copied().filter(|s| !seeds.contains(s)).collect();
                for (_, runs) in cells {
                    have.retain(|s| runs.iter().any(|(x, _)| x == s));
                }
                have
            })
            .collect();
        let with_extra: Vec<usize> = (0..extra.len()).filter(|&i| !extra[i].is_empty()).collect();
        let mut common: Vec<u64> = with_extra.first().map(|&i| extra[i].clone()).unwrap_or_default();
        for &i in &with_extra {
            common.retain(|s| extra[i].contains(s));
        }
        if with_extra.len() >= 2 && !common.is_empty() {
            let union: Vec<u64> = {
                let mut u: Vec<u64> = seeds.iter().chain(&common).copied().collect();
                u.sort_unstable();
                u
            };
            let held = cells_on(&common, Policy::Final);
            let both = cells_on(&union, Policy::Final);
            let scores: Vec<Option<f64>> =
                with_extra.iter().map(|&i| selection_score(sweep, *env, &held[i].1).map(|x| x.1)).collect();
            let low = scores.iter().flatten().copied().fold(f64::INFINITY, f64::min);
            for (j, &i) in with_extra.iter().enumerate() {
                let fmt = |x: Option<f64>| x.map_or("—".to_string(), |x| format!("{x:.3}"));
                held_out.push(format!(
                    "| {} | {} | {} | {} | {} | {} | {} |",
                    model_title(*env),
                    held[i].0,
                    seed_list(&seeds),
                    fmt(rows[i].2.as_ref().map(|x| x.1)),
                    seed_list(&common),
                    if scores[j] == Some(low) { format!("**{}**", fmt(scores[j])) } else { fmt(scores[j]) },
                    fmt(selection_score(sweep, *env, &both[i].1).map(|x| x.1))
                ));
            }
        }
        // The confirmation step of docs/recipe.md: an option the rule chooses over the main runs
        // is adopted only if it also beats them on held-out seeds both were run on.
        match chosen {
            Some(0) => confirm.push(format!(
                "- {}: the main runs (the defaults) are the rule's choice; nothing to confirm.",
                model_title(*env)
            )),
            Some(c) => {
                let name = &rows[c].0;
                let pair: Vec<u64> = extra[c].iter().copied().filter(|s| extra[0].contains(s)).collect();
                if pair.is_empty() && extra[0].is_empty() {
                    // Neither has seeds beyond the choice's: name fresh ones, past every seed run.
                    let next = candidates
                        .iter()
                        .flat_map(|a| seeds_of(a, *env))
                        .chain(main_seeds.iter().copied())
                        .max()
                        .map_or(0, |m| m + 1);
                    confirm.push(format!(
                        "- {}: the rule chooses `{name}` on seeds {}; **not confirmed yet**: the main runs have no seeds beyond those, so run both on fresh seeds (for example `--first-seed {next} --seeds {}`).",
                        model_title(*env),
                        seed_list(&seeds),
                        seeds.len()
                    ));
                } else if pair.is_empty() {
                    confirm.push(format!(
                        "- {}: the rule chooses `{name}`; **not confirmed yet**: it has no held-out seeds in common with the main runs (run it on seeds {} too).",
                        model_title(*env),
                        seed_list(&extra[0])
                    ));
                } else {
                    let held = cells_on(&pair, Policy::Final);
                    let (sc, sm) = (
                        selection_score(sweep, *env, &held[c].1).map(|x| x.1),
                        selection_score(sweep, *env, &held[0].1).map(|x| x.1),
                    );
                    let verdict = match (sc, sm) {
                        (Some(a), Some(b)) if a < b => "**confirmed**: adopt it",
                        (Some(_), Some(_)) => "**not confirmed**: the defaults stay",
                        _ => "no score on the held-out seeds",
                    };
                    let fmt = |x: Option<f64>| x.map_or("—".to_string(), |x| format!("{x:.3}"));
                    confirm.push(format!(
                        "- {}: the rule chooses `{name}` on seeds {}; on the held-out seeds {} it scores {} against the main runs' {}: {verdict}.",
                        model_title(*env),
                        seed_list(&seeds),
                        seed_list(&pair),
                        fmt(sc),
                        fmt(sm)
                    ));
                }
            }
            None => {}
        }
    }
    if !table.is_empty() {
        let _ =
            writeln!(out, "| Model | Option | seeds | {} | score (final) | score (best) | chosen |", head.join(" | "));
        let _ = writeln!(out, "| --- | --- | --- |{} --- | --- | --- |", " --- |".repeat(kinds.len()));
        for line in table {
            let _ = writeln!(out, "{line}");
        }
        out.push('\n');
    }
    for line in apart_lines {
        let _ = writeln!(out, "{line}\n");
    }
    if !no_common.is_empty() {
        let _ = writeln!(
            out,
            "{}: no seed is shared by all the options, so no row has a score and the rule chooses nothing. The rule compares options of a search, each run on the same seeds; options on other seeds (a held-out subset, fresh seeds) are not such a search.\n",
            no_common.join(", ")
        );
    }
    if !held_out.is_empty() {
        let _ = writeln!(
            out,
            "**Held-out check** (not part of the rule): the rows that were also run on seeds beyond the shared ones, scored by the same rule on the extra seeds they all have, which took no part in the choice (the lowest in bold), and on all their seeds together. A choice that does not hold on the held-out seeds was decided by the seeds' luck.\n"
        );
        let _ = writeln!(out, "| Model | Option | chosen on seeds | score | held-out seeds | score (held out) | score (all these seeds) |");
        let _ = writeln!(out, "| --- | --- | --- | --- | --- | --- | --- |");
        for line in held_out {
            let _ = writeln!(out, "{line}");
        }
        out.push('\n');
    }
    if !confirm.is_empty() {
        let _ = writeln!(
            out,
            "**Confirmation** (docs/recipe.md, the rule's last step since session 5): an option chosen over the main runs is adopted only if it also beats them on seeds that took no part in the choice.\n"
        );
        for line in confirm {
            let _ = writeln!(out, "{line}");
        }
        out.push('\n');
    }
}

/// The rule's winner among `(final score, best score)` rows: the lowest final score; scores
/// within 1 % of it (relative) are tied and the lowest best score among them wins. Rows
/// without a score take no part; `None` when no row has one.
pub fn choose(rows: &[(Option<f64>, Option<f64>)]) -> Option<usize> {
    let low = rows.iter().filter_map(|r| r.0).filter(|x| x.is_finite()).fold(f64::INFINITY, f64::min);
    if !low.is_finite() {
        return None;
    }
    let tied: Vec<usize> =
        (0..rows.len()).filter(|&i| rows[i].0.is_some_and(|x| x.is_finite() && x <= low + 0.01 * low.abs())).collect();
    tied.iter().copied().min_by(|&a, &b| {
        let ka = rows[a].1.unwrap_or(f64::INFINITY);
        let kb = rows[b].1.unwrap_or(f64::INFINITY);
        ka.total_cmp(&kb).then(a.cmp(&b))
    })
}

/// `1 run`, `2 runs`: a count with its noun in the right number.
fn counted(n: usize, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}

/// `0–4` for a contiguous run of seeds, else the list.
pub(crate) fn seed_list(seeds: &[u64]) -> String {
    match (seeds.first(), seeds.last()) {
        (Some(a), Some(b)) if b - a + 1 == seeds.len() as u64 && seeds.windows(2).all(|w| w[1] == w[0] + 1) => {
            if a == b {
                a.to_string()
            } else {
                format!("{a}–{b}")
            }
        }
        _ => seeds.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(", "),
    }
}

/// `0–9` (or `40` for one seed) for the main runs' seeds.
fn seeds_text(seeds: &std::ops::Range<u64>) -> String {
    if seeds.end - seeds.start == 1 {
        seeds.start.to_string()
    } else {
        format!("{}–{}", seeds.start, seeds.end - 1)
    }
}

/// The verdict section (returned) and, written to `o`, the **Outcome** lines that lead a report
/// with each claim's one-word outcome.
fn outcome_and_verdicts(o: &mut String, sweep: &SweepData, envs: &[EnvKind]) -> String {
    let mut verdicts = String::from("## Verdict (computed from the intervals)\n\n");
    let _ = writeln!(
        verdicts,
        "A PI variant's claim is **reproduced** only when the 95 % interval of P(sse_PI < sse_qua) lies above 0.5 and its median episodic reward is within {COST_LIMIT_PCT} % of DDPG-qua's (the paper's cost); **contradicted** when that interval lies below 0.5, or when the interval of P(reward_PI > reward_qua) lies below 0.5 at a median cost above {COST_LIMIT_PCT} % whatever the error does (the claim's \"at little reward cost\" is then reliably false); otherwise **inconclusive**, with the seeds per variant that would be expected to decide it if the interval shrank as 1/√n around the same estimate. The abs claim is reproduced when both intervals of P(abs > qua) on the fluctuation metrics lie above 0.5, contradicted when both lie below. A PI variant's \"without the jerky control of abs\" is reproduced (smoother than abs) when neither interval of P(PI < abs) on the fluctuation metrics lies below 0.5 and at least one lies above, contradicted (jerkier) when neither lies above and at least one below, mixed when one lies above and the other below.\n"
    );
    let mut outcomes = Vec::new();
    for env in envs {
        for policy in [Policy::Final, Policy::Best] {
            let _ = writeln!(verdicts, "### {} — {} policy\n", model_title(*env), policy.name());
            outcomes.push((*env, policy, verdict(&mut verdicts, sweep, *env, policy)));
        }
    }
    let _ = writeln!(o, "**Outcome** (details in the Verdict section):\n");
    for (env, policy, list) in &outcomes {
        let items: Vec<String> =
            list.iter().map(|(claim, outcome)| format!("{claim} — **{}**", outcome.text())).collect();
        let _ = writeln!(o, "- {}, {} policy: {}", model_title(*env), policy.name(), items.join("; "));
    }
    verdicts
}

/// Per model: Tables III/IV (final and best policies), the probability of improvement over qua,
/// the success rates and the optimum under each objective.
fn paper_tables(o: &mut String, sweep: &SweepData, envs: &[EnvKind], figures: &[Figure]) {
    for env in envs {
        let n = if *env == EnvKind::Acc { "III" } else { "IV" };
        for policy in [Policy::Final, Policy::Best] {
            let _ = writeln!(o, "## Table {n} — {} ({} policy)\n", model_title(*env), policy.name());
            paper_table(o, sweep, *env, policy);
        }
        for f in figures.iter().filter(|f| f.place == Place::Tables(*env)) {
            let _ = writeln!(o, "![{}](figures/{})\n\n*{}*\n", f.caption, f.file, f.caption);
        }
        let _ = writeln!(o, "### {}: probability of improvement over DDPG-qua\n", model_title(*env));
        improvement_table(o, sweep, *env);
        let _ = writeln!(
            o,
            "### {}: success rates (base episodic reward within {:.0} % of the base optimum)\n",
            model_title(*env),
            SUCCESS_GAP * 100.0
        );
        success_table(o, sweep, *env);
        let _ = writeln!(o, "### {}: the optimum under each objective\n", model_title(*env));
        let _ = writeln!(
            o,
            "IPO-pi1 and IPO-pi2 minimise the PI-augmented cost itself (docs/spec.md §6): the base reward they give up against IPO-qua is what the integral term costs a perfect learner, the yardstick for \"at little reward cost\".\n"
        );
        optimum_table(o, sweep, *env);
    }
}

/// The rate-fluctuation medians of every method (and the optima).
fn rate_section(o: &mut String, sweep: &SweepData, envs: &[EnvKind]) {
    let _ = writeln!(o, "## Rate fluctuations\n");
    let _ = writeln!(
        o,
        "The rate is the jerk (ACC, m/s³) or the wheel-angle rate (lane change, rad/s) of the evaluation episode; median over seeds. `rate_peak` is the plain max |rate| (on ACC always the first step's 5 m/s³), `after transient` the max over t ≥ T/10, `TV` the total variation.\n"
    );
    let _ = writeln!(
        o,
        "| Model | Method | peak final | after transient final | TV final | after transient best | TV best |"
    );
    let _ = writeln!(o, "| --- | --- | --- | --- | --- | --- | --- |");
    let f3 = |x: Option<f64>| x.map_or("—".into(), |x| format!("{x:.3}"));
    for env in envs {
        for kind in RewardKind::ALL {
            if let Some(opt) = sweep.optimal_of(*env, kind) {
                let m = &opt.metrics;
                let _ = writeln!(
                    o,
                    "| {} | IPO-{} | {:.3} | {:.3} | {:.3} | — | — |",
                    model_title(*env),
                    kind.name(),
                    m.rate_peak,
                    m.rate_peak_after_transient,
                    m.rate_total_variation
                );
            }
        }
        for kind in methods(sweep, *env) {
            let med = |p: Policy, f: fn(&Metrics) -> f64| stats::median(&sweep.sample(*env, kind, p, f));
            let _ = writeln!(
                o,
                "| {} | {} | {} | {} | {} | {} | {} |",
                model_title(*env),
                method_label(kind),
                f3(med(Policy::Final, |m| m.rate_peak)),
                f3(med(Policy::Final, peak_after)),
                f3(med(Policy::Final, total_variation)),
                f3(med(Policy::Best, peak_after)),
                f3(med(Policy::Best, total_variation))
            );
        }
    }
    o.push('\n');
}

/// One row per run: its final and best policies' main metrics and its wall time.
fn per_seed_section(o: &mut String, sweep: &SweepData, envs: &[EnvKind]) {
    let _ = writeln!(o, "## Per-seed values\n");
    let _ = writeln!(
        o,
        "| Model | Method | seed | sse final [m] | reward final | peak after transient final | TV final | best episode | sse best [m] | reward best | run wall [s] |"
    );
    let _ = writeln!(o, "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for env in envs {
        for kind in methods(sweep, *env) {
            for r in sweep.runs_of(*env, kind) {
                let f = r.metrics(Policy::Final).expect("a final policy always exists");
                let b = r.metrics(Policy::Best);
                let _ = writeln!(
                    o,
                    "| {} | {} | {} | {:.3e} | {:.4} | {:.3} | {:.3} | {} | {} | {} | {:.1} |",
                    model_title(*env),
                    method_label(kind),
                    r.seed,
                    f.steady_state_error,
                    f.episodic_reward,
                    f.rate_peak_after_transient,
                    f.rate_total_variation,
                    r.summary.best_episode.map_or("—".into(), |e| e.to_string()),
                    b.map_or("—".into(), |b| format!("{:.3e}", b.steady_state_error)),
                    b.map_or("—".into(), |b| format!("{:.4}", b.episodic_reward)),
                    r.summary.wall_seconds
                );
            }
        }
    }
    o.push('\n');
}

/// The report's list of methods: the statistics, the metrics, success, the policy shown.
fn method_lines(o: &mut String) {
    let _ = writeln!(
        o,
        "- **Statistics** (Agarwal et al., \"Deep RL at the edge of the statistical precipice\", NeurIPS 2021; the estimators of their `rliable` library): per cell the **median** and the **IQM** (interquartile mean, the 25 % trimmed mean) over seeds, each with a **95 % stratified-bootstrap percentile interval** ({REPS} resamples, drawn from a stream named after the cell, so the report is bit-reproducible); the **probability of improvement** P(X < Y) of one variant's runs over qua's (the Mann–Whitney U statistic over n·m, ties counted as one half) with its bootstrap interval. The paper reports a single run per cell.\n- Steady-state error = |err_T| of the final state; episodic reward = −Σ C_base (C_qua for qua/pi1/pi2, C_abs for abs); the fluctuation metrics (docs/spec.md §5): the rate's peak after the initial transient (t ≥ T/10) and its total variation Σ|rate_(t+1) − rate_t|.\n- **Success** of a run: its base episodic reward within {:.0} % of its variant's base optimum (IPO-qua for qua, pi1 and pi2; IPO-abs for abs).\n- **Policy shown:** the headline tables use the **final** policy (the actor at the end of training); the best policy (the best base episodic reward over the evaluations, selected by reward only, never by steady-state error) follows.\n",
        SUCCESS_GAP * 100.0
    );
}

/// The text of a pooled `report.md` (`pireward pool`): `header`, then the report's statistics,
/// outcome, tables (with `figures` placed beside them), verdicts, rate fluctuations and per-seed
/// values, computed by the functions that write `reproduce`'s report.
pub fn pooled_report_text(sweep: &SweepData, figures: &[Figure], header: &str) -> String {
    let mut o = header.to_string();
    let envs: Vec<EnvKind> = sweep.envs().collect();
    method_lines(&mut o);
    let verdicts = outcome_and_verdicts(&mut o, sweep, &envs);
    o.push('\n');
    paper_tables(&mut o, sweep, &envs, figures);
    o.push_str(&verdicts);
    rate_section(&mut o, sweep, &envs);
    per_seed_section(&mut o, sweep, &envs);
    o
}

/// Write `report.md`, with the ablation rows of [`ablation_table`].
pub fn write_report(
    sweep: &SweepData,
    figures: &[Figure],
    ablations: &[(EnvKind, Vec<AblationRow>)],
    path: &Path,
) -> Result<()> {
    fs::write(path, report_text_with(sweep, figures, ablations))
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The text of `report.md` (computes the ablation rows itself; the tests' shorthand).
#[cfg(test)]
pub fn report_text(sweep: &SweepData, figures: &[Figure]) -> String {
    report_text_with(sweep, figures, &ablation_table(sweep))
}

/// The text of `report.md` from rows already computed by [`ablation_table`].
pub fn report_text_with(sweep: &SweepData, figures: &[Figure], ablations: &[(EnvKind, Vec<AblationRow>)]) -> String {
    let mut o = String::new();
    let envs: Vec<EnvKind> = sweep.envs().collect();
    let _ = writeln!(o, "# Reproduction of the paper's Tables III and IV\n");
    let _ = writeln!(
        o,
        "Written by `pireward reproduce`; every number below is computed from the run directories under `runs/` and the optimal baseline under `optimal/` (also in `table.csv`). Nothing here is written by hand.\n"
    );
    let _ = writeln!(o, "- Models: {}", envs.iter().map(|e| model_title(*e)).collect::<Vec<_>>().join(", "));
    let _ = writeln!(
        o,
        "- Seeds: {} ({} per variant), {} at a time",
        seeds_text(&sweep.seeds),
        sweep.seed_count(),
        counted(sweep.jobs, "training run", "training runs")
    );
    for env in &envs {
        let c = sweep.config(*env);
        let _ = writeln!(
            o,
            "- {}: {} environment steps per run (default: {}), evaluation every {} steps, actor lr {:e}, critic lr {:e}, γ {} (every value: each run's config.toml)",
            model_title(*env),
            c.train.env_steps,
            default_env_steps(*env),
            c.train.eval_every_steps,
            c.ddpg.actor_lr,
            c.ddpg.critic_lr,
            c.ddpg.gamma
        );
    }
    if !sweep.overrides.is_empty() {
        let _ = writeln!(o, "- Overrides: `{}`", sweep.overrides.join("`, `"));
    }
    method_lines(&mut o);

    // The verdicts are computed first so their one-word outcomes can lead the report.
    let verdicts = outcome_and_verdicts(&mut o, sweep, &envs);
    if sweep.seed_count() == 1 {
        let _ = writeln!(o, "- a single seed per variant: no interval says anything");
    }
    o.push('\n');

    paper_tables(&mut o, sweep, &envs, figures);
    o.push_str(&verdicts);
    ablation_section(&mut o, sweep, ablations, figures);
    selection_section(&mut o, sweep, &envs);

    rate_section(&mut o, sweep, &envs);
    learning_section(&mut o, sweep, &envs);

    let _ = writeln!(o, "## Figures\n");
    let _ = writeln!(
        o,
        "Each variant's line is its median seed (the seed whose episodic reward is the median, lower middle for an even count); the shaded band spans all seeds (min to max per step). The optimal baselines are the black (IPO-qua) and dashed grey (IPO-abs) lines. The embedded figures show the final policies; the best policies' versions are linked below them.\n"
    );
    for f in figures.iter().filter(|f| f.policy == Policy::Final && f.place == Place::Figures) {
        let _ = writeln!(o, "![{}](figures/{})\n\n*{}*\n", f.caption, f.file, f.caption);
    }
    let best: Vec<String> = figures
        .iter()
        .filter(|f| f.policy == Policy::Best)
        .map(|f| format!("[{}](figures/{})", f.file, f.file))
        .collect();
    if !best.is_empty() {
        let _ = writeln!(o, "Best policies: {}\n", best.join(", "));
    }

    per_seed_section(&mut o, sweep, &envs);
    let t = &sweep.timing;
    let run_seconds: f64 = sweep.runs.iter().map(|r| r.summary.wall_seconds).sum();
    let _ = writeln!(o, "## Wall time\n");
    let _ = writeln!(
        o,
        "- This invocation: **{:.1} s ({:.1} min)** with {} at a time on {} cores: {} trained from scratch, {} resumed, {} skipped as complete{}.",
        t.wall_seconds,
        t.wall_seconds / 60.0,
        counted(sweep.jobs, "run", "runs"),
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        counted(t.trained, "run", "runs"),
        t.resumed,
        t.skipped,
        if t.interrupted { "; interrupted" } else { "" }
    );
    let _ = writeln!(
        o,
        "- Sum of the runs' own wall times (summary.json `wall_seconds`, the last invocation of each run): {:.1} s ({:.1} core-minutes).",
        run_seconds,
        run_seconds / 60.0
    );
    let is_default = envs.len() == 2
        && sweep.seeds == (0..crate::cli::DEFAULT_SEEDS)
        && sweep.overrides.is_empty()
        && envs.iter().all(|e| sweep.config(*e).train.env_steps == default_env_steps(*e));
    if t.skipped > 0 || t.resumed > 0 {
        let _ = writeln!(
            o,
            "- Runs were skipped or resumed, so this invocation's wall time is not the cost of the whole sweep; from scratch it would take about Σ run wall / jobs ≈ {:.1} min at {} (if the runs pack evenly).",
            run_seconds / 60.0 / sweep.jobs as f64,
            counted(sweep.jobs, "job", "jobs")
        );
    } else if is_default {
        let met = if t.wall_seconds <= 900.0 { "met" } else { "**not met**" };
        let _ = writeln!(o, "- Target for this default sweep: at most 15 min on a 2-core machine — {met}.");
    }
    o.push('\n');

    if !sweep.missing.is_empty() || !t.failed.is_empty() {
        let _ = writeln!(o, "## Missing or failed runs\n");
        for m in sweep.missing.iter().chain(&t.failed) {
            let _ = writeln!(o, "- {m}");
        }
        o.push('\n');
    }
    let _ = writeln!(o, "## Optimal baseline\n");
    for opt in &sweep.optimal {
        let _ = writeln!(
            o,
            "- {} IPO-{}: episodic reward {:.4}, steady-state error {:.2e}, solver converged: {} (`optimal/{}-{}/`)",
            model_title(opt.env),
            opt.kind.name(),
            opt.metrics.episodic_reward,
            opt.metrics.steady_state_error,
            opt.converged,
            opt.env.name(),
            opt.kind.name()
        );
    }
    o
}

#[cfg(test)]
mod tests {
    use pireward::{Metrics, RewardKind};

    use super::*;
    use crate::config::{self, Source};
    use crate::results::{OptimalData, RunData, Series, SweepTiming};
    use crate::rundir::Summary;

    fn metrics(sse: f64, reward: f64, peak: f64, tv: f64) -> Metrics {
        Metrics::from_values([sse, sse, reward, reward, 5.0, 1.0, peak, tv])
    }

    fn summary(env: EnvKind, kind: RewardKind, seed: u64, m: Metrics) -> Summary {
        Summary {
            env: env.name().into(),
            reward: kind.name().into(),
            learner: "ddpg".into(),
            seed,
            episodes: 3,
            env_steps_budget: 1800,
            env_steps: 1800,
            updates: 100,
            rounds: 3,
            metrics: m,
            best_episode: Some(2),
            best: Some(m),
            average: None,
            params_digest: "p".into(),
            curve_digest: "c".into(),
            config_hash: "h".into(),
            wall_seconds: 1.0,
            updates_per_second: 100.0,
        }
    }

    /// Ten seeds per variant on ACC: `f(kind, seed)` gives each run's metrics.
    fn sweep(f: impl Fn(RewardKind, u64) -> Metrics) -> SweepData {
        let env = EnvKind::Acc;
        let cfg = config::load(env, &Source::Default(env), &[]).unwrap();
        let mut runs = Vec::new();
        for kind in RewardKind::ALL {
            for seed in 0..10 {
                let m = f(kind, seed);
                runs.push(RunData {
                    env,
                    kind,
                    seed,
                    summary: summary(env, kind, seed, m),
                    curve: Vec::new(),
                    final_traj: Series::default(),
                    best_traj: None,
                });
            }
        }
        // The measured optima (docs/spec.md §5, §6); a variant beyond the paper's four gets qua's,
        // so that these tests hold for any `RewardKind::ALL` (docs/extending.md).
        let optimal = RewardKind::ALL
            .map(|kind| {
                let metrics = match kind {
                    RewardKind::Abs => metrics(1.6e-6, -19.785839, 3.2326, 27.264),
                    RewardKind::Pi1 => metrics(3.0e-9, -9.117641, 0.2425, 7.101),
                    RewardKind::Pi2 => metrics(2.0e-8, -9.110979, 0.2397, 7.037),
                    _ => metrics(7.9e-8, -9.110979, 0.2397, 7.037),
                };
                OptimalData { env, kind, metrics, converged: true, traj: Series::default() }
            })
            .to_vec();
        SweepData {
            seeds: 0..10,
            jobs: 2,
            configs: vec![(env, cfg)],
            overrides: Vec::new(),
            runs,
            optimal,
            missing: Vec::new(),
            timing: SweepTiming::default(),
            ablations: Vec::new(),
        }
    }

    /// The cells of one selection-table row, a gap per variant of `RewardKind::ALL` in its order:
    /// `abs` for abs, `other` for every other variant (the tests give all but abs qua's runs).
    fn gap_cells(abs: &str, other: &str) -> String {
        RewardKind::ALL.map(|k| if k == RewardKind::Abs { abs } else { other }).join(" | ")
    }

    /// Where `kind` stands in `RewardKind::ALL`, the order of the rule's gaps.
    fn position(kind: RewardKind) -> usize {
        RewardKind::ALL.iter().position(|&k| k == kind).expect("a variant")
    }

    /// qua: errors 0.1 … 1.0, rewards −9.30 … −9.39; abs fluctuates 10× more than qua.
    fn qua(seed: u64) -> Metrics {
        let s = seed as f64;
        metrics(0.1 * (s + 1.0), -9.30 - 0.01 * s, 0.2 + 0.01 * s, 7.0 + 0.1 * s)
    }
    fn abs(seed: u64) -> Metrics {
        let s = seed as f64;
        metrics(0.05 * (s + 1.0), -21.0 - 0.1 * s, 3.0 + 0.1 * s, 27.0 + s)
    }

    /// IASA's runs get their own rows, comparisons with qua, pi1 and pi2, and verdict line; a
    /// sweep without them is reported without any IASA row.
    #[test]
    fn iasa_runs_get_rows_comparisons_and_a_verdict() {
        let pi = |seed: u64| {
            let q = qua(seed);
            metrics(q.steady_state_error / 10.0, q.episodic_reward * 1.002, 0.3, 7.5)
        };
        let mut s = sweep(|kind, seed| match kind {
            RewardKind::Qua => qua(seed),
            RewardKind::Abs => abs(seed),
            _ => pi(seed),
        });
        let plain = report_text(&s, &[]);
        assert!(!plain.contains("IASA") && !plain.contains("iasa"), "no IASA runs, no IASA rows");
        let mut table = std::env::temp_dir();
        table.push(format!("pireward-report-iasa-{}.csv", std::process::id()));
        // IASA: 10× lower errors than the PI variants, at qua's reward.
        for seed in 0..10 {
            let q = qua(seed);
            let m = metrics(pi(seed).steady_state_error / 10.0, q.episodic_reward, 0.25, 7.2);
            let env = EnvKind::Acc;
            s.runs.push(RunData {
                env,
                kind: RewardKind::Iasa,
                seed,
                summary: summary(env, RewardKind::Iasa, seed, m),
                curve: Vec::new(),
                final_traj: Series::default(),
                best_traj: None,
            });
        }
        let text = report_text(&s, &[]);
        for needle in [
            "| DDPG-IASA | ",
            "| DDPG-IASA vs DDPG-qua | P(sse_iasa < sse_qua) (`steady_state_error`) | final | 1.00 [1.00, 1.00] | 10 vs 10 |",
            "| DDPG-IASA vs DDPG-qua-pi1 | P(sse_iasa < sse_pi1) (`steady_state_error`) | final | 0.99",
            "| DDPG-IASA vs DDPG-qua-pi2 | P(reward_iasa > reward_pi2) (`episodic_reward`) | best | 0.64",
            "DDPG-IASA cuts qua's steady-state error at little reward cost — **reproduced**",
            "against the integral term in the reward: P(sse < pi1's) = 0.99",
        ] {
            assert!(text.contains(needle), "report lacks `{needle}`:\n{text}");
        }
        // The paper has no IASA row: its paper cells are dashes.
        let row = text.lines().find(|l| l.starts_with("| DDPG-IASA | ")).unwrap();
        assert_eq!(row.split(" | ").filter(|c| *c == "—").count(), 2, "{row}");
        // Everything the four variants' report said is still said, in the same words.
        for line in plain.lines().filter(|l| l.starts_with("| DDPG-qua-pi1 vs DDPG-qua |")) {
            assert!(text.contains(line), "{line}");
        }
        write_table_csv(&s, &table).unwrap();
        let csv = std::fs::read_to_string(&table).unwrap();
        let _ = std::fs::remove_file(&table);
        assert_eq!(csv.lines().filter(|l| l.starts_with("acc,iasa,")).count(), 10, "{csv}");
        // The dot plot gets a fifth column: 5 methods × 10 seeds × (final, best), no paper cross.
        let dir = std::env::temp_dir().join(format!("pireward-dots-iasa-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("seeds_acc.svg");
        crate::figures::seed_dots(&path, &s, EnvKind::Acc).unwrap();
        let svg = fs::read_to_string(&path).unwrap();
        let _ = fs::remove_dir_all(&dir);
        assert!(!svg.contains("NaN") && svg.contains("DDPG-IASA"), "{svg}");
        assert_eq!(svg.matches("<circle").count(), (RewardKind::ALL.len() + 1) * 10 * 2);
    }

    #[test]
    fn pi_clearly_better_at_little_cost_is_reproduced() {
        let s = sweep(|kind, seed| match kind {
            RewardKind::Qua => qua(seed),
            RewardKind::Abs => abs(seed),
            // 100× lower errors, rewards 0.2 % worse.
            _ => {
                let q = qua(seed);
                metrics(q.steady_state_error / 100.0, q.episodic_reward * 1.002, 0.3, 7.5)
            }
        });
        for policy in [Policy::Final, Policy::Best] {
            assert_eq!(pi_outcome(&s, EnvKind::Acc, RewardKind::Pi1, policy), Outcome::Reproduced);
            assert_eq!(pi_outcome(&s, EnvKind::Acc, RewardKind::Pi2, policy), Outcome::Reproduced);
            assert_eq!(abs_outcome(&s, EnvKind::Acc, policy), Outcome::Reproduced);
            for kind in RewardKind::INTEGRAL {
                assert_eq!(smoother_than_abs_outcome(&s, EnvKind::Acc, kind, policy), Outcome::Reproduced);
            }
        }
        let text = report_text(&s, &[]);
        for needle in [
            "Table III — ACC (final policy)",
            "Table III — ACC (best policy)",
            "IQM [95 % CI]",
            "probability of improvement",
            "Agarwal et al.",
            "| IPO-pi1 (optimal) |",
            "| IPO-pi2 (optimal) |",
            "P(sse_pi1 < sse_qua)",
            "P(TV_abs > TV_qua)",
            "success rates",
            "No ablation sweeps were found",
            "DDPG-qua-pi1 cuts qua's steady-state error at little reward cost — **reproduced**",
            "DDPG-abs fluctuates more than DDPG-qua — **reproduced**",
        ] {
            assert!(text.contains(needle), "report lacks `{needle}`");
        }
        // pi1's total variation (7.5) is below every abs run's (27 … 36): the paper's "without
        // abs's jerk", shown against abs.
        assert!(text.contains("| DDPG-qua-pi1 vs DDPG-abs | P(TV_pi1 < TV_abs) (`rate_total_variation`) | final | 1.00 [1.00, 1.00] | 10 vs 10 |"), "{text}");
        assert!(
            text.contains("| DDPG-qua-pi2 vs DDPG-abs | P(peak_pi2 < peak_abs) (`rate_peak_after_transient`) | best |"),
            "{text}"
        );
        // P(sse_pi1 < sse_qua) is 1 in every resample: the interval is the point.
        assert!(text.contains("| DDPG-qua-pi1 vs DDPG-qua | P(sse_pi1 < sse_qua) (`steady_state_error`) | final | 1.00 [1.00, 1.00] | 10 vs 10 |"), "{text}");
        // qua's rewards −9.30 … −9.39 are all within 10 % of −9.111: ten successes; abs's
        // −21.0 … −21.9 are not within 10 % of −19.786 (−21.76): eight.
        assert!(text.contains("| DDPG-qua | IPO-qua -9.111 | 10 of 10 (1.00 [1.00, 1.00])"), "{text}");
        assert!(text.contains("| DDPG-abs | IPO-abs -19.786 | 8 of 10"), "{text}");
        // The optimum under each objective: pi1's cost against IPO-qua.
        assert!(text.contains("| IPO-pi1 | -9.117641 | 0.073 % |"), "{text}");
    }

    /// "Without the jerky control of abs" by the rule fixed before session 15's test: smoother
    /// when neither fluctuation interval of P(PI < abs) lies below 0.5 and one lies above.
    #[test]
    fn smoother_than_abs_needs_one_metric_above_and_none_below() {
        // abs: peak 3.0 … 3.9, TV 27 … 36.
        // Per seed, a variant's (peak after the transient, total variation).
        type Fluctuation = fn(u64) -> (f64, f64);
        let cases: [(Fluctuation, Fluctuation, Outcome, Outcome); 2] = [
            // pi1 lower on the peak, abs's own TV (a tie); pi2 above abs on both.
            (
                |s| (0.3, 27.0 + s as f64),
                |s| (10.0 + s as f64, 100.0 + s as f64),
                Outcome::Reproduced,
                Outcome::Contradicted,
            ),
            // pi1 lower on the peak, higher on TV; pi2 abs's own fluctuation on both.
            (
                |_| (0.3, 100.0),
                |s| (3.0 + 0.1 * s as f64, 27.0 + s as f64),
                Outcome::Mixed,
                Outcome::Inconclusive(None),
            ),
        ];
        for (pi1, pi2, want1, want2) in cases {
            let s = sweep(|kind, seed| {
                let q = qua(seed);
                let with = |(peak, tv): (f64, f64)| metrics(q.steady_state_error, q.episodic_reward, peak, tv);
                match kind {
                    RewardKind::Pi1 => with(pi1(seed)),
                    RewardKind::Pi2 => with(pi2(seed)),
                    RewardKind::Abs => abs(seed),
                    // qua, and any variant beyond the paper's four (docs/extending.md).
                    _ => q,
                }
            });
            assert_eq!(smoother_than_abs_outcome(&s, EnvKind::Acc, RewardKind::Pi1, Policy::Final), want1);
            assert_eq!(smoother_than_abs_outcome(&s, EnvKind::Acc, RewardKind::Pi2, Policy::Final), want2);
            let text = report_text(&s, &[]);
            for (label, want) in [("DDPG-qua-pi1", &want1), ("DDPG-qua-pi2", &want2)] {
                let line = format!("{label} avoids DDPG-abs's jerky control — **{}**", want.text());
                assert!(text.contains(&line), "report lacks `{line}`");
            }
        }
        // Without abs runs (`reproduce --methods qua,pi1,pi2`) nothing is assessed.
        let mut s = sweep(|_, seed| qua(seed));
        s.runs.retain(|r| r.kind != RewardKind::Abs);
        assert_eq!(smoother_than_abs_outcome(&s, EnvKind::Acc, RewardKind::Pi1, Policy::Final), Outcome::NotAssessable);
    }

    #[test]
    fn equal_variants_are_inconclusive_with_a_seed_count() {
        // pi1 is qua shifted by half a step: P(sse_pi1 < sse_qua) = 55/100, undecided.
        let s = sweep(|kind, seed| match kind {
            RewardKind::Pi1 => {
                let q = qua(seed);
                metrics(q.steady_state_error - 0.005, q.episodic_reward, 0.3, 7.5)
            }
            _ => qua(seed),
        });
        let i = compare(&s, EnvKind::Acc, RewardKind::Pi1, Policy::Final, sse, Better::Lower, "steady_state_error")
            .improvement
            .unwrap();
        assert!((i.estimate - 0.55).abs() < 1e-12 && i.lo < 0.5 && i.hi > 0.5, "{i:?}");
        match pi_outcome(&s, EnvKind::Acc, RewardKind::Pi1, Policy::Final) {
            Outcome::Inconclusive(Some(n)) => assert!(n > 10, "{n}"),
            other => panic!("{other:?}"),
        }
        // Identical samples: a tie, which no number of seeds decides.
        assert_eq!(pi_outcome(&s, EnvKind::Acc, RewardKind::Pi2, Policy::Final), Outcome::Inconclusive(None));
        assert_eq!(abs_outcome(&s, EnvKind::Acc, Policy::Final), Outcome::Inconclusive(None));
        assert!(report_text(&s, &[]).contains("**inconclusive (≈ "));
    }

    #[test]
    fn pi_worse_or_costly_is_contradicted() {
        let s = sweep(|kind, seed| {
            let q = qua(seed);
            match kind {
                // 10× larger errors.
                RewardKind::Pi1 => metrics(q.steady_state_error * 10.0, q.episodic_reward, 0.3, 7.5),
                // 100× lower errors, but every reward 20 % worse than every qua reward.
                RewardKind::Pi2 => metrics(q.steady_state_error / 100.0, -11.5 - 0.01 * seed as f64, 0.3, 7.5),
                // abs fluctuates less than qua.
                RewardKind::Abs => metrics(0.1, -21.0, 0.01, 1.0),
                // qua, and any variant beyond the paper's four (docs/extending.md).
                _ => q,
            }
        });
        assert_eq!(pi_outcome(&s, EnvKind::Acc, RewardKind::Pi1, Policy::Final), Outcome::Contradicted);
        assert_eq!(
            pi_outcome(&s, EnvKind::Acc, RewardKind::Pi2, Policy::Final),
            Outcome::ContradictedOnCost { error_lower: true }
        );
        assert_eq!(abs_outcome(&s, EnvKind::Acc, Policy::Final), Outcome::Contradicted);
        // Errors undecided (the same as qua's, seeds reversed), rewards reliably 20 % worse: the
        // "at little reward cost" half is false, so the claim is contradicted; at a 1 % cost
        // (within the limit) it stays inconclusive.
        for (worse, want) in
            [(1.20, Outcome::ContradictedOnCost { error_lower: false }), (1.01, Outcome::Inconclusive(None))]
        {
            let s = sweep(|kind, seed| {
                let q = qua(seed);
                match kind {
                    RewardKind::Pi1 => {
                        let r = qua(9 - seed);
                        metrics(r.steady_state_error, q.episodic_reward * worse, 0.3, 7.5)
                    }
                    RewardKind::Abs => abs(seed),
                    _ => q,
                }
            });
            let got = pi_outcome(&s, EnvKind::Acc, RewardKind::Pi1, Policy::Final);
            match want {
                Outcome::ContradictedOnCost { .. } => assert_eq!(got, want),
                _ => assert!(matches!(got, Outcome::Inconclusive(_)), "{got:?}"),
            }
        }
    }

    #[test]
    fn intervals_are_stable_per_cell() {
        // The same cell's interval is the same whatever else the sweep holds.
        let a = sweep(|kind, seed| if kind == RewardKind::Abs { abs(seed) } else { qua(seed) });
        let b = sweep(|kind, seed| if kind == RewardKind::Pi2 { abs(seed) } else { qua(seed) });
        let cell = |s: &SweepData| {
            cell_stats(s, EnvKind::Acc, RewardKind::Qua, Policy::Final, "steady_state_error", sse, fmt_e)
        };
        assert_eq!(cell(&a), cell(&b));
        assert_eq!(report_text(&a, &[]), report_text(&a, &[]), "bit-reproducible");
    }

    #[test]
    fn ablation_sweeps_are_read_and_tabled() {
        let dir = std::env::temp_dir().join(format!("pireward-ablation-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let cfg = config::load(EnvKind::Acc, &Source::Default(EnvKind::Acc), &[]).unwrap();
        for kind in [RewardKind::Qua, RewardKind::Pi1] {
            for seed in 0..3 {
                let run = dir.join("huber_loss").join("runs").join(format!("acc-{}-seed{seed}", kind.name()));
                fs::create_dir_all(&run).unwrap();
                let m = if kind == RewardKind::Qua { qua(seed) } else { metrics(1e-3, -9.4, 0.3, 7.5) };
                crate::rundir::write_summary(&run, &summary(EnvKind::Acc, kind, seed, m)).unwrap();
                fs::write(run.join("config.toml"), config::to_text(&cfg)).unwrap();
                // The same runs, warm-started: an option beyond the paper.
                let warm = dir.join("warm").join("runs").join(format!("acc-{}-seed{seed}", kind.name()));
                fs::create_dir_all(&warm).unwrap();
                crate::rundir::write_summary(&warm, &summary(EnvKind::Acc, kind, seed, m)).unwrap();
                fs::write(warm.join("config.toml"), config::to_text(&cfg)).unwrap();
                fs::write(warm.join("init_from.json"), "{}").unwrap();
            }
        }
        // An unfinished run (no summary) is left out.
        fs::create_dir_all(dir.join("huber_loss/runs/acc-pi2-seed0")).unwrap();
        let ablations = crate::results::load_ablations(&dir).unwrap();
        assert_eq!(ablations.len(), 2);
        assert_eq!(ablations[0].option, "huber_loss");
        assert_eq!(ablations[0].runs.len(), 6);
        assert!(!ablations[0].beyond_paper && ablations[1].beyond_paper);
        let mut s = sweep(|kind, seed| if kind == RewardKind::Abs { abs(seed) } else { qua(seed) });
        s.ablations = ablations;
        let text = report_text(&s, &[]);
        assert!(text.contains("| ACC | huber_loss | DDPG-qua-pi1 | 3 (seeds 0–2) |"), "{text}");
        assert!(text.contains("| ACC | main runs | DDPG-qua | 10 |"), "{text}");
        // Two of the variants: the selection rule has no score for the option (a dash per gap, and
        // for both scores).
        let dashes = vec!["—"; RewardKind::ALL.len() + 2].join(" | ");
        assert!(text.contains(&format!("| ACC | huber_loss | 0 | {dashes} |  |")), "{text}");
        assert!(text.contains("| ACC | warm (beyond the paper) | DDPG-qua-pi1 | 3 (seeds 0–2) |"), "{text}");
        assert_eq!(seed_list(&[3, 5]), "3, 5");
        assert_eq!(seed_list(&[11, 12]), "11–12");
        // Never a candidate of the selection.
        assert!(!text.contains("| ACC | warm | "), "{text}");
        assert!(crate::results::load_ablations(&dir.join("absent")).unwrap().is_empty());

        // The figure: a heading per option, a label per row, and one dot per row and panel.
        let rows = ablation_rows(&s, EnvKind::Acc);
        assert_eq!(
            rows.len(),
            RewardKind::ALL.len() + 2 + 2,
            "main runs: every variant; huber_loss and warm: qua and pi1"
        );
        // The PI claim per option, by the verdict's rule. huber_loss: pi1's error is always below
        // qua's and its reward always worse, by 0.97 % of qua's median (−9.4 against −9.31).
        let huber_pi1 = rows.iter().find(|r| r.option == "huber_loss" && r.kind == RewardKind::Pi1).unwrap();
        assert_eq!(huber_pi1.poi.map(|i| (i.estimate, i.lo, i.hi)), Some((1.0, 1.0, 1.0)));
        assert_eq!(huber_pi1.por.map(|i| (i.estimate, i.hi)), Some((0.0, 0.0)));
        assert!((huber_pi1.cost_pct.unwrap() - 0.09 / 9.31 * 100.0).abs() < 1e-9);
        assert_eq!(huber_pi1.outcome, Some(Outcome::Reproduced), "cost 0.97 % is within the limit");
        assert!(text.contains("| +1.0 % | 1.00 [1.00, 1.00] | 0.00 [0.00, 0.00] | reproduced | "), "{text}");
        // The main runs' intervals and claims are the verdict's own: the same streams.
        for kind in [RewardKind::Pi1, RewardKind::Pi2] {
            let row = rows.iter().find(|r| r.option == "main runs" && r.kind == kind).unwrap();
            let verdict =
                |f, better, metric| compare(&s, EnvKind::Acc, kind, Policy::Final, f, better, metric).improvement;
            assert_eq!(row.poi, verdict(sse, Better::Lower, "steady_state_error"));
            assert_eq!(row.por, verdict(reward, Better::Higher, "episodic_reward"));
            assert_eq!(row.outcome, Some(pi_outcome(&s, EnvKind::Acc, kind, Policy::Final)));
            let table = cell_stats(&s, EnvKind::Acc, kind, Policy::Final, "steady_state_error", sse, fmt_e).0;
            assert_eq!(fmt_interval(row.sse, row.runs(), fmt_e), table, "the Table's median cell");
        }
        let main_qua = rows.iter().find(|r| r.option == "main runs" && r.kind == RewardKind::Qua).unwrap();
        assert!(main_qua.poi.is_none() && main_qua.cost_pct.is_none() && main_qua.outcome.is_none());
        let main_abs = rows.iter().find(|r| r.kind == RewardKind::Abs).unwrap();
        assert!(main_abs.outcome.is_none(), "abs has no PI claim");
        assert!(
            main_abs.poi.is_some() && main_abs.por.is_none() && main_abs.cost_pct.is_none(),
            "−Σ C_abs is no C_qua"
        );

        // ablations.csv: one record per row, the table's numbers at full precision.
        let csv_path = dir.join("ablations.csv");
        write_ablations_csv(&[(EnvKind::Acc, ablation_rows(&s, EnvKind::Acc))], &csv_path).unwrap();
        let mut r = csv::Reader::from_path(&csv_path).unwrap();
        assert_eq!(r.headers().unwrap().iter().collect::<Vec<_>>(), ABLATIONS_CSV_HEADER);
        let recs: Vec<csv::StringRecord> = r.records().map(Result::unwrap).collect();
        assert_eq!(recs.len(), rows.len());
        let rec = recs.iter().find(|r| &r[1] == "huber_loss" && &r[2] == "pi1").unwrap();
        assert_eq!((&rec[0], &rec[3], &rec[4]), ("acc", "3", "0-2"));
        assert_eq!(rec[11].parse::<f64>().unwrap(), huber_pi1.cost_pct.unwrap());
        assert_eq!((&rec[12], &rec[18]), ("1", "reproduced"));
        let qua_rec = recs.iter().find(|r| &r[1] == "main runs" && &r[2] == "qua").unwrap();
        assert_eq!((&qua_rec[11], &qua_rec[12], &qua_rec[18]), ("", "", ""), "qua is not compared with itself");
        let path = dir.join("ablations_acc.svg");
        crate::figures::ablation_chart(&path, &s, EnvKind::Acc, &rows).unwrap();
        let svg = fs::read_to_string(&path).unwrap();
        for text in
            ["main runs", "huber_loss", "warm (beyond the paper)", "DDPG-qua-pi1 (3, seeds 0–2)", "DDPG-qua (10)"]
        {
            // plotters writes each text on a line of its own inside its element.
            assert!(svg.contains(&format!(">\n{text}\n<")), "no `{text}` in the figure");
        }
        assert_eq!(svg.matches("<circle").count(), 2 * rows.len(), "one dot per row in each panel");
        assert!(!svg.contains("NaN"));
        let fig = Figure {
            file: "ablations_acc.svg".into(),
            place: Place::Ablations(EnvKind::Acc),
            policy: Policy::Final,
            caption: "the ablations".into(),
        };
        let text = report_text(&s, &[fig]);
        let at = |needle: &str| text.find(needle).unwrap_or_else(|| panic!("no `{needle}`"));
        assert!(at("| ACC | warm (beyond the paper) |") < at("(figures/ablations_acc.svg)"));
        assert!(at("(figures/ablations_acc.svg)") < at("## Recipe selection"));
        assert_eq!(
            text.matches("(figures/ablations_acc.svg)").count(),
            1,
            "embedded once, not in the Figures section too"
        );
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_selection_rule_takes_the_lowest_score_and_breaks_ties_on_best_policies() {
        // Lowest final score wins outright.
        assert_eq!(choose(&[(Some(0.30), Some(0.1)), (Some(0.20), Some(0.5)), (None, Some(0.0))]), Some(1));
        // 0.200 and 0.2015 are within 1 %: the better best-policy score (row 0) wins the tie.
        assert_eq!(choose(&[(Some(0.2015), Some(0.05)), (Some(0.200), Some(0.07)), (Some(0.3), Some(0.0))]), Some(0));
        // 0.203 is outside 1 % of 0.200: no tie.
        assert_eq!(choose(&[(Some(0.203), Some(0.05)), (Some(0.200), Some(0.07))]), Some(1));
        assert_eq!(choose(&[(None, None), (Some(f64::NAN), Some(0.1))]), None);
    }

    #[test]
    fn the_selection_score_is_the_median_over_variants_of_median_gaps() {
        // qua rewards -9.30 - 0.01 s against IPO-qua -9.110979; abs -21.0 - 0.1 s against -19.785839.
        let s = sweep(|kind, seed| if kind == RewardKind::Abs { abs(seed) } else { qua(seed) });
        let cells: Cells = RewardKind::ALL
            .into_iter()
            .map(|k| (k, s.runs_of(EnvKind::Acc, k).iter().map(|r| (r.seed, r.summary.metrics)).collect()))
            .collect();
        let (gaps, score) = selection_score(&s, EnvKind::Acc, &cells).unwrap();
        let q = (-9.110979 - (-9.30 - 0.01 * 4.5)) / 9.110979;
        let a = (-19.785839 - (-21.0 - 0.1 * 4.5)) / 19.785839;
        let (qi, ai) = (position(RewardKind::Qua), position(RewardKind::Abs));
        assert!((gaps[qi] - q).abs() < 1e-12 && (gaps[ai] - a).abs() < 1e-12, "{gaps:?}");
        // abs at a and every other variant at q (three of the paper's four): the median is q.
        assert!((score - q).abs() < 1e-12);
        // A variant without runs leaves no score.
        let mut partial = cells.clone();
        partial[2].1.clear();
        assert!(selection_score(&s, EnvKind::Acc, &partial).is_none());
    }

    /// IASA enters the selection rule as a fifth variant against IPO-qua once the search ran it;
    /// a search of the four variants alone is scored over those four.
    #[test]
    fn the_selection_rule_takes_iasa_as_a_fifth_variant_against_ipo_qua() {
        let dir = std::env::temp_dir().join(format!("pireward-selection-iasa-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let cfg = config::load(EnvKind::Acc, &Source::Default(EnvKind::Acc), &[]).unwrap();
        let text_with = |methods: &[RewardKind]| {
            let _ = fs::remove_dir_all(&dir);
            for &kind in methods {
                for seed in 0..3 {
                    let m = if kind == RewardKind::Abs { abs(seed) } else { qua(seed) };
                    write_option_run(&dir, "popart", kind, seed, m, &cfg);
                }
            }
            let mut s = sweep(|kind, seed| if kind == RewardKind::Abs { abs(seed) } else { qua(seed) });
            s.ablations = crate::results::load_ablations(&dir).unwrap();
            (report_text(&s, &[]), s)
        };
        let (four, _) = text_with(&RewardKind::ALL);
        let last = RewardKind::ALL[RewardKind::ALL.len() - 1].name();
        assert!(four.contains(&format!("| gap {last} | score (final)")) && !four.contains("gap iasa"), "{four}");
        let (five, s) = text_with(&RewardKind::METHODS);
        assert!(five.contains(&format!("| gap {last} | gap iasa | score (final)")), "{five}");
        // The main runs have no IASA runs here, so only the option is scored.
        let cells: Cells = RewardKind::METHODS
            .into_iter()
            .map(|k| (k, s.ablations[0].metrics(EnvKind::Acc, k, Policy::Final)))
            .collect();
        let (gaps, score) = selection_score(&s, EnvKind::Acc, &cells).unwrap();
        let q = (-9.110979 - (-9.30 - 0.01)) / 9.110979;
        assert_eq!(gaps.len(), RewardKind::METHODS.len());
        assert!((gaps[RewardKind::METHODS.len() - 1] - q).abs() < 1e-12 && (score - q).abs() < 1e-12, "{gaps:?}");
        let _ = fs::remove_dir_all(&dir);
    }

    /// One ACC run of an ablation option, `DIR/<option>/runs/acc-<kind>-seed<S>`: its summary with
    /// these metrics and the config.
    fn write_option_run(dir: &Path, option: &str, kind: RewardKind, seed: u64, m: Metrics, cfg: &pireward::Config) {
        let run = dir.join(option).join("runs").join(format!("acc-{}-seed{seed}", kind.name()));
        fs::create_dir_all(&run).unwrap();
        crate::rundir::write_summary(&run, &summary(EnvKind::Acc, kind, seed, m)).unwrap();
        fs::write(run.join("config.toml"), config::to_text(cfg)).unwrap();
    }

    /// Options on seeds of their own (fresh seeds beside the main runs' 0–9) are no options of
    /// the search: they are named as left out, and with nothing left the rule chooses nothing.
    #[test]
    fn options_that_share_no_seed_get_no_choice_and_a_reason() {
        let dir = std::env::temp_dir().join(format!("pireward-no-common-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let cfg = config::load(EnvKind::Acc, &Source::Default(EnvKind::Acc), &[]).unwrap();
        for (option, seeds) in [("fresh", 10..15), ("other", 20..25)] {
            for kind in RewardKind::ALL {
                for seed in seeds.clone() {
                    let m = if kind == RewardKind::Abs { abs(seed) } else { qua(seed) };
                    write_option_run(&dir, option, kind, seed, m, &cfg);
                }
            }
        }
        let mut s = sweep(|kind, seed| if kind == RewardKind::Abs { abs(seed) } else { qua(seed) });
        s.ablations = crate::results::load_ablations(&dir).unwrap();
        let text = report_text(&s, &[]);
        // No selection row for it (its ablation rows, "| ACC | fresh | DDPG-…", stay).
        assert!(!text.contains("| ACC | fresh | 0 |") && !text.contains("| ACC | fresh | 5 |"), "{text}");
        assert!(!text.contains("| **yes** |"), "{text}");
        assert!(
            text.contains("ACC: left out of the search, sharing no seed with the main runs (seeds 0–9): `fresh` (seeds 10–14), `other` (seeds 20–24). An option on other seeds is a test, read in the ablation table above. No option is left, so the rule has nothing to choose."),
            "{text}"
        );
        assert!(!text.contains("| Model | Option | seeds | gap qua"), "no table without a row: {text}");
        // An option on the main runs' seeds 0–4 is a search again, scored on those seeds, while
        // the fresh one stays out (before, it emptied every row's shared seeds).
        // The option "better": near the optimum on every variant, on the given seeds.
        let write_better = |seeds: std::ops::Range<u64>| {
            for kind in RewardKind::ALL {
                for seed in seeds.clone() {
                    let m = if kind == RewardKind::Abs {
                        metrics(0.1, -19.9, 0.3, 7.5)
                    } else {
                        metrics(0.1, -9.2, 0.3, 7.5)
                    };
                    write_option_run(&dir, "better", kind, seed, m, &cfg);
                }
            }
        };
        write_better(0..5);
        s.ablations = crate::results::load_ablations(&dir).unwrap();
        let text = report_text(&s, &[]);
        assert!(
            text.contains(&format!("| ACC | better | 5 | {} | 0.010 |", gap_cells("0.006", "0.010")))
                && text.contains("| **yes** |"),
            "{text}"
        );
        assert!(text.contains("| ACC | main runs | 5 |") && !text.contains("| ACC | fresh | 5 |"), "{text}");
        assert!(text.contains("`fresh` (seeds 10–14), `other` (seeds 20–24). An option on other seeds is a test, read in the ablation table above.\n"), "{text}");
        assert!(!text.contains("no seed is shared by all the options"), "{text}");
        // Chosen on 0–4 with the main runs' 5–9 held out, it has no runs there: run it there.
        assert!(
            text.contains("- ACC: the rule chooses `better`; **not confirmed yet**: it has no held-out seeds in common with the main runs (run it on seeds 5–9 too)."),
            "{text}"
        );
        // On every seed of the main runs, nothing is held out: fresh seeds past every seed run.
        write_better(5..10);
        s.ablations = crate::results::load_ablations(&dir).unwrap();
        let text = report_text(&s, &[]);
        assert!(
            text.contains("- ACC: the rule chooses `better` on seeds 0–9; **not confirmed yet**: the main runs have no seeds beyond those, so run both on fresh seeds (for example `--first-seed 25 --seeds 10`)."),
            "{text}"
        );
        let _ = fs::remove_dir_all(&dir);
    }

    /// The held-out check scores the rows run on more seeds than the shared ones on their extra
    /// seeds: an option that won on seeds 0–4 by luck loses on 5–9, and a row without extra
    /// seeds takes no part.
    #[test]
    fn the_held_out_check_scores_the_extra_seeds_and_shows_a_lucky_choice() {
        let dir = std::env::temp_dir().join(format!("pireward-held-out-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let cfg = config::load(EnvKind::Acc, &Source::Default(EnvKind::Acc), &[]).unwrap();
        for kind in RewardKind::ALL {
            for seed in 0..10 {
                let lucky = seed < 5;
                for (option, seeds) in [("lucky", 10), ("short", 5)] {
                    if seed >= seeds {
                        continue;
                    }
                    let run = dir.join(option).join("runs").join(format!("acc-{}-seed{seed}", kind.name()));
                    fs::create_dir_all(&run).unwrap();
                    let m = match (option, kind == RewardKind::Abs, lucky) {
                        ("lucky", false, true) => metrics(0.1, -9.2, 0.3, 7.5),
                        ("lucky", true, true) => metrics(0.1, -19.9, 0.3, 7.5),
                        ("lucky", false, false) => metrics(0.1, -20.0, 0.3, 7.5),
                        ("lucky", true, false) => metrics(0.1, -40.0, 0.3, 7.5),
                        (_, true, _) => abs(seed),
                        _ => qua(seed),
                    };
                    crate::rundir::write_summary(&run, &summary(EnvKind::Acc, kind, seed, m)).unwrap();
                    fs::write(run.join("config.toml"), config::to_text(&cfg)).unwrap();
                }
            }
        }
        let mut s = sweep(|kind, seed| if kind == RewardKind::Abs { abs(seed) } else { qua(seed) });
        s.ablations = crate::results::load_ablations(&dir).unwrap();
        let text = report_text(&s, &[]);
        // Chosen on the shared seeds 0–4 (gap (9.2 − 9.110979)/9.110979 = 0.0098).
        let row = format!("| ACC | lucky | 5 | {} | 0.010 |", gap_cells("0.006", "0.010"));
        assert!(text.contains(&row), "{text}");
        assert!(text.contains("| **yes** |"), "{text}");
        // Held out: main runs at seed 7's −9.37 (0.028), lucky at −20 (1.195); all ten seeds:
        // main at the median −9.345 (0.026).
        assert!(text.contains("| ACC | main runs | 0–4 | 0.023 | 5–9 | **0.028** | 0.026 |"), "{text}");
        assert!(text.contains("| ACC | lucky | 0–4 | 0.010 | 5–9 | 1.195 |"), "{text}");
        assert!(!text.contains("| ACC | short | 0–4 |"), "no extra seeds, no held-out row: {text}");
        // The confirmation step: lucky won on seeds 0–4 and loses on 5–9.
        assert!(
            text.contains("- ACC: the rule chooses `lucky` on seeds 0–4; on the held-out seeds 5–9 it scores 1.195 against the main runs' 0.028: **not confirmed**: the defaults stay."),
            "{text}"
        );
        // The same option good on seeds 5–9 too (−9.2, gap 0.0098 against the main runs' 0.028):
        // confirmed.
        for kind in RewardKind::ALL {
            for seed in 5..10 {
                let run = dir.join("lucky").join("runs").join(format!("acc-{}-seed{seed}", kind.name()));
                let m =
                    if kind == RewardKind::Abs { metrics(0.1, -19.9, 0.3, 7.5) } else { metrics(0.1, -9.2, 0.3, 7.5) };
                crate::rundir::write_summary(&run, &summary(EnvKind::Acc, kind, seed, m)).unwrap();
            }
        }
        s.ablations = crate::results::load_ablations(&dir).unwrap();
        let text = report_text(&s, &[]);
        assert!(
            text.contains(
                "on the held-out seeds 5–9 it scores 0.010 against the main runs' 0.028: **confirmed**: adopt it."
            ),
            "{text}"
        );
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_dot_plot_draws_every_seed() {
        let s = sweep(|kind, seed| if kind == RewardKind::Abs { abs(seed) } else { qua(seed) });
        let dir = std::env::temp_dir().join(format!("pireward-dots-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("seeds_acc.svg");
        crate::figures::seed_dots(&path, &s, EnvKind::Acc).unwrap();
        let svg = fs::read_to_string(&path).unwrap();
        assert!(svg.starts_with("<svg") && !svg.contains("NaN"));
        // Every variant × 10 seeds × (final, best) dots.
        assert_eq!(svg.matches("<circle").count(), RewardKind::ALL.len() * 10 * 2, "{svg}");
        assert!(svg.contains("DDPG-qua-pi2"), "the variants label the axis");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn learning_table_and_csv_follow_the_curves_over_seeds() {
        use pireward::train::CurvePoint;
        // qua's ten seeds evaluated at 1/8, 1/4, 1/2, 3/4 and the end of ACC's 80,000-step
        // budget, seed s at −100 − s, −20 − s, −10 − s (its best), −12 − s, −15 − s; seed 9 also
        // at 30,000 steps with its best reward, so its best came first there.
        let mut s = sweep(|_, seed| qua(seed));
        assert_eq!(s.config(EnvKind::Acc).train.env_steps, 80_000);
        for r in s.runs.iter_mut().filter(|r| r.kind == RewardKind::Qua) {
            let x = r.seed as f64;
            let mut points = vec![(10_000, -100.0), (20_000, -20.0), (40_000, -10.0), (60_000, -12.0), (80_000, -15.0)];
            if r.seed == 9 {
                points.insert(2, (30_000, -10.0));
            }
            r.curve = points
                .into_iter()
                .map(|(env_steps, reward)| CurvePoint {
                    episode: env_steps / 600,
                    env_steps,
                    metrics: metrics(0.1 * x, reward - x, 0.3, 7.0),
                })
                .collect();
        }
        let qua_run = |seed: u64| s.runs.iter().find(|r| r.kind == RewardKind::Qua && r.seed == seed).unwrap();
        assert_eq!(best_evaluation_steps(qua_run(9)), Some(30_000), "the first of equal rewards");
        assert_eq!(best_evaluation_steps(qua_run(0)), Some(40_000));
        let pi1_run = s.runs.iter().find(|r| r.kind == RewardKind::Pi1).unwrap();
        assert_eq!(best_evaluation_steps(pi1_run), None, "no evaluations");

        let points = learning_points(&s, EnvKind::Acc, RewardKind::Qua);
        let steps: Vec<u64> = points.iter().map(|p| p.env_steps).collect();
        assert_eq!(steps, [10_000, 20_000, 30_000, 40_000, 60_000, 80_000], "in step order");
        let first = &points[0];
        assert_eq!((first.seeds, first.reward), (10, [-106.75, -104.5, -102.25]), "numpy's quartiles");
        assert_eq!(points[2].seeds, 1, "only seed 9 was evaluated at 30,000");
        assert!((first.sse[1] - 0.45).abs() < 1e-12, "{:?}", first.sse);
        assert!(learning_points(&s, EnvKind::Acc, RewardKind::Pi1).is_empty());

        let text = report_text(&s, &[]);
        let row = text.lines().find(|l| l.starts_with("| ACC | DDPG-qua | 10 |")).expect("a learning row for qua");
        assert_eq!(row, "| ACC | DDPG-qua | 10 | -104.500 | -24.500 | -14.500 | -16.500 | -9.345 | -9.345 | 40000 |");
        let pi1 = text.lines().find(|l| l.starts_with("| ACC | DDPG-qua-pi1 | 10 |")).unwrap();
        assert_eq!(pi1.matches(" — ").count(), 5, "no curves: four fractions and the best step: {pi1}");
        let at = |needle: &str| text.find(needle).unwrap_or_else(|| panic!("no `{needle}`"));
        assert!(at("## Rate fluctuations") < at("## Learning over the budget"));
        assert!(at("## Learning over the budget") < at("## Figures"));

        let path = std::env::temp_dir().join(format!("pireward-learning-{}.csv", std::process::id()));
        write_learning_csv(&s, &path).unwrap();
        let csv = fs::read_to_string(&path).unwrap();
        let _ = fs::remove_file(&path);
        let mut lines = csv.lines();
        assert_eq!(lines.next(), Some(LEARNING_CSV_HEADER.join(",").as_str()));
        assert_eq!(
            lines.next().map(|l| l.split(',').take(7).collect::<Vec<_>>().join(",")).as_deref(),
            Some("acc,qua,10000,10,-106.75,-104.5,-102.25")
        );
        assert_eq!(csv.lines().count(), 1 + 6, "one row per qua evaluation step, none for methods without curves");
    }
}
