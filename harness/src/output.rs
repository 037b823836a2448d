//! Files a run writes: the per-step trajectory CSV (shared by `optimal`, `simulate` and training
//! evaluations), the replayable action list, and metric summaries. CSV goes through the `csv`
//! crate; numbers are written in shortest round-trip form, so reading them back gives the same
//! `f64`.

use std::path::Path;

use anyhow::{Context, Result};
use pireward::{Env, EnvKind, Metrics, Trajectory};

/// Column names of the state components, in state order.
pub fn state_names(env: EnvKind) -> &'static [&'static str] {
    match env {
        EnvKind::Acc => &["e", "e_v", "a_r"],
        EnvKind::Lane => &["y", "phi", "u", "v", "omega", "delta_old"],
    }
}

/// Write `traj` as CSV: a header `t,<state components>,action,rate,base_cost`, then one row per
/// step `t = 0 … T`; the final-state row `t = T` leaves action, rate and base_cost empty.
pub fn write_trajectory_csv(path: &Path, env: &Env, traj: &Trajectory) -> Result<()> {
    let names = state_names(env.kind());
    let write = || -> Result<()> {
        let mut w = csv::WriterBuilder::new().has_headers(false).from_path(path)?;
        w.write_record(std::iter::once("t").chain(names.iter().copied()).chain(["action", "rate", "base_cost"]))?;
        for (t, s) in traj.states.iter().enumerate() {
            let step = (t < traj.actions.len()).then(|| (traj.actions[t], traj.rates[t], traj.base_costs[t]));
            w.serialize((t, &s[..names.len()], step.map(|x| x.0), step.map(|x| x.1), step.map(|x| x.2)))?;
        }
        w.flush()?;
        Ok(())
    };
    write().with_context(|| format!("cannot write {}", path.display()))
}

/// Write an action sequence in the format `pireward simulate --actions` reads: one number per
/// line, no header.
pub fn write_actions(path: &Path, actions: &[f64]) -> Result<()> {
    let write = || -> Result<()> {
        let mut w = csv::WriterBuilder::new().has_headers(false).from_path(path)?;
        for u in actions {
            w.serialize([u])?;
        }
        w.flush()?;
        Ok(())
    };
    write().with_context(|| format!("cannot write {}", path.display()))
}

/// Add the six metrics under their names to a JSON object.
pub fn add_metrics(obj: &mut serde_json::Value, m: &Metrics) {
    for (name, x) in Metrics::NAMES.iter().zip(m.values()) {
        obj[*name] = serde_json::json!(x);
    }
}

/// Write a JSON value, pretty-printed, with a trailing newline.
pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("a JSON value always serialises");
    std::fs::write(path, text + "\n").with_context(|| format!("cannot write {}", path.display()))
}
