//! Multi-process training: one learner (the invoking `pireward train` process) and `N` worker
//! processes (`pireward train-worker`, hidden), each stepping a fixed, contiguous share of the `M`
//! environment instances, over the shared-memory transport of [`crate::shm`].
//!
//! [`ShmStepper`] implements the core's [`Stepper`] seam, so `Trainer::run_round` cannot tell it
//! from the in-process [`LocalStepper`](pireward::train::LocalStepper): same commands, same transitions in environment order,
//! same snapshots, bit for bit (docs/spec.md §9). Every worker builds a `LocalStepper` for its share from
//! snapshots the learner sends it, and steps it with the actor the learner publishes each round.
//!
//! # Shares
//! Worker `w` of `N` steps environments `w·M/N .. (w+1)·M/N` (integer division: contiguous, sizes
//! differ by at most one, every worker has at least one environment because `N ≤ M`).
//!
//! # Wire (module [`wire`])
//! One params sample per round, learner → workers (`crate::shm`): in its header the transport's
//! fields (run id hash, round `k`, version `k` — the parameter version equals the number of
//! rounds completed —, config hash) and the round's [`WireCommand`] (warm-up flag, noise σ); as
//! payload the `P` actor parameters of version `k` and nothing else (as f64 whatever the
//! learner's precision: an f32 parameter widened to f64 and narrowed back is exact, so a worker
//! steps with the learner's actor bit for bit). With the first round this
//! stepper runs, the snapshots of all `M` environments (a fresh run's initial states or a
//! checkpoint's after `--resume`) go out as state records just before the params sample; each
//! worker takes its share. Later rounds carry no state.
//!
//! One batch per worker and round, worker → learner: header [`crate::shm::BatchHeader`] (worker
//! id, round, environment range `a..b`); payload `[Record]`: for each environment of the range
//! in order, its `steps_per_round` transitions and then its snapshot after them. A [`Record`] is
//! a `#[repr(C)]` tagged record of 64-bit words that mirrors [`Transition`](pireward::train::Transition) or [`EnvSnapshot`](pireward::train::EnvSnapshot)
//! field by field. The learner checks every header, range, count, kind, flag and `env_index`
//! before it hands the round to the trainer.
//!
//! # Faults
//! A worker that dies is noticed within about 50 ms (`Node::list` reports it `Dead`), one that
//! hangs after the round timeout: `max(1.5 s, 8 × the typical round time)` (an exponentially
//! weighted mean, so one scheduling hiccup does not stretch it, a slow configuration does), or
//! `PIREWARD_MP_TIMEOUT_MS`. Either way `step_round` fails naming the worker and the round, the
//! trainer's state is that of the last completed round, and `train_cmd::run` writes it as the
//! checkpoint. Workers notice a dead learner within about 50 ms and exit on their own. At start
//! the learner removes the stale resources of crashed nodes of earlier runs.
//!
//! # Handshake
//! Every worker reads the run directory's `config.toml` (written by the learner) and announces
//! [`handshake_hash`] of (config, reward, seed) and its binary version; the learner refuses the
//! run unless all agree with its own.
//!
//! # Test hooks
//! `PIREWARD_MP_TEST_ARGS="I:ARGS;J:ARGS"` appends whitespace-separated `ARGS` to worker `I`'s
//! command line, for the hidden fault flags of `train-worker` (`--fault-kill-at-round R`,
//! `--fault-hang-at-round R`, `--fake-version V`, `--fake-config-hash H`; see [`worker`]).

mod wire;
mod worker;

pub use worker::{run_worker, TrainWorkerArgs};

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use pireward::nn::{Float, Mlp};
use pireward::reward::RewardKind;
use pireward::train::{RoundCommand, RoundOutput, Stepper, Trainer};
use pireward::{Config, Env};

use crate::shm::{self, Capacity, LearnerLink};
use wire::{Record, WireCommand};

/// Shortest round timeout; a worker that sends nothing for this long counts as hung.
const MIN_ROUND_TIMEOUT: Duration = Duration::from_millis(1500);
/// Start-up: process launch plus handshake. A dead worker is reported at once (liveness); this
/// bounds only a live one that has not announced itself. 20 s was too short on a loaded node:
/// with five Slurm tasks of one test, other tests and a 2-job reproduction on 2 vCPUs, a worker
/// announced itself after the learner had given up (session 11).
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(60);

/// Worker `w`'s environments out of `m` shared by `n` workers.
pub fn share(m: usize, n: usize, w: usize) -> (usize, usize) {
    (w * m / n, (w + 1) * m / n)
}

/// The config hash of the handshake: FNV-1a over the canonical config text (all of it: learner
/// and workers read the same file), the reward variant and the seed.
pub fn handshake_hash(cfg: &Config, kind: RewardKind, seed: u64) -> u64 {
    let mut bytes = crate::config::to_text(cfg).into_bytes();
    bytes.push(0);
    bytes.extend_from_slice(kind.name().as_bytes());
    bytes.extend_from_slice(&seed.to_le_bytes());
    shm::fnv1a64(&bytes)
}

/// Refuses a worker count the configuration cannot use (call before creating the run directory).
pub fn check_worker_count(workers: usize, cfg: &Config) -> Result<()> {
    if workers > cfg.train.n_envs {
        bail!(
            "--workers {workers} exceeds the {} environment instance(s) (--envs / train.n_envs): every worker \
             steps at least one environment, so use --workers <= {}",
            cfg.train.n_envs,
            cfg.train.n_envs
        );
    }
    Ok(())
}

/// The stepper of a run at the trainer's state: in-process for `workers == 0`, else `workers`
/// processes (see [`ShmStepper::spawn`]).
pub fn stepper<F: Float>(
    workers: usize,
    cfg: &Config,
    run_dir: &Path,
    env: &Env,
    trainer: &Trainer<F>,
) -> Result<Box<dyn Stepper<F>>> {
    if workers == 0 {
        Ok(Box::new(trainer.local_stepper(cfg, env)))
    } else {
        Ok(Box::new(ShmStepper::spawn(cfg, run_dir, env, trainer, workers)?))
    }
}

/// The actor's layer widths for the run's method: IASA's observation and two outputs
/// (docs/spec.md §12), else the environment's observation and one.
fn actor_sizes(cfg: &Config, env: &Env, kind: RewardKind) -> Vec<usize> {
    let obs_dim = pireward::train::policy_obs_dim(cfg, env, kind);
    [&[obs_dim][..], &cfg.ddpg.hidden, &[pireward::train::action_dim(kind)]].concat()
}

/// Is process `pid` still running (or a zombie nobody reaped)?
fn pid_alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks for existence and permission.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// A run id unique per invocation: `r<learner pid>-<seed>-<time>-<counter>` in hex, ≤ 40 bytes.
fn new_run_id(seed: u64) -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    let c = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!("r{:x}-{:x}-{:x}-{c:x}", std::process::id(), seed & 0xffff_ffff, nanos & 0xffff_ffff_ffff)
}

/// The learner pid a run id of [`new_run_id`]'s form names, if it has that form.
fn run_id_pid(id: &str) -> Option<u32> {
    let rest = id.strip_prefix('r')?;
    let (pid, _) = rest.split_once('-')?;
    u32::from_str_radix(pid, 16).ok()
}

/// Extra worker arguments from `PIREWARD_MP_TEST_ARGS` (see the module docs).
fn test_args(worker: usize) -> Vec<String> {
    let Ok(v) = std::env::var("PIREWARD_MP_TEST_ARGS") else { return Vec::new() };
    v.split(';')
        .filter_map(|part| part.split_once(':'))
        .filter(|(w, _)| w.trim().parse::<usize>().ok() == Some(worker))
        .flat_map(|(_, args)| args.split_whitespace().map(str::to_owned).collect::<Vec<_>>())
        .collect()
}

/// The learner's side: spawns the workers and runs each round over shared memory.
pub struct ShmStepper {
    link: Option<LearnerLink<WireCommand, Record>>,
    children: Vec<Child>,
    ranges: Vec<(usize, usize)>,
    steps_per_round: usize,
    run_id: String,
    /// Snapshots of all environments, sent with the first round.
    initial: Option<Vec<Record>>,
    /// Exponentially weighted mean round time (weight 1/10 per round), for the hang timeout.
    typical: Duration,
    /// Rounds stepped and their summed duration (publish to last batch), for
    /// `PIREWARD_MP_STATS=1`.
    rounds: u64,
    round_time: Duration,
    failed: bool,
    /// The actor's parameters as the wire carries them (f64), reused from round to round.
    wire_params: Vec<f64>,
}

impl ShmStepper {
    /// Starts `n_workers` worker processes for the run of `trainer` (its reward variant and
    /// seed) at its current state and waits for their handshake. `run_dir/config.toml` must
    /// already hold `cfg`: the workers read it.
    pub fn spawn<F: Float>(
        cfg: &Config,
        run_dir: &Path,
        env: &Env,
        trainer: &Trainer<F>,
        n_workers: usize,
    ) -> Result<ShmStepper> {
        let (kind, seed) = (trainer.kind, trainer.seed);
        check_worker_count(n_workers, cfg)?;
        if n_workers == 0 {
            bail!("ShmStepper needs at least one worker");
        }
        let my_pid = std::process::id();
        // Crashed nodes of earlier runs never block this one (ours has a fresh id anyway).
        let _ = shm::cleanup_stale_runs(|id| run_id_pid(id).is_some_and(|p| p != my_pid && !pid_alive(p)));
        let m = cfg.train.n_envs;
        let spr = cfg.train.steps_per_round;
        let ranges: Vec<(usize, usize)> = (0..n_workers).map(|w| share(m, n_workers, w)).collect();
        let p = trainer.learner.actor.params.len();
        if p != Mlp::param_count(&actor_sizes(cfg, env, kind)) {
            bail!(
                "the actor has {p} parameters, the configuration implies {}",
                Mlp::param_count(&actor_sizes(cfg, env, kind))
            );
        }
        let max_share = ranges.iter().map(|(a, b)| b - a).max().unwrap_or(0);
        let run_id = new_run_id(seed);
        if let Some((i, s)) = trainer.env_snapshots.iter().enumerate().find(|(i, s)| s.env_index != *i) {
            bail!("environment snapshot {i} has index {}", s.env_index);
        }
        let initial: Vec<Record> = trainer.env_snapshots.iter().map(Record::snapshot).collect();
        let mut me = ShmStepper {
            link: None,
            children: Vec::new(),
            ranges,
            steps_per_round: spr,
            run_id,
            initial: Some(initial),
            typical: Duration::ZERO,
            rounds: 0,
            round_time: Duration::ZERO,
            failed: false,
            wire_params: Vec::with_capacity(p),
        };
        let exe = std::env::current_exe().context("cannot find the pireward executable for the workers")?;
        let config_file = run_dir.join("config.toml");
        for (w, &(a, b)) in me.ranges.iter().enumerate() {
            let mut cmd = Command::new(&exe);
            cmd.arg("train-worker")
                .args(["--run-id", &me.run_id, "--worker", &w.to_string()])
                .arg("--config-file")
                .arg(&config_file)
                .args(["--reward", kind.name(), "--seed", &seed.to_string()])
                .args(["--env-range", &format!("{a}..{b}")])
                .args(test_args(w))
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::inherit());
            // Own process group: a Ctrl-C at the terminal reaches the learner only, which finishes
            // its round, checkpoints and then shuts the workers down.
            std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
            let child = cmd.spawn().with_context(|| format!("cannot start worker {w} ({})", exe.display()))?;
            eprintln!("pireward: worker {w} (pid {}) steps environments {a}..{b} of run {}", child.id(), me.run_id);
            me.children.push(child);
        }
        // The workers start while the learner creates the services (they retry opening them).
        let cap = Capacity { params: p, batch: max_share * (spr + 1), state: m };
        let created = LearnerLink::create(&me.run_id, n_workers, cap, handshake_hash(cfg, kind, seed));
        let hs = match created {
            Ok(link) => me.link.insert(link).wait_for_workers(HANDSHAKE_TIMEOUT),
            Err(e) => Err(e),
        };
        if let Err(e) = hs {
            // Dropping `me` stops the workers without the long grace period.
            me.failed = true;
            let mut exited = Vec::new();
            for (w, c) in me.children.iter_mut().enumerate() {
                if let Ok(Some(st)) = c.try_wait() {
                    exited.push(format!("worker {w} exited with {st}"));
                }
            }
            if exited.is_empty() {
                return Err(e);
            }
            return Err(e.context(exited.join("; ")));
        }
        Ok(me)
    }

    fn round_timeout(&self) -> Duration {
        if let Some(ms) = std::env::var("PIREWARD_MP_TIMEOUT_MS").ok().and_then(|v| v.parse().ok()) {
            return Duration::from_millis(ms);
        }
        MIN_ROUND_TIMEOUT.max(self.typical * 8)
    }

    /// One round with the actor's parameters `p` (as f64).
    fn round(&mut self, cmd: &RoundCommand, p: &[f64], out: &mut RoundOutput) -> Result<()> {
        let timeout = self.round_timeout();
        let spr = self.steps_per_round;
        let ranges = &self.ranges;
        let link = self.link.as_mut().ok_or_else(|| anyhow!("the workers were shut down"))?;
        let snaps = self.initial.take().unwrap_or_default();
        let t0 = Instant::now();
        link.publish_round(cmd.round, cmd.round, &WireCommand::from(cmd), &[p], &snaps)?;
        out.transitions.clear();
        out.snapshots.clear();
        let mut next_worker = 0usize;
        let mut bad: Option<anyhow::Error> = None;
        link.collect_with(cmd.round, timeout, |h, items| {
            if bad.is_none() {
                if let Err(e) = take_batch(cmd.round, next_worker, ranges[next_worker], spr, h, items, out) {
                    bad = Some(e);
                }
            }
            next_worker += 1;
        })?;
        if let Some(e) = bad {
            return Err(e);
        }
        let took = t0.elapsed();
        self.rounds += 1;
        self.round_time += took;
        self.typical = if cmd.round == 0 || self.typical.is_zero() { took } else { (self.typical * 9 + took) / 10 };
        Ok(())
    }

    /// Stops the workers: the shutdown message, a grace period (2 s, or 300 ms after a failure,
    /// when one may be hung), then SIGKILL for any left; drops the services and removes the run's
    /// leftovers.
    fn stop(&mut self) {
        if self.rounds > 0 && std::env::var_os("PIREWARD_MP_STATS").is_some() {
            eprintln!(
                "pireward: {} rounds over {} worker(s), {:.3} s in rounds, {:.1} µs per round (publish to last batch)",
                self.rounds,
                self.ranges.len(),
                self.round_time.as_secs_f64(),
                self.round_time.as_secs_f64() * 1e6 / self.rounds as f64
            );
        }
        if let Some(link) = self.link.as_mut() {
            let _ = link.request_shutdown();
        }
        let grace = if self.failed { Duration::from_millis(300) } else { Duration::from_secs(2) };
        let deadline = Instant::now() + grace;
        for c in &mut self.children {
            loop {
                match c.try_wait() {
                    Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(1)),
                    Ok(None) => {
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                    _ => break,
                }
            }
        }
        self.children.clear();
        self.link = None;
        let _ = shm::cleanup_stale_runs(|id| id == self.run_id);
    }
}

/// Checks one worker's batch and appends it to `out` (transitions, then snapshots).
fn take_batch(
    round: u64,
    w: usize,
    (a, b): (usize, usize),
    spr: usize,
    h: &shm::BatchHeader,
    items: &[Record],
    out: &mut RoundOutput,
) -> Result<()> {
    if h.worker_id as usize != w || (h.env_start as usize, h.env_end as usize) != (a, b) {
        bail!(
            "round {round}: expected worker {w} with environments {a}..{b}, got worker {} with {}..{}",
            h.worker_id,
            h.env_start,
            h.env_end
        );
    }
    if items.len() != (b - a) * (spr + 1) {
        bail!("worker {w}, round {round}: {} records for {} environments × {spr} steps", items.len(), b - a);
    }
    let ctx = |what: &str, e: usize| format!("worker {w}, round {round}: the {what} of environment {e}");
    for (k, chunk) in items.chunks(spr + 1).enumerate() {
        let e = a + k;
        for r in &chunk[..spr] {
            let t = r.decode_transition().with_context(|| ctx("transition", e))?;
            if t.env_index != e {
                bail!("{}: a transition of environment {} came instead", ctx("transition", e), t.env_index);
            }
            out.transitions.push(t);
        }
        let s = chunk[spr].decode_snapshot().with_context(|| ctx("snapshot", e))?;
        if s.env_index != e {
            bail!("{}: a snapshot of environment {} came instead", ctx("snapshot", e), s.env_index);
        }
        out.snapshots.push(s);
    }
    Ok(())
}

impl<F: Float> Stepper<F> for ShmStepper {
    fn step_round(&mut self, cmd: &RoundCommand, actor: &Mlp<F>, out: &mut RoundOutput) -> pireward::Result<()> {
        if self.failed {
            return Err(pireward::Error::Stepper("the worker processes failed in an earlier round".into()));
        }
        let mut p = std::mem::take(&mut self.wire_params);
        p.clear();
        p.extend(actor.params.iter().map(|v| v.to_f64()));
        // The workers are stopped when the stepper is dropped, after the caller checkpointed.
        let r = self.round(cmd, &p, out).map_err(|e| {
            self.failed = true;
            pireward::Error::Stepper(format!("{e:#}"))
        });
        self.wire_params = p;
        r
    }

    fn finish(&mut self) {
        // Workers exit while the learner evaluates and writes its files; `Drop` reaps them.
        if let Some(link) = self.link.as_mut() {
            let _ = link.request_shutdown();
        }
    }
}

impl Drop for ShmStepper {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_are_contiguous_and_cover_everything() {
        for m in 1..9 {
            for n in 1..=m {
                let mut next = 0;
                for w in 0..n {
                    let (a, b) = share(m, n, w);
                    assert_eq!(a, next);
                    assert!(b > a);
                    next = b;
                }
                assert_eq!(next, m);
            }
        }
    }

    #[test]
    fn run_ids_are_valid_and_name_the_learner() {
        let id = new_run_id(u64::MAX);
        assert!(id.len() <= shm::MAX_RUN_ID_LEN && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-'), "{id}");
        assert_eq!(run_id_pid(&id), Some(std::process::id()));
        assert_ne!(new_run_id(1), new_run_id(1));
        assert_eq!(run_id_pid("t123-a"), None);
    }
}
