//! The sweep's figures as SVG (plotters' SVG backend writes text as `<text>` elements, so no font
//! files are needed): the paper's Figs. 3–6 (error and rate over time, every variant and the
//! optimal baseline on one chart, the median seed's curve with a band over seeds), a learning
//! curve per model, and a per-seed dot plot of the steady-state error per model (beside the
//! report's tables: every seed is visible, not only the summary statistics).

use std::path::Path;

use anyhow::{anyhow, Result};
use pireward::{EnvKind, RewardKind};
use plotters::coord::ranged1d::{AsRangedCoord, Ranged, ValueFormatter};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use pireward::train::CurvePoint;

use crate::report::AblationRow;
use crate::results::{method_label, model_title, paper_ddpg, rate_unit, Figure, Place, Policy, Series, SweepData};

/// One drawn curve with its optional band (min and max per point over seeds).
struct Line {
    label: String,
    color: RGBColor,
    xs: Vec<f64>,
    ys: Vec<f64>,
    band: Option<(Vec<f64>, Vec<f64>)>,
    dashed: bool,
}

fn variant_color(kind: RewardKind) -> RGBColor {
    match kind {
        RewardKind::Qua => RGBColor(31, 119, 180),
        RewardKind::Pi1 => RGBColor(44, 160, 44),
        RewardKind::Pi2 => RGBColor(255, 127, 14),
        RewardKind::Abs => RGBColor(214, 39, 40),
        RewardKind::Iasa => RGBColor(148, 103, 189),
    }
}
const OPTIMAL_QUA: RGBColor = RGBColor(0, 0, 0);
const OPTIMAL_ABS: RGBColor = RGBColor(130, 130, 130);

/// Which per-step quantity a time-series figure shows.
#[derive(Clone, Copy)]
enum Quantity {
    Error,
    Rate,
}

fn pick(series: &Series, q: Quantity) -> &[f64] {
    match q {
        Quantity::Error => &series.error,
        Quantity::Rate => &series.rate,
    }
}

/// Per-index min and max over several sequences (up to the shortest one's length).
fn band_of(seqs: &[&[f64]], len: usize) -> Option<(Vec<f64>, Vec<f64>)> {
    if seqs.len() < 2 {
        return None;
    }
    let n = seqs.iter().map(|s| s.len()).min().unwrap_or(0).min(len);
    let lo = (0..n).map(|i| seqs.iter().map(|s| s[i]).fold(f64::INFINITY, f64::min)).collect();
    let hi = (0..n).map(|i| seqs.iter().map(|s| s[i]).fold(f64::NEG_INFINITY, f64::max)).collect();
    Some((lo, hi))
}

/// The lines of one time-series figure: each variant's median seed with its band, and the
/// optimal baselines.
fn trajectory_lines(sweep: &SweepData, env: EnvKind, policy: Policy, q: Quantity, steps: usize, dt: f64) -> Vec<Line> {
    let mut lines = Vec::new();
    for (kind, color) in [(RewardKind::Qua, OPTIMAL_QUA), (RewardKind::Abs, OPTIMAL_ABS)] {
        if let Some(o) = sweep.optimal_of(env, kind) {
            let ys: Vec<f64> = pick(&o.traj, q).iter().take(steps).copied().collect();
            lines.push(Line {
                label: format!("IPO-{} (optimal)", kind.name()),
                color,
                xs: (0..ys.len()).map(|i| i as f64 * dt).collect(),
                ys,
                band: None,
                dashed: kind == RewardKind::Abs,
            });
        }
    }
    // Every method with runs (IASA's line appears when the sweep holds it).
    for kind in RewardKind::METHODS {
        let Some(median) = sweep.median_run(env, kind, policy) else { continue };
        let Some(median_traj) = median.traj(policy) else { continue };
        let runs = sweep.runs_of(env, kind);
        let seqs: Vec<&[f64]> = runs.iter().filter_map(|r| r.traj(policy)).map(|t| pick(t, q)).collect();
        let ys: Vec<f64> = pick(median_traj, q).iter().take(steps).copied().collect();
        lines.push(Line {
            label: format!("{} (seed {})", method_label(kind), median.seed),
            color: variant_color(kind),
            xs: (0..ys.len()).map(|i| i as f64 * dt).collect(),
            band: band_of(&seqs, steps),
            ys,
            dashed: false,
        });
    }
    lines
}

/// The learning-curve lines of one model: `f` picks the plotted value of an evaluation.
fn curve_lines(sweep: &SweepData, env: EnvKind, f: fn(&CurvePoint) -> f64) -> Vec<Line> {
    let mut lines = Vec::new();
    for kind in RewardKind::METHODS {
        let Some(median) = sweep.median_run(env, kind, Policy::Final) else { continue };
        let runs = sweep.runs_of(env, kind);
        let values: Vec<Vec<f64>> = runs.iter().map(|r| r.curve.iter().map(f).collect()).collect();
        let seqs: Vec<&[f64]> = values.iter().map(Vec::as_slice).collect();
        lines.push(Line {
            label: format!("{} (seed {})", method_label(kind), median.seed),
            color: variant_color(kind),
            xs: median.curve.iter().map(|c| c.env_steps as f64).collect(),
            ys: median.curve.iter().map(f).collect(),
            band: band_of(&seqs, median.curve.len()),
            dashed: false,
        });
    }
    lines
}

/// Every finite value a panel draws (after `tf`), for its axis range.
fn values(lines: &[Line], tf: fn(f64) -> f64) -> impl Iterator<Item = f64> + '_ {
    lines
        .iter()
        .flat_map(|l| {
            let band = l.band.iter().flat_map(|(lo, hi)| lo.iter().chain(hi));
            l.ys.iter().chain(band)
        })
        .map(move |&v| tf(v))
        .filter(|v| v.is_finite())
}

fn x_range(lines: &[Line], fallback: f64) -> (f64, f64) {
    let hi = lines.iter().flat_map(|l| l.xs.iter().copied()).fold(0.0f64, f64::max);
    (0.0, if hi > 0.0 { hi } else { fallback })
}

fn identity(v: f64) -> f64 {
    v
}

/// The values `m · 10^k` within `[lo, hi]` for every lead `m`, ascending.
fn log_ticks(lo: f64, hi: f64, leads: &[f64]) -> Vec<f64> {
    if !(lo > 0.0 && hi >= lo && hi.is_finite()) {
        return Vec::new();
    }
    let mut out = Vec::new();
    for k in (lo.log10().floor() as i32)..=(hi.log10().ceil() as i32) {
        for m in leads {
            let v = m * 10f64.powi(k);
            if v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9) {
                out.push(v);
            }
        }
    }
    out.sort_by(f64::total_cmp);
    out
}

/// Magnitudes for a log axis; zero is mapped onto the floor.
const LOG_FLOOR: f64 = 1e-12;
fn magnitude(v: f64) -> f64 {
    v.abs().max(LOG_FLOOR)
}

fn linear_y(lines: &[Line]) -> (f64, f64) {
    let (lo, hi) = values(lines, identity).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-9);
    (lo - pad, hi + pad)
}

fn log_y(lines: &[Line], tf: fn(f64) -> f64) -> (f64, f64) {
    let (lo, hi) = values(lines, tf).fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() || hi <= 0.0 {
        return (1e-3, 1.0);
    }
    (lo / 2.0, (hi * 2.0).max(lo * 10.0))
}

/// Draw one panel. `tf` maps data onto the y axis (identity, or magnitude for a log axis).
#[allow(clippy::too_many_arguments)]
fn panel<Y>(
    area: &DrawingArea<SVGBackend, plotters::coord::Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    x: (f64, f64),
    y: Y,
    lines: &[Line],
    tf: fn(f64) -> f64,
    log: bool,
    x_fmt: Option<fn(&f64) -> String>,
) -> Result<()>
where
    Y: AsRangedCoord<Value = f64>,
    Y::CoordDescType: ValueFormatter<f64>,
    <Y::CoordDescType as Ranged>::ValueType: From<f64>,
{
    let err = |e: &dyn std::fmt::Display| anyhow!("drawing `{title}`: {e}");
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(x.0..x.1, y)
        .map_err(|e| err(&e))?;
    let decade = |v: &f64| format!("{v:.0e}");
    let mut mesh = chart.configure_mesh();
    mesh.x_desc(x_label).y_desc(y_label).light_line_style(RGBColor(235, 235, 235));
    if log {
        mesh.y_label_formatter(&decade);
    }
    if let Some(f) = &x_fmt {
        mesh.x_label_formatter(f);
    }
    mesh.draw().map_err(|e| err(&e))?;
    let finite = |xs: &[f64], ys: &[f64]| -> Vec<(f64, f64)> {
        xs.iter().zip(ys).map(|(&x, &y)| (x, tf(y))).filter(|(_, y)| y.is_finite()).collect()
    };
    for l in lines {
        if let Some((lo, hi)) = &l.band {
            let n = lo.len().min(l.xs.len());
            let mut pts = finite(&l.xs[..n], &hi[..n]);
            let mut lower = finite(&l.xs[..n], &lo[..n]);
            lower.reverse();
            pts.extend(lower);
            if pts.len() >= 3 {
                chart
                    .draw_series(std::iter::once(Polygon::new(pts, l.color.mix(0.15).filled())))
                    .map_err(|e| err(&e))?;
            }
        }
    }
    for l in lines {
        let pts = finite(&l.xs, &l.ys);
        let color = l.color;
        let style = color.stroke_width(2);
        let anno = if l.dashed {
            chart.draw_series(DashedLineSeries::new(pts, 8, 5, style)).map_err(|e| err(&e))?
        } else {
            chart.draw_series(LineSeries::new(pts, style)).map_err(|e| err(&e))?
        };
        anno.label(l.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(2)));
    }
    if lines.iter().all(|l| l.xs.is_empty()) {
        area.draw_text("no data", &("sans-serif", 18).into_text_style(area), (120, 80)).map_err(|e| err(&e))?;
    } else {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| err(&e))?;
    }
    Ok(())
}

/// A time-series figure: a linear panel, and below it |value| on a log axis when `log_panel`
/// (the steady-state error spans decades and is invisible on the linear axis).
#[allow(clippy::too_many_arguments)]
fn time_series(
    path: &Path,
    title: &str,
    log_title: &str,
    y_label: &str,
    lines: &[Line],
    log_panel: bool,
    steps: usize,
    dt: f64,
) -> Result<()> {
    let height = if log_panel { 860 } else { 480 };
    let root = SVGBackend::new(path, (960, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let x = x_range(lines, steps as f64 * dt);
    let x_label = format!("time [s] (first {steps} steps, dt = {dt} s)");
    if log_panel {
        let (top, bottom) = root.split_vertically(height / 2);
        let (lo, hi) = linear_y(lines);
        panel(&top, title, &x_label, y_label, x, lo..hi, lines, identity, false, None)?;
        let (lo, hi) = log_y(lines, magnitude);
        panel(
            &bottom,
            &format!("{log_title} (log scale)"),
            &x_label,
            &format!("{log_title} [m]"),
            x,
            (lo..hi).log_scale(),
            lines,
            magnitude,
            true,
            None,
        )?;
    } else {
        let (lo, hi) = linear_y(lines);
        panel(&root, title, &x_label, y_label, x, lo..hi, lines, identity, false, None)?;
    }
    root.present().map_err(|e| anyhow!("{}: {e}", path.display()))
}

fn cost(v: f64) -> f64 {
    (-v).max(LOG_FLOOR)
}

/// An environment-step tick: whole thousands as `20k` (plotters' own labels read `20000.0`, and
/// the last one was cut at the right edge), anything else as a whole number.
fn steps_label(v: &f64) -> String {
    let r = v.round();
    if r != 0.0 && r % 1000.0 == 0.0 {
        format!("{}k", r / 1000.0)
    } else {
        format!("{r}")
    }
}

/// The learning curves of one model: steady-state error and episodic cost against environment
/// steps (the budget's unit, the same for every variant).
fn learning_curves(path: &Path, sweep: &SweepData, env: EnvKind) -> Result<()> {
    let root = SVGBackend::new(path, (960, 860)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    let (top, bottom) = root.split_vertically(430);
    let env_steps = sweep.config(env).train.env_steps as f64;
    let sse_lines = curve_lines(sweep, env, |c| c.metrics.steady_state_error);
    let (lo, hi) = log_y(&sse_lines, magnitude);
    panel(
        &top,
        &format!("{}: steady-state error of the evaluated policy", model_title(env)),
        "environment steps",
        "steady-state error |err_T| [m] (log)",
        x_range(&sse_lines, env_steps),
        (lo..hi).log_scale(),
        &sse_lines,
        magnitude,
        true,
        Some(steps_label),
    )?;
    let mut cost_lines = curve_lines(sweep, env, |c| c.metrics.episodic_reward);
    let x = x_range(&cost_lines, env_steps);
    for (kind, color) in [(RewardKind::Qua, OPTIMAL_QUA), (RewardKind::Abs, OPTIMAL_ABS)] {
        if let Some(o) = sweep.optimal_of(env, kind) {
            cost_lines.push(Line {
                label: format!("IPO-{} (optimal)", kind.name()),
                color,
                xs: vec![x.0, x.1],
                ys: vec![o.metrics.episodic_reward; 2],
                band: None,
                dashed: true,
            });
        }
    }
    let (lo, hi) = log_y(&cost_lines, cost);
    panel(
        &bottom,
        &format!("{}: episodic cost of the evaluated policy", model_title(env)),
        "environment steps",
        "episodic cost −Σ C_base (log)",
        x,
        (lo..hi).log_scale(),
        &cost_lines,
        cost,
        true,
        Some(steps_label),
    )?;
    root.present().map_err(|e| anyhow!("{}: {e}", path.display()))
}

/// The per-seed dot plot of one model: the steady-state error of every seed, one column per
/// variant, on a log axis; filled dots are the final policies, hollow ones (to the right) the best
/// policies, a cross the paper's single run.
pub fn seed_dots(path: &Path, sweep: &SweepData, env: EnvKind) -> Result<()> {
    let err = |e: &dyn std::fmt::Display| anyhow!("{}: {e}", path.display());
    let root = SVGBackend::new(path, (960, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    // (x, y, kind, policy) of every dot; the x spread within a column keeps equal values apart.
    let mut dots: Vec<(f64, f64, RewardKind, Policy)> = Vec::new();
    // The paper's four columns, and IASA's fifth when the sweep holds runs of it.
    let shown: Vec<RewardKind> =
        RewardKind::METHODS.into_iter().filter(|k| !k.is_iasa() || !sweep.runs_of(env, *k).is_empty()).collect();
    for (col, &kind) in shown.iter().enumerate() {
        for (offset, policy) in [(-0.17, Policy::Final), (0.17, Policy::Best)] {
            let runs: Vec<f64> = sweep
                .runs_of(env, kind)
                .iter()
                .filter_map(|r| r.metrics(policy))
                .map(|m| m.steady_state_error)
                .collect();
            let n = runs.len().max(1) as f64;
            for (i, v) in runs.into_iter().enumerate() {
                let jitter = (i as f64 + 0.5) / n * 0.2 - 0.1;
                dots.push((col as f64 + offset + jitter, magnitude(v), kind, policy));
            }
        }
    }
    // The paper has no IASA run: no cross in its column.
    let paper: Vec<(f64, f64, RewardKind)> =
        shown.iter().enumerate().map(|(c, &k)| (c as f64, paper_ddpg(env, k).0, k)).filter(|p| !p.1.is_nan()).collect();
    let all = dots.iter().map(|d| d.1).chain(paper.iter().map(|p| p.1));
    let (lo, hi) = all.fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    let (lo, hi) = if lo.is_finite() && hi > 0.0 { (lo / 3.0, hi * 3.0) } else { (1e-6, 1.0) };
    let names: Vec<&str> = shown.iter().map(|k| method_label(*k)).collect();
    let label = |x: &f64| {
        let i = x.round();
        if (x - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < names.len() {
            names[i as usize].to_string()
        } else {
            String::new()
        }
    };
    let decade = |v: &f64| format!("{v:.0e}");
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{}: steady-state error per seed (filled: final policy, hollow: best, ×: paper)", model_title(env)),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(-0.5f64..(shown.len() as f64 - 0.5), (lo..hi).log_scale())
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_labels(shown.len())
        .x_label_formatter(&label)
        .y_label_formatter(&decade)
        .y_desc("steady-state error |err_T| [m] (log)")
        .disable_x_mesh()
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| err(&e))?;
    chart
        .draw_series(dots.iter().map(|&(x, y, kind, policy)| {
            let c = variant_color(kind);
            let style = if policy == Policy::Final { c.filled() } else { c.stroke_width(2) };
            Circle::new((x, y), 5, style)
        }))
        .map_err(|e| err(&e))?;
    chart
        .draw_series(paper.iter().map(|&(x, y, _)| Cross::new((x, y), 7, BLACK.stroke_width(2))))
        .map_err(|e| err(&e))?;
    if dots.is_empty() {
        root.draw_text("no runs", &("sans-serif", 18).into_text_style(&root), (120, 80)).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))
}

/// The ablation figure of one model: for every row of the report's ablation table, the median
/// steady-state error (left) and the median episodic cost −Σ C_base (right) with their 95 %
/// intervals, on log axes, one line per option and method, grouped by option under its name;
/// dashed lines mark the optimal baselines' costs. It shows at a glance what the table's columns
/// say row by row (e.g. how each variant's error moves with the budget).
pub fn ablation_chart(path: &Path, sweep: &SweepData, env: EnvKind, rows: &[AblationRow]) -> Result<()> {
    let err = |e: &dyn std::fmt::Display| anyhow!("{}: {e}", path.display());
    // Slot of every row, top to bottom: a heading slot per option, then one per method.
    let mut slots: Vec<(usize, Option<&AblationRow>, &str)> = Vec::new();
    for (i, row) in rows.iter().enumerate() {
        if i == 0 || rows[i - 1].option != row.option {
            slots.push((slots.len(), None, row.option.as_str()));
        }
        slots.push((slots.len(), Some(row), ""));
    }
    let n = slots.len().max(1) as f64;
    let y_of = |slot: usize| n - slot as f64 - 0.5;
    let (top_margin, bottom_area, row_px) = (50u32, 45u32, 18u32);
    let height = top_margin + bottom_area + 20 + row_px * slots.len().max(1) as u32;
    let root = SVGBackend::new(path, (1200, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let title = format!(
        "{}: ablations, final policies (median and 95 % interval over seeds; dashed: optimal cost, black IPO-qua, grey IPO-abs)",
        model_title(env)
    );
    root.draw_text(&title, &("sans-serif", 16).into_text_style(&root), (12, 12)).map_err(|e| err(&e))?;
    let body = root.margin(top_margin, 0, 0, 0);
    let (labels, plots) = body.split_horizontally(280);
    let (left, right) = plots.split_horizontally(460);

    let range = |vals: &mut dyn Iterator<Item = f64>| {
        let (lo, hi) =
            vals.filter(|v| v.is_finite() && *v > 0.0).fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
        if lo.is_finite() && hi > 0.0 {
            (lo / 2.0, (hi * 2.0).max(lo * 10.0))
        } else {
            (1e-3, 1.0)
        }
    };
    let sse_iv = |r: &AblationRow| r.sse.map(|i| (magnitude(i.estimate), magnitude(i.lo), magnitude(i.hi)));
    // A reward interval [lo, hi] is a cost interval [−hi, −lo].
    let cost_iv = |r: &AblationRow| r.reward.map(|i| (cost(i.estimate), cost(i.hi), cost(i.lo)));
    let optima: Vec<(f64, RGBColor)> = [(RewardKind::Qua, OPTIMAL_QUA), (RewardKind::Abs, OPTIMAL_ABS)]
        .into_iter()
        .filter_map(|(k, c)| sweep.base_optimum(env, k).map(|o| (cost(o.metrics.episodic_reward), c)))
        .collect();
    let sse_range = range(&mut rows.iter().filter_map(sse_iv).flat_map(|(e, l, h)| [e, l, h]));
    let cost_range =
        range(&mut rows.iter().filter_map(cost_iv).flat_map(|(e, l, h)| [e, l, h]).chain(optima.iter().map(|o| o.0)));

    let mut row_pixels = Vec::new();
    for (area, (lo, hi), x_desc, iv, is_left) in [
        (
            &left,
            sse_range,
            "steady-state error |err_T| [m] (log)",
            &sse_iv as &dyn Fn(&AblationRow) -> Option<(f64, f64, f64)>,
            true,
        ),
        (&right, cost_range, "episodic cost −Σ C_base (log)", &cost_iv, false),
    ] {
        // Errors span decades and are labelled at powers of ten; costs mostly lie within one,
        // where plain numbers read better, labelled at 1, 2, 3 and 5 times a power of ten (so the
        // labels of a long axis do not run into each other near its end, and a narrow one, such
        // as 3–40, still has a label below 10). Light lines at every integer multiple.
        let leads: &[f64] = if is_left { &[1.0] } else { &[1.0, 2.0, 3.0, 5.0] };
        let mut bold = log_ticks(lo, hi, leads);
        if bold.len() < 2 {
            bold = log_ticks(lo, hi, &[1.0, 2.0, 3.0, 5.0]);
        }
        let light = log_ticks(lo, hi, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]);
        let x = (lo..hi).log_scale().with_key_points(bold).with_light_points(light);
        let mut chart = ChartBuilder::on(area)
            .margin_right(16)
            .x_label_area_size(bottom_area)
            .y_label_area_size(8)
            .build_cartesian_2d(x, 0f64..n)
            .map_err(|e| err(&e))?;
        let tick = |v: &f64| {
            if is_left {
                format!("{v:.0e}")
            } else if *v >= 1.0 {
                format!("{v:.0}")
            } else {
                format!("{v:.2}")
            }
        };
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .x_label_formatter(&tick)
            .y_labels(0)
            .disable_y_mesh()
            .max_light_lines(4)
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| err(&e))?;
        // A rule above every option's heading.
        for &(slot, row, _) in &slots {
            if row.is_none() && slot > 0 {
                let y = y_of(slot) + 0.5;
                chart
                    .draw_series(std::iter::once(PathElement::new(vec![(lo, y), (hi, y)], RGBColor(190, 190, 190))))
                    .map_err(|e| err(&e))?;
            }
        }
        if !is_left {
            for &(c, color) in &optima {
                chart
                    .draw_series(DashedLineSeries::new(vec![(c, 0.0), (c, n)], 6, 4, color.stroke_width(1)))
                    .map_err(|e| err(&e))?;
            }
        }
        for &(slot, row, _) in &slots {
            let Some(row) = row else { continue };
            let Some((est, l, h)) = iv(row) else { continue };
            let y = y_of(slot);
            let c = variant_color(row.kind);
            if row.runs() > 1 {
                chart
                    .draw_series(std::iter::once(PathElement::new(vec![(l, y), (h, y)], c.stroke_width(2))))
                    .map_err(|e| err(&e))?;
            }
            chart.draw_series(std::iter::once(Circle::new((est, y), 4, c.filled()))).map_err(|e| err(&e))?;
        }
        if is_left {
            row_pixels = slots.iter().map(|&(slot, _, _)| chart.backend_coord(&(lo, y_of(slot))).1).collect();
        }
    }
    // The labels, level with their rows: option headings, then the methods in their colours.
    let (label_x, _) = labels.get_base_pixel();
    for (&(_, row, heading), &py) in slots.iter().zip(&row_pixels) {
        let (text, style) = match row {
            None => (heading.to_string(), ("sans-serif", 14).into_text_style(&root)),
            Some(r) => (
                match r.seeds_note.trim().strip_prefix('(').and_then(|n| n.strip_suffix(')')) {
                    Some(note) => format!("{} ({}, {note})", method_label(r.kind), r.runs()),
                    None => format!("{} ({})", method_label(r.kind), r.runs()),
                },
                ("sans-serif", 13).into_font().color(&variant_color(r.kind)),
            ),
        };
        let x = label_x + if row.is_none() { 12 } else { 28 };
        root.draw_text(&text, &style.pos(Pos::new(HPos::Left, VPos::Center)), (x, py)).map_err(|e| err(&e))?;
    }
    if rows.is_empty() {
        root.draw_text("no runs", &("sans-serif", 18).into_text_style(&root), (300, 80)).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))
}

/// Write the per-seed dot plot of `env` into `dir` (`seeds_<env>.svg`, shown beside the tables);
/// it needs only the runs' metrics, so `pool` draws it too.
pub fn seed_dots_figure(sweep: &SweepData, env: EnvKind, dir: &Path) -> Result<Figure> {
    let file = format!("seeds_{}.svg", env.name());
    seed_dots(&dir.join(&file), sweep, env)?;
    Ok(Figure {
        file,
        place: Place::Tables(env),
        policy: Policy::Final,
        caption: format!(
            "{}: steady-state error of every seed and variant (log axis); filled dots: final policies, hollow: best policies, ×: the paper's single run.",
            model_title(env)
        ),
    })
}

/// Write every figure of the sweep into `dir`; returns them in report order. The time-series
/// figures exist for the final policies (`fig*.svg`, embedded in the report) and for the best
/// ones (`fig*_best.svg`); the per-seed dot plots and the learning curves are one per model.
pub fn write_all(sweep: &SweepData, ablations: &[(EnvKind, Vec<AblationRow>)], dir: &Path) -> Result<Vec<Figure>> {
    let mut figs = Vec::new();
    for env in sweep.envs() {
        let dt = sweep.config(env).model.dt_s;
        let (steps, err_stem, rate_stem, err_title, rate_title, err_label, rate_label, paper_figs) = match env {
            EnvKind::Acc => (
                400,
                "fig3_acc_spacing_error",
                "fig4_acc_jerk",
                "ACC: spacing error e",
                "ACC: jerk (u − a_r)/τ",
                "spacing error e [m]".to_string(),
                format!("jerk [{}]", rate_unit(env)),
                (3, 4),
            ),
            EnvKind::Lane => (
                100,
                "fig5_lane_lateral_offset",
                "fig6_lane_wheel_angle_rate",
                "lane change: lateral offset y",
                "lane change: wheel-angle rate (δ − δ_old)/τ",
                "lateral offset y [m]".to_string(),
                format!("wheel-angle rate [{}]", rate_unit(env)),
                (5, 6),
            ),
        };
        for policy in [Policy::Final, Policy::Best] {
            let suffix = if policy == Policy::Best { "_best" } else { "" };
            let which = format!("{} policies", policy.name());
            let file = format!("{err_stem}{suffix}.svg");
            let title = format!("{err_title} ({which})");
            let lines = trajectory_lines(sweep, env, policy, Quantity::Error, steps + 1, dt);
            let log_title = format!("|{}|", err_label.trim_end_matches(" [m]"));
            time_series(&dir.join(&file), &title, &log_title, &err_label, &lines, true, steps, dt)?;
            figs.push(Figure {
                file,
                place: Place::Figures,
                policy,
                caption: format!(
                    "{title}, the paper's Fig. {}: first {steps} steps; below, its magnitude on a log axis.",
                    paper_figs.0
                ),
            });
            let file = format!("{rate_stem}{suffix}.svg");
            let title = format!("{rate_title} ({which})");
            let lines = trajectory_lines(sweep, env, policy, Quantity::Rate, steps, dt);
            time_series(&dir.join(&file), &title, "", &rate_label, &lines, false, steps, dt)?;
            figs.push(Figure {
                file,
                place: Place::Figures,
                policy,
                caption: format!("{title}, the paper's Fig. {}: first {steps} steps.", paper_figs.1),
            });
        }
        figs.push(seed_dots_figure(sweep, env, dir)?);
        let file = format!("learning_{}.svg", env.name());
        learning_curves(&dir.join(&file), sweep, env)?;
        figs.push(Figure {
            file,
            place: Place::Figures,
            policy: Policy::Final,
            caption: format!(
                "{}: learning curves (deterministic evaluations every {} environment steps); the line is the seed whose final episodic reward is the median, the band spans all seeds.",
                model_title(env),
                sweep.config(env).train.eval_every_steps
            ),
        });
        let rows = ablations.iter().find(|(e, _)| *e == env).map(|(_, r)| r);
        if let Some(rows) = rows.filter(|_| sweep.ablations.iter().any(|a| a.runs.iter().any(|r| r.0 == env))) {
            let file = format!("ablations_{}.svg", env.name());
            ablation_chart(&dir.join(&file), sweep, env, rows)?;
            figs.push(Figure {
                file,
                place: Place::Ablations(env),
                policy: Policy::Final,
                caption: format!(
                    "{}: every row of the ablation table, final policies: median steady-state error (left) and median episodic cost −Σ C_base (right) with 95 % intervals, log axes; the number after a method is its seeds.",
                    model_title(env)
                ),
            });
        }
    }
    Ok(figs)
}

/// A point at `(x, y)`, or, above `cap`, a triangle on the axis's edge with the value written
/// beside it at `label_y`.
fn capped_point<DB: DrawingBackend>(
    chart: &mut ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    (x, y): (f64, f64),
    cap: f64,
    label_y: f64,
    c: RGBColor,
) -> std::result::Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    if y > cap {
        chart.draw_series(std::iter::once(TriangleMarker::new((x, cap), 6, c.filled())))?;
        let style = ("sans-serif", 12).into_font().color(&c).pos(Pos::new(HPos::Left, VPos::Center));
        chart.draw_series(std::iter::once(Text::new(format!(" {y:.0} %"), (x, label_y), style)))?;
    } else {
        chart.draw_series(std::iter::once(Circle::new((x, y), 5, c.filled())))?;
    }
    Ok(())
}

/// The budget figure of one model (`pireward budgets`): final policies, one column of points per
/// budget (x: the budget as a multiple of the model's default), four panels — P(sse_PI <
/// sse_qua) with its 95 % interval (line: 0.5), the median reward cost against qua in percent
/// (dashed: the claim's limit), P(TV_PI < TV_abs) with its interval (line: 0.5), and the median
/// slip of qua's and the PI variants' final policies from their best (`budgets::Slip`) with its
/// interval, capped at 60 % with the value written beside. The methods sit a little apart within
/// a column so that their intervals do not hide each other.
pub fn budget_chart(path: &Path, env: EnvKind, rows: &[&crate::budgets::Row<'_>]) -> Result<()> {
    use crate::report::ClaimOf;
    let err = |e: &dyn std::fmt::Display| anyhow!("{}: {e}", path.display());
    let root = SVGBackend::new(path, (900, 1160)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let title = format!("{}: the claims at each step budget (final policies, 95 % intervals)", model_title(env));
    root.draw_text(&title, &("sans-serif", 18).into_text_style(&root), (12, 10)).map_err(|e| err(&e))?;
    // qua (drawn in the slip panel only), then the methods that have an error claim somewhere,
    // in the report's order.
    let mut kinds: Vec<RewardKind> = vec![RewardKind::Qua];
    for r in rows {
        for c in &r.claims[0].1 {
            if let ClaimOf::LowerError(k) = c.of {
                if c.outcome != crate::report::Outcome::NotAssessable && !kinds.contains(&k) {
                    kinds.push(k);
                }
            }
        }
    }
    let mut x = 40;
    for k in &kinds {
        let style = ("sans-serif", 14).into_font().color(&variant_color(*k));
        root.draw_text(&format!("● {}", method_label(*k)), &style, (x, 36)).map_err(|e| err(&e))?;
        x += 150;
    }
    let xs: Vec<f64> = rows.iter().map(|r| r.multiple()).collect();
    let (xmin, xmax) = xs.iter().fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(*v), b.max(*v)));
    let (xmin, xmax) = if xmin.is_finite() { (xmin, xmax) } else { (0.0, 1.0) };
    let pad = ((xmax - xmin) * 0.08).max(0.3);
    let spread = pad * 0.5;
    let offset = |k: RewardKind| {
        let i = kinds.iter().position(|x| *x == k).unwrap_or(0) as f64;
        let n = kinds.len().max(1) as f64;
        (i - (n - 1.0) / 2.0) * spread / n
    };
    // A capped point's label sits one line lower per method, so neighbours do not overprint.
    let row = |k: RewardKind| kinds.iter().position(|x| *x == k).unwrap_or(0) as f64;
    // (x, estimate, lo, hi, kind) of every point of a panel.
    type Point = (f64, f64, f64, f64, RewardKind);
    let mut error_points: Vec<Point> = Vec::new();
    let mut cost_points: Vec<(f64, f64, RewardKind)> = Vec::new();
    let mut tv_points: Vec<Point> = Vec::new();
    let mut slip_points: Vec<Point> = Vec::new();
    for r in rows {
        for sl in r.slips.iter().filter(|sl| kinds.contains(&sl.method)) {
            if let Some(i) = &sl.median {
                slip_points.push((r.multiple() + offset(sl.method), i.estimate, i.lo, i.hi, sl.method));
            }
        }
        for c in &r.claims[0].1 {
            match c.of {
                ClaimOf::LowerError(k) => {
                    if let Some(i) = &c.comparisons[0].improvement {
                        error_points.push((r.multiple() + offset(k), i.estimate, i.lo, i.hi, k));
                    }
                    if let (Some(cost), true) = (c.cost, c.outcome != crate::report::Outcome::NotAssessable) {
                        cost_points.push((r.multiple() + offset(k), cost, k));
                    }
                }
                ClaimOf::SmootherThanAbs(k) => {
                    if let Some(i) = &c.comparisons[1].improvement {
                        tv_points.push((r.multiple() + offset(k), i.estimate, i.lo, i.hi, k));
                    }
                }
                ClaimOf::AbsJerkier => {}
            }
        }
    }
    let limit = crate::report::COST_LIMIT_PCT;
    // Costs of several hundred percent (a failed variant) would flatten the ones near the limit
    // that decide the claim: the axis stops at CAP and such points sit on its edge, labelled.
    const CAP: f64 = 100.0;
    let (cmin, cmax) =
        cost_points.iter().fold((0.0f64.min(-limit), limit * 2.0), |(a, b), p| (a.min(p.1), b.max(p.1.min(CAP))));
    let cpad = (cmax - cmin) * 0.08;
    // Slips of a failed variant (hundreds of percent) are capped the same way.
    const SLIP_CAP: f64 = 60.0;
    let smax = slip_points.iter().fold(10.0f64, |a, p| a.max(p.3.min(SLIP_CAP)));
    let spad = smax * 0.08;
    let body = root.margin(56, 8, 8, 8);
    let panels = body.split_evenly((4, 1));
    let x_label = |v: &f64| format!("{v}×");
    for (pi, area) in panels.iter().enumerate() {
        let (ylo, yhi, desc) = match pi {
            0 => (0.0, 1.0, "P(sse_PI < sse_qua)".to_string()),
            1 => (cmin - cpad, cmax + cpad, format!("median reward cost vs qua [%] (dashed: {limit} %)")),
            2 => (0.0, 1.0, "P(TV_PI < TV_abs)".to_string()),
            _ => (0.0, smax + spad, "median slip of final from best [%]".to_string()),
        };
        let x_range = (xmin - pad)..(xmax + pad);
        let mut chart = ChartBuilder::on(area)
            .margin(6)
            .x_label_area_size(if pi == 3 { 40 } else { 22 })
            .y_label_area_size(70)
            .build_cartesian_2d(x_range, ylo..yhi)
            .map_err(|e| err(&e))?;
        let mut mesh = chart.configure_mesh();
        mesh.x_labels(12).x_label_formatter(&x_label).y_desc(desc).light_line_style(RGBColor(235, 235, 235));
        if pi == 3 {
            mesh.x_desc("step budget (multiple of the model's default)");
        }
        mesh.draw().map_err(|e| err(&e))?;
        let line = |y: f64| vec![(xmin - pad, y), (xmax + pad, y)];
        match pi {
            1 => {
                chart
                    .draw_series(std::iter::once(PathElement::new(line(0.0), RGBColor(150, 150, 150))))
                    .map_err(|e| err(&e))?;
                chart
                    .draw_series(DashedLineSeries::new(line(limit), 6, 4, BLACK.stroke_width(1)))
                    .map_err(|e| err(&e))?;
                for &(x, y, k) in &cost_points {
                    capped_point(&mut chart, (x, y), CAP, CAP - cpad * (0.6 + row(k)), variant_color(k))
                        .map_err(|e| err(&e))?;
                }
            }
            3 => {
                for &(x, est, lo, hi, k) in &slip_points {
                    let c = variant_color(k);
                    let top = hi.min(SLIP_CAP);
                    chart
                        .draw_series(std::iter::once(PathElement::new(
                            vec![(x, lo.min(SLIP_CAP)), (x, top)],
                            c.stroke_width(2),
                        )))
                        .map_err(|e| err(&e))?;
                    capped_point(&mut chart, (x, est), SLIP_CAP, SLIP_CAP - spad * (0.6 + row(k)), c)
                        .map_err(|e| err(&e))?;
                }
            }
            _ => {
                chart
                    .draw_series(DashedLineSeries::new(line(0.5), 6, 4, BLACK.stroke_width(1)))
                    .map_err(|e| err(&e))?;
                let points = if pi == 0 { &error_points } else { &tv_points };
                for &(x, est, lo, hi, k) in points {
                    let c = variant_color(k);
                    chart
                        .draw_series(std::iter::once(PathElement::new(vec![(x, lo), (x, hi)], c.stroke_width(2))))
                        .map_err(|e| err(&e))?;
                    chart.draw_series(std::iter::once(Circle::new((x, est), 5, c.filled()))).map_err(|e| err(&e))?;
                }
            }
        }
    }
    if rows.is_empty() {
        root.draw_text("no runs", &("sans-serif", 18).into_text_style(&root), (120, 80)).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))
}

#[cfg(test)]
mod tests {
    use super::{log_ticks, steps_label};

    #[test]
    fn step_ticks_read_in_thousands() {
        assert_eq!(steps_label(&20000.0), "20k");
        assert_eq!(steps_label(&640000.0), "640k");
        assert_eq!(steps_label(&0.0), "0");
        assert_eq!(steps_label(&2500.4), "2500", "not a whole thousand: the whole number");
    }

    #[test]
    fn log_ticks_label_a_narrow_cost_axis_below_ten() {
        // The lane change's ablation cost axis: 1, 2, 3, 5 × 10^k within it, so 3 and 5 too.
        assert_eq!(log_ticks(2.4, 45.0, &[1.0, 2.0, 3.0, 5.0]), [3.0, 5.0, 10.0, 20.0, 30.0]);
        assert_eq!(log_ticks(3e-3, 0.2, &[1.0]), [1e-2, 1e-1]);
        assert_eq!(log_ticks(1.0, 1.0, &[1.0]), [1.0], "an end on a tick counts");
        assert!(log_ticks(0.0, 5.0, &[1.0]).is_empty() && log_ticks(5.0, 2.0, &[1.0]).is_empty());
    }
}
