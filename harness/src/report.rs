//! The sweep's results as the paper shows them: `table.csv` (every number, one row per model,
//! method and seed) and `report.md` (the paper's Tables III and IV beside ours, per-seed values,
//! rate peaks, wall time and a verdict computed from the numbers).

use std::fmt::Write as _;
use std::fs;
use std::path::Path;

use anyhow::{Context, Result};
use pireward::{EnvKind, Metrics, RewardKind};

use crate::results::{method_label, model_title, paper_ddpg, paper_ipo, rate_unit, Figure, Policy, Stats, SweepData};

fn sse(m: &Metrics) -> f64 {
    m.steady_state_error
}
fn reward(m: &Metrics) -> f64 {
    m.episodic_reward
}
fn peak(m: &Metrics) -> f64 {
    m.rate_peak
}

/// Steady-state errors as the paper prints them (`2.7e-1`).
fn fmt_e(x: f64) -> String {
    format!("{x:.1e}")
}
fn fmt_r(x: f64) -> String {
    format!("{x:.3}")
}
fn fmt_stats(s: Option<Stats>, f: fn(f64) -> String) -> String {
    match s {
        None => "—".into(),
        Some(s) if s.n == 1 => f(s.median),
        Some(s) => format!("{} ({} – {})", f(s.median), f(s.min), f(s.max)),
    }
}

/// The step budget of a model's default configuration (configs/*.toml `train.env_steps`).
fn default_env_steps(env: EnvKind) -> u64 {
    crate::config::parse(crate::config::default_text(env), "the built-in default").map_or(0, |c| c.train.env_steps)
}

// ---------------------------------------------------------------------------------------------
// table.csv

/// The columns of `table.csv`: the run, the final policy's metrics, the best policy's, the wall
/// time, the paper's two numbers, then the run's step budget, the steps it took and its
/// `params_digest` (so anyone can recompute the statistics and check a run against a rerun).
fn table_header() -> Vec<String> {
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
    [Option<f64>; 6],
    Option<u64>,
    [Option<f64>; 6],
    Option<f64>,
    Option<f64>,
    Option<f64>,
    Option<u64>,
    Option<u64>,
    Option<&'a str>,
);

/// The six cells of an optional metrics block.
fn cells(m: Option<Metrics>) -> [Option<f64>; 6] {
    m.map_or([None; 6], |m| m.values().map(Some))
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
                    [None; 6],
                    None,
                    paper.map(|p| p.0),
                    paper.map(|p| p.1),
                    None,
                    None,
                    None,
                );
                w.serialize(row)?;
            }
            for kind in RewardKind::ALL {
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
                        Some(paper.0),
                        Some(paper.1),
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
// report.md

fn paper_table(out: &mut String, sweep: &SweepData, env: EnvKind, policy: Policy) {
    let _ = writeln!(
        out,
        "| Method | Steady-state error [m], ours | paper | Undiscounted episodic reward, ours | paper | seeds |"
    );
    let _ = writeln!(out, "| --- | --- | --- | --- | --- | --- |");
    let ipo_row = |out: &mut String, kind: RewardKind| {
        let (pe, pr) = paper_ipo(env, kind).expect("qua and abs have a paper IPO row");
        let (e, r) = match sweep.optimal_of(env, kind) {
            Some(o) => (fmt_e(o.metrics.steady_state_error), fmt_r(o.metrics.episodic_reward)),
            None => ("—".into(), "—".into()),
        };
        let _ = writeln!(out, "| IPO-{} (optimal) | {e} | {} | {r} | {:.2} | — |", kind.name(), fmt_e(pe), pr);
    };
    let ddpg_row = |out: &mut String, kind: RewardKind| {
        let (pe, pr) = paper_ddpg(env, kind);
        let n = sweep.runs_of(env, kind).iter().filter(|r| r.metrics(policy).is_some()).count();
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {:.2} | {n} |",
            method_label(kind),
            fmt_stats(sweep.stats(env, kind, policy, sse), fmt_e),
            fmt_e(pe),
            fmt_stats(sweep.stats(env, kind, policy, reward), fmt_r),
            pr
        );
    };
    ipo_row(out, RewardKind::Qua);
    for k in [RewardKind::Qua, RewardKind::Pi1, RewardKind::Pi2] {
        ddpg_row(out, k);
    }
    ipo_row(out, RewardKind::Abs);
    ddpg_row(out, RewardKind::Abs);
    out.push('\n');
}

/// "larger/smaller" wording of a ratio.
fn times(f: f64) -> String {
    if f >= 100.0 {
        format!("{f:.0}×")
    } else if f >= 10.0 {
        format!("{f:.1}×")
    } else {
        format!("{f:.2}×")
    }
}

fn pct(x: f64) -> String {
    format!("{x:+.1} %")
}

/// The verdict of one model and policy; returns the outcome of the PI claim and of the abs claim.
fn verdict(out: &mut String, sweep: &SweepData, env: EnvKind, policy: Policy) -> (&'static str, &'static str) {
    let q_sse = sweep.stats(env, RewardKind::Qua, policy, sse);
    let q_rew = sweep.stats(env, RewardKind::Qua, policy, reward);
    let (Some(q_sse), Some(q_rew)) = (q_sse, q_rew) else {
        let _ = writeln!(out, "- no {} DDPG-qua results: nothing to compare", policy.name());
        return ("not assessable", "not assessable");
    };
    let (paper_q_sse, paper_q_rew) = paper_ddpg(env, RewardKind::Qua);
    if let Some(o) = sweep.optimal_of(env, RewardKind::Qua) {
        let gap = (q_rew.median - o.metrics.episodic_reward) / o.metrics.episodic_reward.abs() * 100.0;
        let paper_gap =
            paper_ipo(env, RewardKind::Qua).map_or(0.0, |(_, ipo_rew)| (paper_q_rew - ipo_rew) / ipo_rew.abs() * 100.0);
        let quality = if gap > -10.0 {
            "close to the optimum"
        } else if gap > -50.0 {
            "clearly short of the optimum"
        } else {
            "far from the optimum: DDPG did not learn this model well, so the comparisons below are between poorly trained policies"
        };
        let _ = writeln!(
            out,
            "- Learning: DDPG-qua's median episodic reward is {} against the optimum's {} ({}; paper: {}) — {quality}.",
            fmt_r(q_rew.median),
            fmt_r(o.metrics.episodic_reward),
            pct(gap),
            pct(paper_gap)
        );
    }
    // Per PI variant: the paper's effect in full (≥ 10× lower error, reward within 2.5 %), or in
    // part (≥ 2× lower error, reward at most 10 % worse).
    let mut full = 0;
    let mut partial = 0;
    for kind in [RewardKind::Pi1, RewardKind::Pi2] {
        let (Some(p_sse), Some(p_rew)) = (sweep.stats(env, kind, policy, sse), sweep.stats(env, kind, policy, reward))
        else {
            let _ = writeln!(out, "- {}: no results.", method_label(kind));
            continue;
        };
        let (paper_sse, paper_rew) = paper_ddpg(env, kind);
        let factor = q_sse.median / p_sse.median;
        let paper_factor = paper_q_sse / paper_sse;
        let d_rew = (p_rew.median - q_rew.median) / q_rew.median.abs() * 100.0;
        let paper_d_rew = (paper_rew - paper_q_rew) / paper_q_rew.abs() * 100.0;
        // Seed-by-seed: the same seed of qua and of the PI variant.
        let qua_runs = sweep.runs_of(env, RewardKind::Qua);
        let mut pairs = 0;
        let mut lower = 0;
        for r in sweep.runs_of(env, kind) {
            let (Some(m), Some(qm)) =
                (r.metrics(policy), qua_runs.iter().find(|q| q.seed == r.seed).and_then(|q| q.metrics(policy)))
            else {
                continue;
            };
            pairs += 1;
            if m.steady_state_error < qm.steady_state_error {
                lower += 1;
            }
        }
        let effect = if factor >= 10.0 {
            format!("yes, by a factor of {}", times(factor))
        } else if factor > 1.0 {
            format!("only by a factor of {} (less than the paper's one to two orders)", times(factor))
        } else {
            format!("no: its median steady-state error is {} that of DDPG-qua", times(1.0 / factor))
        };
        if factor >= 10.0 && d_rew.abs() <= 2.5 {
            full += 1;
        }
        if factor >= 2.0 && d_rew >= -10.0 {
            partial += 1;
        }
        let _ = writeln!(
            out,
            "- Does {} cut DDPG-qua's steady-state error? {effect} (median {} vs {}; paper: {} vs {}, a factor of {}); lower than qua's in {lower} of {pairs} seeds. Episodic reward change: {} (median {} vs {}; paper: {}).",
            method_label(kind),
            fmt_e(p_sse.median),
            fmt_e(q_sse.median),
            fmt_e(paper_sse),
            fmt_e(paper_q_sse),
            times(paper_factor),
            pct(d_rew),
            fmt_r(p_rew.median),
            fmt_r(q_rew.median),
            pct(paper_d_rew),
        );
    }
    let mut abs_spikes = false;
    let mut abs_clear_spikes = false;
    if let (Some(a), Some(q)) =
        (sweep.stats(env, RewardKind::Abs, policy, peak), sweep.stats(env, RewardKind::Qua, policy, peak))
    {
        let g = a.median / q.median;
        abs_spikes = g > 1.0;
        abs_clear_spikes = g >= 1.5;
        let word = if g >= 1.5 {
            format!("yes, {} larger", times(g))
        } else if g > 1.0 {
            format!("slightly, {} larger", times(g))
        } else {
            format!("no: {} of qua's", times(g))
        };
        let ipo = match (sweep.optimal_of(env, RewardKind::Abs), sweep.optimal_of(env, RewardKind::Qua)) {
            (Some(oa), Some(oq)) => format!(
                "; for the optimal baseline IPO-abs's peak is {} IPO-qua's ({:.3} vs {:.3})",
                times(oa.metrics.rate_peak / oq.metrics.rate_peak),
                oa.metrics.rate_peak,
                oq.metrics.rate_peak
            ),
            _ => String::new(),
        };
        let _ = writeln!(
            out,
            "- Is DDPG-abs's rate peak larger than DDPG-qua's? {word} (median {:.3} vs {:.3} {}){ipo}.",
            a.median,
            q.median,
            rate_unit(env)
        );
    }
    let pi_outcome = if full == 2 {
        "reproduced"
    } else if partial > 0 {
        "partly reproduced"
    } else {
        "not reproduced"
    };
    let abs_outcome = if abs_clear_spikes {
        "reproduced"
    } else if abs_spikes {
        "weak"
    } else {
        "not reproduced"
    };
    let single = if sweep.seeds == 1 { " (a single seed: not conclusive)" } else { "" };
    let _ = writeln!(
        out,
        "- **{} ({} policy): PI cuts the steady-state error at little cost — {pi_outcome}; abs has larger rate peaks — {abs_outcome}{single}.** Criteria: PI \"reproduced\" when both PI variants cut the median steady-state error at least 10× with the median episodic reward within 2.5 % of DDPG-qua's, \"partly\" when one cuts it at least 2× at a reward at most 10 % worse; abs \"reproduced\" when its median rate peak is at least 1.5× DDPG-qua's, \"weak\" when merely larger.",
        model_title(env),
        policy.name()
    );
    (pi_outcome, abs_outcome)
}

/// Write `report.md`.
pub fn write_report(sweep: &SweepData, figures: &[Figure], path: &Path) -> Result<()> {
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
        "- Seeds: 0–{} ({} per variant), {} training runs at a time",
        sweep.seeds - 1,
        sweep.seeds,
        sweep.jobs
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
    let _ = writeln!(
        o,
        "- DDPG cells: median over seeds with (min – max); the paper reports a single run. Steady-state error = |err_T| of the final state; episodic reward = −Σ C_base (C_qua for qua/pi1/pi2, C_abs for abs).\n- **Policy shown:** the headline tables use the **final** policy (the actor at the end of training). A second pair of tables shows the **best** policy (the actor with the best base episodic reward over the evaluations; selected by reward only, never by steady-state error, so it is fair across variants).\n"
    );

    // The verdicts are computed first so their one-word outcomes can lead the report.
    let mut verdicts = String::from("## Verdict (computed from the data)\n\n");
    let mut outcomes = Vec::new();
    for env in &envs {
        for policy in [Policy::Final, Policy::Best] {
            let _ = writeln!(verdicts, "### {} — {} policy\n", model_title(*env), policy.name());
            outcomes.push((*env, policy, verdict(&mut verdicts, sweep, *env, policy)));
            verdicts.push('\n');
        }
    }
    let _ = writeln!(o, "**Outcome** (details in the Verdict section):\n");
    for (env, policy, (pi, abs)) in &outcomes {
        let _ = writeln!(
            o,
            "- {}, {} policy: PI cuts qua's steady-state error at little reward cost — **{pi}**; abs shows larger rate peaks than qua — **{abs}**",
            model_title(*env),
            policy.name()
        );
    }
    if sweep.seeds == 1 {
        let _ = writeln!(o, "- a single seed per variant: not conclusive");
    }
    o.push('\n');

    for env in &envs {
        let n = if *env == EnvKind::Acc { "III" } else { "IV" };
        let _ = writeln!(o, "## Table {n} — {} (final policy)\n", model_title(*env));
        paper_table(&mut o, sweep, *env, Policy::Final);
    }
    for env in &envs {
        let n = if *env == EnvKind::Acc { "III" } else { "IV" };
        let _ = writeln!(o, "## Table {n} — {} (best policy)\n", model_title(*env));
        paper_table(&mut o, sweep, *env, Policy::Best);
    }

    o.push_str(&verdicts);

    let _ = writeln!(o, "## Rate peaks\n");
    let _ = writeln!(o, "max |jerk| (ACC, m/s³) and max |wheel-angle rate| (lane change, rad/s) of the evaluation episode; median (min – max) over seeds.\n");
    let _ = writeln!(o, "| Model | Method | final policy | best policy |");
    let _ = writeln!(o, "| --- | --- | --- | --- |");
    let f3 = |x: f64| format!("{x:.3}");
    for env in &envs {
        for kind in [RewardKind::Qua, RewardKind::Abs] {
            if let Some(opt) = sweep.optimal_of(*env, kind) {
                let _ =
                    writeln!(o, "| {} | IPO-{} | {:.3} | — |", model_title(*env), kind.name(), opt.metrics.rate_peak);
            }
        }
        for kind in RewardKind::ALL {
            let _ = writeln!(
                o,
                "| {} | {} | {} | {} |",
                model_title(*env),
                method_label(kind),
                fmt_stats(sweep.stats(*env, kind, Policy::Final, peak), f3),
                fmt_stats(sweep.stats(*env, kind, Policy::Best, peak), f3)
            );
        }
    }
    o.push('\n');

    let _ = writeln!(o, "## Figures\n");
    let _ = writeln!(
        o,
        "Each variant's line is its median seed (the seed whose episodic reward is the median, lower middle for an even count); the shaded band spans all seeds (min to max per step). The optimal baselines are the black (IPO-qua) and dashed grey (IPO-abs) lines. The embedded figures show the final policies; the best policies' versions are linked below them.\n"
    );
    for f in figures.iter().filter(|f| f.policy == Policy::Final) {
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

    let _ = writeln!(o, "## Per-seed values\n");
    let _ = writeln!(
        o,
        "| Model | Method | seed | sse final [m] | reward final | rate peak final | best episode | sse best [m] | reward best | rate peak best | run wall [s] |"
    );
    let _ = writeln!(o, "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for env in &envs {
        for kind in RewardKind::ALL {
            for r in sweep.runs_of(*env, kind) {
                let f = r.metrics(Policy::Final).expect("a final policy always exists");
                let b = r.metrics(Policy::Best);
                let _ = writeln!(
                    o,
                    "| {} | {} | {} | {:.3e} | {:.4} | {:.3} | {} | {} | {} | {} | {:.1} |",
                    model_title(*env),
                    method_label(kind),
                    r.seed,
                    f.steady_state_error,
                    f.episodic_reward,
                    f.rate_peak,
                    r.summary.best_episode.map_or("—".into(), |e| e.to_string()),
                    b.map_or("—".into(), |b| format!("{:.3e}", b.steady_state_error)),
                    b.map_or("—".into(), |b| format!("{:.4}", b.episodic_reward)),
                    b.map_or("—".into(), |b| format!("{:.3}", b.rate_peak)),
                    r.summary.wall_seconds
                );
            }
        }
    }
    o.push('\n');

    let t = &sweep.timing;
    let run_seconds: f64 = sweep.runs.iter().map(|r| r.summary.wall_seconds).sum();
    let _ = writeln!(o, "## Wall time\n");
    let _ = writeln!(
        o,
        "- This invocation: **{:.1} s ({:.1} min)** with {} runs at a time on {} cores: {} runs trained from scratch, {} resumed, {} skipped as complete{}.",
        t.wall_seconds,
        t.wall_seconds / 60.0,
        sweep.jobs,
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        t.trained,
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
        && sweep.seeds == 5
        && sweep.overrides.is_empty()
        && envs.iter().all(|e| sweep.config(*e).train.env_steps == default_env_steps(*e));
    if t.skipped > 0 || t.resumed > 0 {
        let _ = writeln!(
            o,
            "- Runs were skipped or resumed, so this invocation's wall time is not the cost of the whole sweep; from scratch it would take about Σ run wall / jobs ≈ {:.1} min at {} jobs (if the runs pack evenly).",
            run_seconds / 60.0 / sweep.jobs as f64,
            sweep.jobs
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
    fs::write(path, o).with_context(|| format!("cannot write {}", path.display()))
}
