//! The run directory: the resolved run (`RunSpec`: config, reward, seed, directory, and its
//! config hash computed once), the files a run leaves there (`config.toml`, `summary.json`,
//! `curve.csv`, `checkpoint.bin`) with their readers and writers, and the stop flag that SIGINT
//! and SIGTERM raise so a run can finish its round and checkpoint.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

use anyhow::{anyhow, bail, Context, Result};
use pireward::train::{hex, CurvePoint, Trainer};
use pireward::{Config, Metrics, RewardKind};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::checkpoint;

/// Everything that defines one run, with its config hash. Built once by [`RunSpec::new`]; the
/// fields are read through accessors so the hash cannot go stale.
#[derive(Clone, Debug)]
pub struct RunSpec {
    cfg: Config,
    kind: RewardKind,
    seed: u64,
    dir: PathBuf,
    hash: [u8; 32],
}

impl RunSpec {
    pub fn new(cfg: Config, kind: RewardKind, seed: u64, dir: PathBuf) -> RunSpec {
        let hash = config_hash(&cfg, kind, seed);
        RunSpec { cfg, kind, seed, dir, hash }
    }

    pub fn cfg(&self) -> &Config {
        &self.cfg
    }

    pub fn kind(&self) -> RewardKind {
        self.kind
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The run directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// SHA-256 over what a run is a function of (see [`config_hash`]).
    pub fn config_hash(&self) -> [u8; 32] {
        self.hash
    }

    pub fn config_hash_hex(&self) -> String {
        hex(&self.hash)
    }

    pub fn checkpoint_path(&self) -> PathBuf {
        checkpoint_path(&self.dir)
    }

    /// Load the directory's checkpoint; its header must carry this run's hash (whose
    /// `ddpg.precision` is `F`).
    pub fn load_checkpoint<F: pireward::nn::Float>(&self) -> Result<Trainer<F>> {
        let path = self.checkpoint_path();
        let bytes = fs::read(&path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
        checkpoint::decode(&bytes, &self.hash, &path)
    }

    /// Write `trainer` as the directory's checkpoint (atomically).
    pub fn save_checkpoint<F: pireward::nn::Float>(&self, trainer: &Trainer<F>) -> Result<()> {
        checkpoint::write_atomic(&self.checkpoint_path(), &checkpoint::encode(trainer, &self.hash)?)
    }
}

/// SHA-256 over the canonical config text, the reward variant and the seed. The step budget
/// (`train.env_steps`) is left out (so `--resume --env-steps N` may extend a run) unless a
/// learning-rate or noise schedule or the PI-weight curriculum is on: they are laid over the
/// budget, so a run with another budget is another run. The `[iasa]` section enters only the
/// hash of an IASA run (docs/spec.md §12): the other methods never read it, and their hashes
/// stay what they were before it existed; IASA's penalty fade is laid over the budget too.
/// Likewise the `[pi]` section (the PI-weight curriculum, docs/spec.md §8.1 a) enters only the
/// hashes of pi1 and pi2, the only variants with an ω4 to ramp: a qua, abs or IASA run is the
/// same run, bit for bit, whatever `[pi]` holds, so a recipe that turns the ramp on keeps their
/// finished runs.
pub fn config_hash(cfg: &Config, kind: RewardKind, seed: u64) -> [u8; 32] {
    let mut c = cfg.clone();
    if !kind.is_iasa() {
        c.iasa = Default::default();
    }
    if !kind.has_integral() {
        c.pi = Default::default();
    }
    let follows_budget = c.schedules_follow_budget() || (kind.is_iasa() && c.iasa.follows_budget());
    if !follows_budget {
        c.train.env_steps = 0;
    }
    let mut h = Sha256::new();
    h.update(crate::config::to_text(&c).as_bytes());
    h.update(kind.name().as_bytes());
    h.update(seed.to_le_bytes());
    h.finalize().into()
}

pub fn checkpoint_path(dir: &Path) -> PathBuf {
    dir.join("checkpoint.bin")
}

pub fn summary_path(dir: &Path) -> PathBuf {
    dir.join("summary.json")
}

/// `summary.json`: the run's counters, the final policy's metrics (flattened, so the file keeps
/// the field names `steady_state_error`, … at the top level), the best policy and the digests.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Summary {
    pub env: String,
    pub reward: String,
    pub learner: String,
    pub seed: u64,
    /// Training episodes finished (counted, not budgeted).
    pub episodes: u64,
    /// The step budget asked for (`train.env_steps`) and the steps taken: whole rounds, so
    /// `env_steps` may exceed the budget by less than one round.
    pub env_steps_budget: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub rounds: u64,
    /// Metrics of the final policy's deterministic evaluation.
    #[serde(flatten)]
    pub metrics: Metrics,
    /// The best evaluated policy (by base episodic reward), if any evaluation ran.
    pub best_episode: Option<u64>,
    pub best: Option<Metrics>,
    /// The actor's exponential average (`train.actor_average_rate` > 0), evaluated at the end;
    /// absent when the average is off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub average: Option<Metrics>,
    pub params_digest: String,
    pub curve_digest: String,
    pub config_hash: String,
    /// Wall time of this invocation (the only non-deterministic fields, with the next).
    pub wall_seconds: f64,
    pub updates_per_second: f64,
}

pub fn read_summary(dir: &Path) -> Result<Summary> {
    let p = summary_path(dir);
    let text = fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not a pireward summary", p.display()))
}

pub fn write_summary(dir: &Path, s: &Summary) -> Result<()> {
    let json = serde_json::to_string_pretty(s).expect("a summary serialises");
    // Atomic: a scheduler polling run directories (on a shared filesystem, from another
    // machine) must never read half a summary.
    checkpoint::write_atomic(&summary_path(dir), (json + "\n").as_bytes())
}

/// The header of `curve.csv`: `episode,env_steps`, then the metric names.
fn curve_header() -> Vec<&'static str> {
    [&["episode", "env_steps"][..], &Metrics::NAMES].concat()
}

/// Write `curve.csv`: one row per evaluation, numbers in shortest round-trip form.
pub fn write_curve_csv(path: &Path, curve: &[CurvePoint]) -> Result<()> {
    let write = || -> Result<()> {
        let mut w = csv::Writer::from_path(path)?;
        w.write_record(curve_header())?;
        for p in curve {
            w.serialize((p.episode, p.env_steps, p.metrics.values()))?;
        }
        w.flush()?;
        Ok(())
    };
    write().with_context(|| format!("cannot write {}", path.display()))
}

/// Read `curve.csv` back into the points it was written from (bit for bit). A file written
/// before the later metrics existed (its header ends after the first [`Metrics::DIGESTED`]) reads
/// with those metrics NaN.
pub fn read_curve_csv(path: &Path) -> Result<Vec<CurvePoint>> {
    let mut r = csv::Reader::from_path(path).with_context(|| format!("cannot read {}", path.display()))?;
    let header = r.headers().with_context(|| format!("cannot read {}", path.display()))?.clone();
    let full = curve_header();
    let old = &full[..2 + Metrics::DIGESTED];
    let n = if header.iter().eq(full.iter().copied()) {
        Metrics::COUNT
    } else if header.iter().eq(old.iter().copied()) {
        Metrics::DIGESTED
    } else {
        bail!(
            "{}: unexpected header `{}` (expected `{}`)",
            path.display(),
            header.iter().collect::<Vec<_>>().join(","),
            full.join(",")
        );
    };
    let mut curve = Vec::new();
    for record in r.records() {
        let record = record.with_context(|| format!("cannot read {}", path.display()))?;
        let line = record.position().map_or(0, |p| p.line());
        let bad = |what: &str| anyhow!("{}: line {line}: {what}", path.display());
        if record.len() != 2 + n {
            return Err(bad(&format!("{} fields, the header has {}", record.len(), 2 + n)));
        }
        let int = |i: usize| record[i].parse::<u64>().map_err(|_| bad(&format!("`{}` is not a count", &record[i])));
        let mut v = [f64::NAN; Metrics::COUNT];
        for (slot, cell) in v.iter_mut().zip(record.iter().skip(2)) {
            *slot = cell.parse().map_err(|_| bad(&format!("`{cell}` is not a number")))?;
        }
        curve.push(CurvePoint { episode: int(0)?, env_steps: int(1)?, metrics: Metrics::from_values(v) });
    }
    Ok(curve)
}

// ---------------------------------------------------------------------------------------------
// Stopping: SIGINT and SIGTERM

/// The signal that asked this process to stop (0: none yet).
fn stop_flag() -> &'static Arc<AtomicUsize> {
    static FLAG: OnceLock<Arc<AtomicUsize>> = OnceLock::new();
    FLAG.get_or_init(|| Arc::new(AtomicUsize::new(0)))
}

/// Route SIGINT and SIGTERM to the stop flag: a training run finishes its round, writes a
/// checkpoint and exits 130 (INT) or 143 (TERM); a scheduler forwards the signal to its children.
pub fn install_stop_handlers() -> Result<()> {
    // Once per process: `verify` runs the scheduler once per case.
    static INSTALLED: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    INSTALLED
        .get_or_init(|| {
            for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
                signal_hook::flag::register_usize(sig, Arc::clone(stop_flag()), sig as usize)
                    .map_err(|e| format!("cannot install the handler of signal {sig}: {e}"))?;
            }
            Ok(())
        })
        .clone()
        .map_err(|e| anyhow!(e))
}

/// The signal that asked to stop, if one has.
pub fn stop_requested() -> Option<i32> {
    match stop_flag().load(Ordering::SeqCst) {
        0 => None,
        s => Some(s as i32),
    }
}

/// The exit code of a process stopped by `signal`: 128 + its number (130 INT, 143 TERM).
pub fn exit_code_for(signal: i32) -> u8 {
    (128 + signal).clamp(0, 255) as u8
}

/// The error a run returns when a signal stopped it; `main` exits with [`exit_code_for`].
#[derive(Debug, thiserror::Error)]
#[error(
    "interrupted after round {round} ({env_steps} environment steps, {episodes} episodes) by {}; checkpoint written to {checkpoint}; continue with --resume",
    signal_name(*.signal)
)]
pub struct Interrupted {
    pub signal: i32,
    pub round: u64,
    pub env_steps: u64,
    pub episodes: u64,
    pub checkpoint: String,
}

pub fn signal_name(signal: i32) -> &'static str {
    match signal {
        signal_hook::consts::SIGINT => "SIGINT",
        signal_hook::consts::SIGTERM => "SIGTERM",
        _ => "a signal",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The `[iasa]` section (docs/spec.md §12) is outside the hash of every other method, so
    /// their hashes are those of a configuration without it; it is inside IASA's, with the budget
    /// (the penalty fade is laid over it).
    #[test]
    fn the_iasa_section_enters_only_the_hash_of_an_iasa_run() {
        use pireward::EnvKind;
        for env in [EnvKind::Acc, EnvKind::Lane] {
            let cfg = crate::config::load(env, &crate::config::Source::Default(env), &[]).unwrap();
            assert!(!crate::config::to_text(&cfg).contains("[iasa]"), "left out of the text at its defaults");
            // The hash as it was computed before the section existed: the text, variant, seed.
            let without = |c: &Config, kind: RewardKind| -> [u8; 32] {
                let mut h = Sha256::new();
                h.update(crate::config::to_text(c).as_bytes());
                h.update(kind.name().as_bytes());
                h.update(3u64.to_le_bytes());
                h.finalize().into()
            };
            let mut other = cfg.clone();
            other.iasa.penalty_i_weight = 0.25;
            other.iasa.past_errors = 18;
            for kind in RewardKind::ALL {
                assert!(cfg.schedules_follow_budget(), "the recipe's schedules keep the budget in the hash");
                // (qua and abs hash `[pi]` at its defaults: the next test.)
                let mut c = cfg.clone();
                if !kind.has_integral() {
                    c.pi = Default::default();
                }
                assert_eq!(config_hash(&cfg, kind, 3), without(&c, kind), "{kind:?}");
                assert_eq!(config_hash(&other, kind, 3), config_hash(&cfg, kind, 3), "{kind:?}");
            }
            assert_ne!(config_hash(&other, RewardKind::Iasa, 3), config_hash(&cfg, RewardKind::Iasa, 3));
            // The fade keeps the budget in IASA's hash even without any other schedule.
            let mut flat = cfg.clone();
            flat.ddpg.lr_final_fraction = 1.0;
            flat.ddpg.noise_final_fraction = 1.0;
            let mut longer = flat.clone();
            longer.train.env_steps += 1000;
            assert_eq!(config_hash(&flat, RewardKind::Qua, 0), config_hash(&longer, RewardKind::Qua, 0));
            assert_ne!(config_hash(&flat, RewardKind::Iasa, 0), config_hash(&longer, RewardKind::Iasa, 0));
        }
    }

    /// The `[pi]` section enters only pi1's and pi2's hashes: a qua, abs or IASA run is the same
    /// run whatever the PI-weight ramp says, so turning the ramp on keeps their finished runs.
    #[test]
    fn the_pi_ramp_enters_only_the_hashes_of_pi1_and_pi2() {
        use pireward::EnvKind;
        for env in [EnvKind::Acc, EnvKind::Lane] {
            let cfg = crate::config::load(env, &crate::config::Source::Default(env), &[]).unwrap();
            let mut off = cfg.clone();
            off.pi.omega4_ramp_fraction = 0.0;
            let mut on = cfg.clone();
            on.pi.omega4_ramp_fraction = 0.5;
            for kind in [RewardKind::Qua, RewardKind::Abs, RewardKind::Iasa] {
                assert_eq!(config_hash(&on, kind, 1), config_hash(&off, kind, 1), "{kind:?}");
            }
            for kind in RewardKind::INTEGRAL {
                assert_ne!(config_hash(&on, kind, 1), config_hash(&off, kind, 1), "{kind:?}");
            }
        }
    }

    #[test]
    fn curve_csv_round_trips_bit_for_bit() {
        let dir = std::env::temp_dir().join(format!("pireward-curve-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("curve.csv");
        let m =
            |x: f64| Metrics::from_values([x, -x, 1.0 / 3.0 * x, 1e-300 * x, f64::MAX / x, 0.1 + x, 2.0 * x, 5e-7 * x]);
        let curve: Vec<CurvePoint> =
            (1..5).map(|i| CurvePoint { episode: i, env_steps: 100 * i, metrics: m(i as f64 * 0.7) }).collect();
        write_curve_csv(&path, &curve).unwrap();
        let text = fs::read_to_string(&path).unwrap();
        assert!(text.starts_with("episode,env_steps,steady_state_error,steady_state_error_tail,"), "{text}");
        let back = read_curve_csv(&path).unwrap();
        assert_eq!(pireward::train::curve_digest(&back), pireward::train::curve_digest(&curve));
        let bits = |c: &[CurvePoint]| c.iter().flat_map(|p| p.metrics.values().map(f64::to_bits)).collect::<Vec<_>>();
        assert_eq!(bits(&back), bits(&curve), "every metric, digested or not");

        // A file from before the later metrics: the first six columns, read with NaN for the rest.
        let old: String = text
            .lines()
            .map(|l| l.split(',').take(2 + Metrics::DIGESTED).collect::<Vec<_>>().join(",") + "\n")
            .collect();
        fs::write(&path, old).unwrap();
        let back = read_curve_csv(&path).unwrap();
        assert_eq!(pireward::train::curve_digest(&back), pireward::train::curve_digest(&curve));
        assert!(back.iter().all(|p| p.metrics.rate_total_variation.is_nan()));
        fs::write(&path, text.replace("rate_rms,", "rate_rms_x,")).unwrap();
        assert!(format!("{:#}", read_curve_csv(&path).unwrap_err()).contains("unexpected header"));
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn summary_keeps_its_field_names() {
        let s = Summary {
            env: "acc".into(),
            reward: "qua".into(),
            learner: "ddpg".into(),
            seed: 1,
            episodes: 2,
            env_steps_budget: 3,
            env_steps: 3,
            updates: 4,
            rounds: 5,
            metrics: Metrics::from_values([0.1, 0.2, -0.3, -0.4, 0.5, 0.6, 0.7, 0.8]),
            best_episode: None,
            best: None,
            average: None,
            params_digest: "p".into(),
            curve_digest: "c".into(),
            config_hash: "h".into(),
            wall_seconds: 1.5,
            updates_per_second: 2.5,
        };
        let v: serde_json::Value = serde_json::to_value(&s).unwrap();
        for (name, x) in Metrics::NAMES.iter().zip(s.metrics.values()) {
            assert_eq!(v[name].as_f64(), Some(x), "{name} at the top level");
        }
        for key in ["episodes", "env_steps_budget", "env_steps"] {
            assert!(v[key].is_u64(), "{key} is a count in summary.json");
        }
        assert_eq!(serde_json::from_value::<Summary>(v.clone()).unwrap(), s);

        // A summary from before the later metrics reads, with them NaN.
        let mut old = v;
        for name in &Metrics::NAMES[Metrics::DIGESTED..] {
            old.as_object_mut().unwrap().remove(*name);
        }
        let back: Summary = serde_json::from_value(old).unwrap();
        assert_eq!(back.metrics.digested_values(), s.metrics.digested_values());
        assert!(back.metrics.rate_peak_after_transient.is_nan() && back.metrics.rate_total_variation.is_nan());
    }
}
