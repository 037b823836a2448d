//! Files a run writes: the per-step trajectory CSV (shared by `optimal`, `simulate` and training
//! evaluations), the replayable action list, and metric summaries.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::{Context, Result};
use pireward::{Env, EnvKind, Trajectory};

/// Column names of the state components, in state order.
pub fn state_names(env: EnvKind) -> &'static [&'static str] {
    match env {
        EnvKind::Acc => &["e", "e_v", "a_r"],
        EnvKind::Lane => &["y", "phi", "u", "v", "omega", "delta_old"],
    }
}

fn create(path: &Path) -> Result<BufWriter<File>> {
    Ok(BufWriter::new(File::create(path).with_context(|| format!("cannot create {}", path.display()))?))
}

/// Write `traj` as CSV: a header `t,<state components>,action,rate,base_cost`, then one row per
/// step `t = 0 … T`; the final-state row `t = T` leaves action, rate and base_cost empty. Numbers
/// are printed in Rust's shortest round-trip form, so reading them back gives the same `f64`.
pub fn write_trajectory_csv(path: &Path, env: &Env, traj: &Trajectory) -> Result<()> {
    let mut w = create(path)?;
    let names = state_names(env.kind());
    let write = |w: &mut BufWriter<File>| -> std::io::Result<()> {
        writeln!(w, "t,{},action,rate,base_cost", names.join(","))?;
        for (t, s) in traj.states.iter().enumerate() {
            write!(w, "{t}")?;
            for x in &s[..names.len()] {
                write!(w, ",{x:?}")?;
            }
            if t < traj.actions.len() {
                writeln!(w, ",{:?},{:?},{:?}", traj.actions[t], traj.rates[t], traj.base_costs[t])?;
            } else {
                writeln!(w, ",,,")?;
            }
        }
        w.flush()
    };
    write(&mut w).with_context(|| format!("cannot write {}", path.display()))
}

/// Write an action sequence in the format `pireward simulate --actions` reads: one number per
/// line, no header, shortest round-trip form.
pub fn write_actions(path: &Path, actions: &[f64]) -> Result<()> {
    let mut w = create(path)?;
    let write = |w: &mut BufWriter<File>| -> std::io::Result<()> {
        for u in actions {
            writeln!(w, "{u:?}")?;
        }
        w.flush()
    };
    write(&mut w).with_context(|| format!("cannot write {}", path.display()))
}

/// Write a JSON value, pretty-printed, with a trailing newline.
pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("a JSON value always serialises");
    std::fs::write(path, text + "\n").with_context(|| format!("cannot write {}", path.display()))
}
