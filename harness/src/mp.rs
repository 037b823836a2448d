//! Multi-process training: one learner (the invoking `pireward train` process) and `N` worker
//! processes (`pireward train-worker`, hidden), each stepping a fixed, contiguous share of the `M`
//! environment instances, over the iceoryx2 transport of [`crate::shm`].
//!
//! [`ShmStepper`] implements the core's [`Stepper`] seam, so `Trainer::run_round` cannot tell it
//! from the in-process [`LocalStepper`]: same commands, same transitions in environment order,
//! same snapshots, bit for bit (SPEC §9). Every worker builds a `LocalStepper` for its share from
//! snapshots the learner sends it, and steps it with the actor the learner publishes each round.
//!
//! # Shares
//! Worker `w` of `N` steps environments `w·M/N .. (w+1)·M/N` (integer division: contiguous, sizes
//! differ by at most one, every worker has at least one environment because `N ≤ M`).
//!
//! # Params sample (learner → workers), one per round
//! Header [`crate::shm::ParamsHeader`]: run id hash, round `k`, version `k` (the parameter
//! version equals the number of rounds completed), config hash. Payload `[f64]`, written straight
//! into the loaned sample:
//!
//! | index                | content                                                        |
//! |----------------------|----------------------------------------------------------------|
//! | 0                    | `warmup` of the [`RoundCommand`] (1.0 or 0.0)                  |
//! | 1                    | `noise_sigma` of the command                                   |
//! | 2                    | `S`, the number of environment snapshots at the end (0 or `M`) |
//! | 3 .. 3+P             | the `P` actor parameters of version `k`                        |
//! | 3+P .. 3+P+S·13      | `S` [`EnvSnapshot`]s, 13 words each, as `f64::from_bits`       |
//!
//! The snapshots of all `M` environments travel once, with the first round this stepper runs (the
//! learner's state: a fresh run's initial states or a checkpoint's after `--resume`); each worker
//! takes its share. Later rounds carry `S = 0`.
//!
//! # Batch sample (worker → learner), one per worker and round
//! Header [`crate::shm::BatchHeader`]: worker id, round, environment range `a..b`. Payload
//! `[Record]`: for each environment of the range in order, its `steps_per_round` transitions
//! (`Record::kind == 1`) and then its snapshot after them (`kind == 2`). A [`Record`] is a
//! `#[repr(C)]` tagged union of [`Transition`] and [`EnvSnapshot`], each field stored as its 64
//! bits; the conversions destructure the core types exhaustively, so a field added there fails to
//! compile here instead of being dropped. The learner checks every header, range, count, tag and
//! `env_index` before it hands the round to the trainer.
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
//! # Test hooks
//! `PIREWARD_MP_TEST_ARGS="I:ARGS;J:ARGS"` appends whitespace-separated `ARGS` to worker `I`'s
//! command line, for the hidden fault flags of `train-worker` (`--fault-kill-at-round R`,
//! `--fault-hang-at-round R`, `--fake-version V`, `--fake-config-hash H`).

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::prelude::ZeroCopySend;
use pireward::env::MAX_STATE;
use pireward::nn::{Mlp, OutputActivation};
use pireward::rng::Stream;
use pireward::train::{EnvSnapshot, LocalStepper, RoundCommand, RoundOutput, Stepper, Trainer, Transition};
use pireward::{Config, Env};

use crate::cli::RewardArg;
use crate::rundir::RunSpec;
use crate::shm::{self, LearnerLink, WorkerLink};

/// Leading f64s of a params sample before the actor parameters.
pub const PARAMS_HEAD: usize = 3;
/// 64-bit words of an encoded [`Transition`].
pub const TRANSITION_WORDS: usize = std::mem::size_of::<Transition>() / 8;
/// 64-bit words of an encoded [`EnvSnapshot`].
pub const SNAPSHOT_WORDS: usize = std::mem::size_of::<EnvSnapshot>() / 8;
const RECORD_WORDS: usize = if TRANSITION_WORDS > SNAPSHOT_WORDS { TRANSITION_WORDS } else { SNAPSHOT_WORDS };
const _: () = assert!(
    std::mem::size_of::<Transition>().is_multiple_of(8) && std::mem::size_of::<EnvSnapshot>().is_multiple_of(8)
);

pub const KIND_TRANSITION: u64 = 1;
pub const KIND_SNAPSHOT: u64 = 2;

/// Shortest round timeout; a worker that sends nothing for this long counts as hung.
const MIN_ROUND_TIMEOUT: Duration = Duration::from_millis(1500);
/// Start-up: process launch plus handshake.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(20);

/// One item of a batch: a transition or an environment snapshot (see the module docs).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("pireward::mp::Record")]
pub struct Record {
    /// [`KIND_TRANSITION`] or [`KIND_SNAPSHOT`].
    pub kind: u64,
    pub words: [u64; RECORD_WORDS],
}

struct Writer<'a> {
    w: &'a mut [u64],
    i: usize,
}

impl Writer<'_> {
    fn u(&mut self, v: u64) {
        self.w[self.i] = v;
        self.i += 1;
    }
    fn f(&mut self, v: f64) {
        self.u(v.to_bits());
    }
    fn fs(&mut self, v: &[f64]) {
        for &x in v {
            self.f(x);
        }
    }
}

struct Reader<'a> {
    w: &'a [u64],
    i: usize,
}

impl Reader<'_> {
    fn u(&mut self) -> u64 {
        self.i += 1;
        self.w[self.i - 1]
    }
    fn f(&mut self) -> f64 {
        f64::from_bits(self.u())
    }
    fn fs<const N: usize>(&mut self) -> [f64; N] {
        std::array::from_fn(|_| self.f())
    }
}

/// Writes `t` into `w` (at least [`TRANSITION_WORDS`] long), every field as its bits.
pub fn encode_transition(t: &Transition, w: &mut [u64]) {
    let Transition {
        obs,
        next_obs,
        action,
        reward,
        base_cost,
        terminal,
        episode_end,
        episode_return,
        episode_len,
        env_index,
    } = *t;
    let mut o = Writer { w, i: 0 };
    o.fs(&obs);
    o.fs(&next_obs);
    o.f(action);
    o.f(reward);
    o.f(base_cost);
    o.u(terminal);
    o.u(episode_end);
    o.f(episode_return);
    o.u(episode_len);
    o.u(env_index);
    debug_assert_eq!(o.i, TRANSITION_WORDS);
}

pub fn decode_transition(w: &[u64]) -> Transition {
    let mut r = Reader { w, i: 0 };
    Transition {
        obs: r.fs::<MAX_STATE>(),
        next_obs: r.fs::<MAX_STATE>(),
        action: r.f(),
        reward: r.f(),
        base_cost: r.f(),
        terminal: r.u(),
        episode_end: r.u(),
        episode_return: r.f(),
        episode_len: r.u(),
        env_index: r.u(),
    }
}

/// Writes `s` into `w` (at least [`SNAPSHOT_WORDS`] long), every field as its bits.
pub fn encode_snapshot(s: &EnvSnapshot, w: &mut [u64]) {
    let EnvSnapshot { env_index, state, t, c_integral, episode_return, rng_word_pos_lo, rng_word_pos_hi } = *s;
    let mut o = Writer { w, i: 0 };
    o.u(env_index);
    o.fs(&state);
    o.u(t);
    o.f(c_integral);
    o.f(episode_return);
    o.u(rng_word_pos_lo);
    o.u(rng_word_pos_hi);
    debug_assert_eq!(o.i, SNAPSHOT_WORDS);
}

pub fn decode_snapshot(w: &[u64]) -> EnvSnapshot {
    let mut r = Reader { w, i: 0 };
    EnvSnapshot {
        env_index: r.u(),
        state: r.fs::<MAX_STATE>(),
        t: r.u(),
        c_integral: r.f(),
        episode_return: r.f(),
        rng_word_pos_lo: r.u(),
        rng_word_pos_hi: r.u(),
    }
}

impl Record {
    pub fn transition(t: &Transition) -> Record {
        let mut r = Record { kind: KIND_TRANSITION, words: [0; RECORD_WORDS] };
        encode_transition(t, &mut r.words);
        r
    }

    pub fn snapshot(s: &EnvSnapshot) -> Record {
        let mut r = Record { kind: KIND_SNAPSHOT, words: [0; RECORD_WORDS] };
        encode_snapshot(s, &mut r.words);
        r
    }
}

/// Worker `w`'s environments out of `m` shared by `n` workers.
pub fn share(m: usize, n: usize, w: usize) -> (usize, usize) {
    (w * m / n, (w + 1) * m / n)
}

/// The 64-bit config hash of the handshake: the first 8 bytes (little-endian) of
/// [`RunSpec::config_hash`] (config without the episode budget, reward variant, seed).
pub fn config_hash64(spec: &RunSpec) -> u64 {
    let h = spec.config_hash();
    u64::from_le_bytes(h[..8].try_into().expect("8 bytes"))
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

/// The stepper factory for `workers` processes; 0 steps in-process.
pub fn stepper_factory(workers: usize) -> impl FnMut(&RunSpec, &Env, &Trainer) -> Result<Box<dyn Stepper>> {
    move |spec, env, trainer| {
        if workers == 0 {
            Ok(Box::new(trainer.local_stepper(spec.cfg(), env)))
        } else {
            Ok(Box::new(ShmStepper::spawn(spec, env, trainer, workers)?))
        }
    }
}

fn actor_sizes(cfg: &Config, env: &Env) -> Vec<usize> {
    cfg.ddpg.actor_sizes(env.dim())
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
    link: Option<LearnerLink<Record>>,
    children: Vec<Child>,
    ranges: Vec<(usize, usize)>,
    steps_per_round: usize,
    run_id: String,
    /// Encoded snapshots of all environments, sent with the first round.
    initial: Option<Vec<u64>>,
    /// Exponentially weighted mean round time (weight 1/10 per round), for the hang timeout.
    typical: Duration,
    /// Rounds stepped and their summed duration (publish to last batch), for
    /// `PIREWARD_MP_STATS=1`.
    rounds: u64,
    round_time: Duration,
    failed: bool,
}

impl ShmStepper {
    /// Starts `n_workers` worker processes for `spec` at the trainer's current state and waits for
    /// their handshake. The run directory's `config.toml` must already hold `spec.cfg()`.
    pub fn spawn(spec: &RunSpec, env: &Env, trainer: &Trainer, n_workers: usize) -> Result<ShmStepper> {
        let cfg = spec.cfg();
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
        if p != Mlp::param_count(&actor_sizes(cfg, env)) {
            bail!(
                "the actor has {p} parameters, the configuration implies {}",
                Mlp::param_count(&actor_sizes(cfg, env))
            );
        }
        let max_share = ranges.iter().map(|(a, b)| b - a).max().unwrap_or(0);
        let run_id = new_run_id(spec.seed());
        let mut initial = vec![0u64; m * SNAPSHOT_WORDS];
        for (i, s) in trainer.env_snapshots.iter().enumerate() {
            if s.env_index != i as u64 {
                bail!("environment snapshot {i} has index {}", s.env_index);
            }
            encode_snapshot(s, &mut initial[i * SNAPSHOT_WORDS..]);
        }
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
        };
        let exe = std::env::current_exe().context("cannot find the pireward executable for the workers")?;
        let config_file = spec.dir().join("config.toml");
        for (w, &(a, b)) in me.ranges.iter().enumerate() {
            let mut cmd = Command::new(&exe);
            cmd.arg("train-worker")
                .args(["--run-id", &me.run_id, "--worker", &w.to_string()])
                .arg("--config-file")
                .arg(&config_file)
                .args(["--reward", spec.kind().name(), "--seed", &spec.seed().to_string()])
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
        let created = LearnerLink::<Record>::create(
            &me.run_id,
            n_workers,
            PARAMS_HEAD + p + m * SNAPSHOT_WORDS,
            max_share * (spr + 1),
            config_hash64(spec),
        );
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

    fn round(&mut self, cmd: &RoundCommand, actor: &Mlp, out: &mut RoundOutput) -> Result<()> {
        let timeout = self.round_timeout();
        let spr = self.steps_per_round;
        let ranges = &self.ranges;
        let link = self.link.as_mut().ok_or_else(|| anyhow!("the workers were shut down"))?;
        let p = actor.params.as_slice();
        let snaps = self.initial.take().unwrap_or_default();
        let n_snap = snaps.len() / SNAPSHOT_WORDS;
        let warm = if cmd.warmup { 1.0 } else { 0.0 };
        let t0 = Instant::now();
        let head = [warm, cmd.noise_sigma, n_snap as f64];
        let snaps: Vec<f64> = snaps.iter().map(|&w| f64::from_bits(w)).collect();
        link.publish_params_parts(cmd.round, cmd.round, &[&head, p, &snaps])?;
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
    for (k, chunk) in items.chunks(spr + 1).enumerate() {
        let e = (a + k) as u64;
        for r in &chunk[..spr] {
            let t = decode_transition(&r.words);
            if r.kind != KIND_TRANSITION || t.env_index != e {
                bail!("worker {w}, round {round}: record of kind {} for environment {} where a transition of environment {e} belongs", r.kind, t.env_index);
            }
            out.transitions.push(t);
        }
        let r = &chunk[spr];
        let s = decode_snapshot(&r.words);
        if r.kind != KIND_SNAPSHOT || s.env_index != e {
            bail!("worker {w}, round {round}: record of kind {} for environment {} where the snapshot of environment {e} belongs", r.kind, s.env_index);
        }
        out.snapshots.push(s);
    }
    Ok(())
}

impl Stepper for ShmStepper {
    fn step_round(&mut self, cmd: &RoundCommand, actor: &Mlp, out: &mut RoundOutput) -> pireward::Result<()> {
        if self.failed {
            return Err(pireward::Error::Stepper("the worker processes failed in an earlier round".into()));
        }
        // The workers are stopped when the stepper is dropped, after the caller checkpointed.
        self.round(cmd, actor, out).map_err(|e| {
            self.failed = true;
            pireward::Error::Stepper(format!("{e:#}"))
        })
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

// ---------------------------------------------------------------------------------------------
// Worker side
// ---------------------------------------------------------------------------------------------

/// `pireward train-worker` (hidden): the arguments the learner starts a worker with.
#[derive(clap::Args, Debug)]
pub struct TrainWorkerArgs {
    #[arg(long)]
    run_id: String,
    #[arg(long)]
    worker: u32,
    /// The run's configuration (the run directory's config.toml).
    #[arg(long, value_name = "FILE")]
    config_file: PathBuf,
    #[arg(long, value_enum)]
    reward: RewardArg,
    #[arg(long)]
    seed: u64,
    /// Environments `A..B` this worker steps.
    #[arg(long, value_name = "A..B")]
    env_range: String,
    #[arg(long, default_value_t = 20_000)]
    open_timeout_ms: u64,
    /// (test) Announce this binary version instead of the real one.
    #[arg(long)]
    fake_version: Option<String>,
    /// (test) Announce this config hash instead of the real one.
    #[arg(long)]
    fake_config_hash: Option<u64>,
    /// (test) SIGKILL itself on receiving the params of this round.
    #[arg(long)]
    fault_kill_at_round: Option<u64>,
    /// (test) Stop answering (sleep forever) on receiving the params of this round.
    #[arg(long)]
    fault_hang_at_round: Option<u64>,
}

fn parse_range(s: &str) -> Result<(usize, usize)> {
    let (a, b) = s.split_once("..").ok_or_else(|| anyhow!("--env-range {s:?}: expected A..B"))?;
    let a: usize = a.trim().parse().with_context(|| format!("--env-range {s:?}"))?;
    let b: usize = b.trim().parse().with_context(|| format!("--env-range {s:?}"))?;
    if a >= b {
        bail!("--env-range {s:?} is empty");
    }
    Ok((a, b))
}

/// The worker's main loop: handshake, then per round receive params, step, send the batch, until
/// the learner shuts the run down (exit 0) or dies (error, exit 1).
pub fn run_worker(a: TrainWorkerArgs) -> Result<()> {
    // The learner handles Ctrl-C and SIGTERM and then shuts the workers down. Both reach the
    // workers too (a terminal's process group; Slurm, Kubernetes and systemd signal every
    // process of a job), and a worker that died of them would leave the learner's last round
    // without its transitions, and so without its final checkpoint.
    // SAFETY: setting a signal disposition to SIG_IGN is always sound.
    unsafe {
        libc::signal(libc::SIGINT, libc::SIG_IGN);
        libc::signal(libc::SIGTERM, libc::SIG_IGN);
    }
    let w = a.worker;
    let path = a.config_file.display().to_string();
    let text = std::fs::read_to_string(&a.config_file).with_context(|| format!("worker {w}: cannot read {path}"))?;
    let cfg = crate::config::parse(&text, &path)?;
    let spec = RunSpec::new(cfg, a.reward.into(), a.seed, PathBuf::new());
    let cfg = spec.cfg();
    let env = Env::from_config(cfg)?;
    let (ea, eb) = parse_range(&a.env_range)?;
    if eb > cfg.train.n_envs {
        bail!("worker {w}: --env-range {ea}..{eb} exceeds the {} environments", cfg.train.n_envs);
    }
    let hash = a.fake_config_hash.unwrap_or_else(|| config_hash64(&spec));
    let version = a.fake_version.clone().unwrap_or_else(shm::binary_version);
    let mut link = WorkerLink::<Record>::open_with_version(
        &a.run_id,
        w,
        hash,
        Duration::from_millis(a.open_timeout_ms),
        &version,
    )?;
    let sizes = actor_sizes(cfg, &env);
    let n_params = Mlp::param_count(&sizes);
    // Parameters are overwritten every round; the init stream is irrelevant.
    let mut actor = Mlp::new(sizes, OutputActivation::Tanh, &mut Stream::new(0, 0));
    let spr = cfg.train.steps_per_round;
    let n_local = eb - ea;
    let mut stepper: Option<LocalStepper> = None;
    let mut params = Vec::new();
    let mut out = RoundOutput::default();
    let mut expect: Option<u64> = None;
    while let Some((round, _version)) = link.recv_params(Duration::from_secs(86_400), &mut params)? {
        if a.fault_kill_at_round == Some(round) {
            eprintln!("pireward worker {w}: test fault: SIGKILL in round {round}");
            // SAFETY: sending a signal to this very process.
            unsafe {
                libc::kill(libc::getpid(), libc::SIGKILL);
            }
        }
        if a.fault_hang_at_round == Some(round) {
            eprintln!("pireward worker {w}: test fault: hanging in round {round}");
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        if expect.is_some_and(|r| r != round) {
            bail!("worker {w}: params for round {round}, expected round {}", expect.unwrap_or(0));
        }
        if params.len() < PARAMS_HEAD + n_params {
            bail!("worker {w}, round {round}: {} params, the actor alone has {n_params}", params.len());
        }
        let cmd = RoundCommand { round, warmup: params[0] != 0.0, noise_sigma: params[1] };
        let n_snap = params[2] as usize;
        if params.len() != PARAMS_HEAD + n_params + n_snap * SNAPSHOT_WORDS {
            bail!(
                "worker {w}, round {round}: {} params for {n_params} actor parameters and {n_snap} snapshots",
                params.len()
            );
        }
        actor.params.as_mut_slice().copy_from_slice(&params[PARAMS_HEAD..PARAMS_HEAD + n_params]);
        if n_snap > 0 {
            let words: Vec<u64> = params[PARAMS_HEAD + n_params..].iter().map(|x| x.to_bits()).collect();
            let mine: Vec<EnvSnapshot> = words
                .chunks(SNAPSHOT_WORDS)
                .map(decode_snapshot)
                .filter(|s| (ea as u64..eb as u64).contains(&s.env_index))
                .collect();
            if mine.len() != n_local || mine.iter().enumerate().any(|(k, s)| s.env_index != (ea + k) as u64) {
                bail!("worker {w}, round {round}: the snapshots do not cover environments {ea}..{eb} in order");
            }
            stepper = Some(LocalStepper::from_snapshots(cfg, &env, spec.kind(), spec.seed(), &mine));
        }
        let st = stepper
            .as_mut()
            .ok_or_else(|| anyhow!("worker {w}, round {round}: the first params carried no environment snapshots"))?;
        st.step_round(&cmd, &actor, &mut out)?;
        link.send_batch_with(round, ea as u32, eb as u32, n_local * (spr + 1), |i| {
            let (e, j) = (i / (spr + 1), i % (spr + 1));
            if j < spr {
                Record::transition(&out.transitions[e * spr + j])
            } else {
                Record::snapshot(&out.snapshots[e])
            }
        })?;
        expect = Some(round + 1);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_bit_for_bit() {
        let t = Transition {
            obs: [1.0, -0.0, f64::MIN_POSITIVE, 3.5, 1e300, -7.25],
            next_obs: [0.1, 0.2, 0.3, 0.4, 0.5, f64::from_bits(0x7ff8_0000_0000_1234)],
            action: -0.999,
            reward: -12.5,
            base_cost: 0.25,
            terminal: 1,
            episode_end: 1,
            episode_return: -1e3,
            episode_len: 599,
            env_index: 3,
        };
        let r = Record::transition(&t);
        let back = decode_transition(&r.words);
        assert_eq!(r.kind, KIND_TRANSITION);
        assert_eq!(back.next_obs[5].to_bits(), t.next_obs[5].to_bits());
        assert_eq!(format!("{back:?}"), format!("{t:?}"));
        let s = EnvSnapshot {
            env_index: 2,
            state: [1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            t: 17,
            c_integral: 0.125,
            episode_return: -3.0,
            rng_word_pos_lo: u64::MAX,
            rng_word_pos_hi: 5,
        };
        assert_eq!(decode_snapshot(&Record::snapshot(&s).words), s);
    }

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
