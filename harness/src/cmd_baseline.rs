//! The commands that score one fixed trajectory: `optimal` (the optimal-control baseline of
//! docs/spec.md §6) and `simulate` (replay an action sequence from a file).

use std::path::Path;
use std::time::Instant;

use anyhow::{anyhow, Context, Result};
use pireward::{optimal, rollout_actions, Config, Env, Metrics, Reward, RewardKind, Trajectory};
use serde_json::{json, Map, Value};

use crate::cli::{OptimalArgs, SimulateArgs};
use crate::config::{self, Source};
use crate::output;

/// One result line: names and values in print order.
struct Row(Vec<(&'static str, Value)>);

impl Row {
    fn new(env: &Env, kind: RewardKind, m: &Metrics) -> Row {
        let mut row = vec![("env", json!(env.kind().name())), ("reward", json!(kind.name()))];
        row.extend(Metrics::NAMES.iter().zip(m.values()).map(|(n, x)| (*n, json!(x))));
        Row(row)
    }

    fn to_json(&self) -> Value {
        Value::Object(self.0.iter().map(|(k, v)| (k.to_string(), v.clone())).collect::<Map<_, _>>())
    }

    /// A header line and one aligned row.
    fn to_table(&self) -> String {
        let cells: Vec<String> = self
            .0
            .iter()
            .map(|(_, v)| match v {
                Value::Number(n) if n.is_f64() => {
                    let x = n.as_f64().unwrap_or(f64::NAN);
                    if x != 0.0 && (x.abs() < 1e-3 || x.abs() >= 1e5) {
                        format!("{x:.3e}")
                    } else {
                        format!("{x:.6}")
                    }
                }
                Value::String(s) => s.clone(),
                other => other.to_string(),
            })
            .collect();
        let widths: Vec<usize> = self.0.iter().zip(&cells).map(|((k, _), c)| k.len().max(c.len())).collect();
        let line = |items: Vec<&str>| {
            items.iter().zip(&widths).map(|(s, w)| format!("{s:>w$}")).collect::<Vec<_>>().join("  ")
        };
        format!(
            "{}\n{}",
            line(self.0.iter().map(|(k, _)| *k).collect()),
            line(cells.iter().map(String::as_str).collect())
        )
    }

    fn print(&self, as_json: bool) {
        if as_json {
            println!("{}", self.to_json());
        } else {
            println!("{}", self.to_table());
        }
    }
}

fn create_out_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create output directory {}", dir.display()))
}

fn write_outputs(dir: &Path, cfg: &Config, env: &Env, traj: &Trajectory, row: &Row) -> Result<()> {
    create_out_dir(dir)?;
    let cfg_path = dir.join("config.toml");
    std::fs::write(&cfg_path, config::to_text(cfg)).with_context(|| format!("cannot write {}", cfg_path.display()))?;
    output::write_trajectory_csv(&dir.join("trajectory.csv"), env, traj)?;
    output::write_json(&dir.join("metrics.json"), &row.to_json())
}

/// `pireward optimal`: solve the baseline and print its metrics.
pub fn optimal(args: OptimalArgs) -> Result<()> {
    let cfg = load(args.env.into(), args.config.as_deref())?;
    let kind: RewardKind = args.reward.into();
    let env = Env::from_config(&cfg)?;
    let start = Instant::now();
    let sol = optimal::solve(&cfg, kind)
        .with_context(|| format!("optimal baseline for {} {}", env.kind().name(), kind.name()))?;
    let seconds = start.elapsed().as_secs_f64();
    let mut row = Row::new(&env, kind, &sol.metrics);
    row.0.extend([
        ("iterations", json!(sol.iterations)),
        ("ipm_iterations", json!(sol.ipm_iterations)),
        ("converged", json!(sol.converged)),
        ("solve_seconds", json!(seconds)),
    ]);
    if let Some(dir) = &args.out {
        write_outputs(dir, &cfg, &env, &sol.trajectory, &row)?;
        output::write_actions(&dir.join("actions.csv"), &sol.actions)?;
    }
    row.print(args.json);
    Ok(())
}

/// The configuration of `optimal` and `simulate`: `--config FILE` or the built-in default.
fn load(env: pireward::EnvKind, file: Option<&Path>) -> Result<Config> {
    crate::cli::resolve(env, &Source::file_or_default(env, file), &[], crate::cli::Budget::default())
}

/// Read an action file: one finite number per line; blank lines are allowed only at the end.
/// Errors name the file and the line (1-based). Read line by line rather than with the `csv`
/// crate: the format is not CSV (one field, no quoting), and the csv reader skips blank lines
/// without a trustworthy line number for the record after them, which the message must name.
pub fn read_actions(path: &Path) -> Result<Vec<f64>> {
    let p = path.display();
    let bytes = std::fs::read(path).with_context(|| format!("cannot read actions file {p}"))?;
    let lines: Vec<&[u8]> = bytes.split(|b| *b == b'\n').map(|l| l.strip_suffix(b"\r").unwrap_or(l)).collect();
    let used = lines.iter().rposition(|l| !l.trim_ascii().is_empty()).map_or(0, |i| i + 1);
    let mut actions = Vec::with_capacity(used);
    for (i, raw) in lines[..used].iter().enumerate() {
        let line = i + 1;
        let Ok(item) = std::str::from_utf8(raw.trim_ascii()) else {
            return Err(anyhow!("{p}: line {line}: not valid UTF-8 text"));
        };
        if item.is_empty() {
            return Err(anyhow!("{p}: line {line}: blank line (one action per line; blank lines only at the end)"));
        }
        let shown: String = item.chars().take(40).collect();
        let u: f64 = item.parse().map_err(|_| anyhow!("{p}: line {line}: `{shown}` is not a number"))?;
        if !u.is_finite() {
            return Err(anyhow!("{p}: line {line}: `{shown}` is not a finite number"));
        }
        actions.push(u);
    }
    Ok(actions)
}

/// `pireward simulate`: replay an action file and print its metrics.
pub fn simulate(args: SimulateArgs) -> Result<()> {
    let cfg = load(args.env.into(), args.config.as_deref())?;
    let kind: RewardKind = args.reward.into();
    let env = Env::from_config(&cfg)?;
    let actions = read_actions(&args.actions)?;
    let mut reward = Reward::new(kind, &cfg);
    let traj = rollout_actions(&env, &mut reward, &actions).map_err(|e| anyhow!("{}: {e}", args.actions.display()))?;
    let row = Row::new(&env, kind, &traj.metrics(&env));
    if let Some(dir) = &args.out {
        write_outputs(dir, &cfg, &env, &traj, &row)?;
    }
    row.print(args.json);
    Ok(())
}

#[cfg(test)]
mod tests {
    use pireward::EnvKind;
    use proptest::prelude::*;

    use super::*;

    /// One line of an actions file: a valid action most of the time, else junk of every kind.
    fn line() -> impl Strategy<Value = String> {
        prop_oneof![
            6 => (-3.0f64..=2.0).prop_map(|u| format!("{u:?}")),
            1 => Just(String::new()),
            1 => Just("  \t ".to_string()),
            1 => prop::sample::select(vec!["NaN", "inf", "-inf", "1e999", "-1e999", "1,2", "\"1\"", "0x10", "1.0.0", "+", "e5", "١", "\u{feff}1"])
                .prop_map(String::from),
            1 => any::<f64>().prop_map(|u| format!("{u:e}")),
            1 => ".{0,20}",
            1 => prop::collection::vec(any::<u8>(), 0..12).prop_map(|b| String::from_utf8_lossy(&b).into_owned()),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        /// A file of random lines either replays (exactly T valid actions) or is refused with a
        /// message naming the file and a line; never a panic.
        #[test]
        fn random_action_files_replay_or_are_refused_by_name(
            lines in prop::collection::vec(line(), 590..610),
            raw_tail in prop::collection::vec(any::<u8>(), 0..4),
            crlf in any::<bool>(),
        ) {
            let dir = std::env::temp_dir().join(format!("pireward-actions-prop-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join("actions.csv");
            let mut bytes = lines.join(if crlf { "\r\n" } else { "\n" }).into_bytes();
            bytes.extend_from_slice(&raw_tail);
            std::fs::write(&path, &bytes).unwrap();
            let cfg = config::load(EnvKind::Acc, &Source::Default(EnvKind::Acc), &[]).unwrap();
            let env = Env::from_config(&cfg).unwrap();
            let result = read_actions(&path).and_then(|a| {
                let mut reward = Reward::new(RewardKind::Qua, &cfg);
                rollout_actions(&env, &mut reward, &a).map_err(|e| anyhow!("{}: {e}", path.display()))
            });
            match result {
                Ok(traj) => prop_assert_eq!(traj.actions.len(), env.horizon),
                Err(e) => {
                    let msg = format!("{e:#}");
                    prop_assert!(msg.contains(&path.display().to_string()) && msg.contains("line "), "{}", msg);
                }
            }
        }

        /// T valid actions with any line ends, spaces and trailing blank lines replay exactly.
        #[test]
        fn valid_files_replay_exactly(
            actions in prop::collection::vec(-3.0f64..=2.0, 600),
            pad in prop::sample::select(vec!["", " ", "\t"]),
            crlf in any::<bool>(),
            trailing in 0usize..4,
        ) {
            let dir = std::env::temp_dir().join(format!("pireward-actions-ok-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join("actions.csv");
            let end = if crlf { "\r\n" } else { "\n" };
            let mut text: String = actions.iter().map(|u| format!("{pad}{u:?}{pad}{end}")).collect();
            text.push_str(&end.repeat(trailing));
            std::fs::write(&path, text).unwrap();
            prop_assert_eq!(read_actions(&path).unwrap(), actions);
        }
    }
}
