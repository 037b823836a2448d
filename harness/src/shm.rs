//! Shared-memory transport for multi-process training (iceoryx2 `=0.10.0`).
//!
//! One learner process and `n` worker processes run lockstep rounds (SPEC §9): the learner
//! publishes actor parameters of version `k` ([`LearnerLink::publish_params`]), every worker steps
//! its environments and answers with exactly one batch of transitions
//! ([`WorkerLink::send_batch`]), and the learner takes the batches in worker-id order
//! ([`LearnerLink::collect`]).
//!
//! # Services of one run
//! Everything lives under the iceoryx2 root [`IOX_ROOT`] with the file prefix `pw_<run id>_`, so two
//! runs on one machine never see each other's nodes or services:
//!
//! | service                  | pattern  | direction        | payload / header                      |
//! |--------------------------|----------|------------------|---------------------------------------|
//! | `pireward/<run>/params`  | pub-sub  | learner → all    | `[f64]` / [`ParamsHeader`]            |
//! | `pireward/<run>/params!` | event    | learner → all    | wakes workers after a params sample   |
//! | `pireward/<run>/batches` | pub-sub  | workers → learner| `[T]` / [`BatchHeader`]               |
//! | `pireward/<run>/batches!`| event    | workers → learner| wakes the learner (batches and hellos)|
//! | `pireward/<run>/hello`   | pub-sub  | workers → learner| [`Hello`] (handshake)                 |
//!
//! # No silent loss
//! Every pub-sub service has `enable_safe_overflow(false)` and the publishers use
//! [`BackpressureStrategy::DiscardData`], so a full buffer never overwrites a sample and never
//! blocks; instead `send()` reports fewer receivers, which is turned into an error. Buffers are
//! sized for the lockstep protocol (at most one params sample plus one shutdown sample in flight
//! per worker, at most one batch per worker per round).
//!
//! # Liveness
//! Every wait is a listener `timed_wait` in slices of [`LIVENESS_SLICE`]; after each slice that
//! ended without a notification the waiting side looks at its peers: `Node::list` (a crashed
//! process is reported `Dead`; its stale resources are removed on the spot) and the peer's port
//! counts (a peer that exited cleanly is not "dead", it is gone). A crashed worker therefore
//! turns the learner's `collect` into an error naming the worker and round within about 100 ms,
//! and a worker notices a crashed learner just as fast.
//!
//! # Waiting
//! A wait for the peer's sample first polls the subscriber for a short budget ([`LEARNER_POLL`],
//! [`WORKER_POLL`]), with pause hints and a `sched_yield` every few looks, and only then blocks
//! on the listener. On these virtual machines a process that blocks lets its vCPU halt, and
//! waking it costs tens of microseconds per hop; at one environment step per round (one round
//! trip per ~0.5 ms update) that was most of the `--workers 1` overhead (docs/multiprocess.md).
//! A worker must not poll through the learner's whole update either (the two vCPUs share a
//! physical core, so a spinning worker slows the learner): it first sleeps until shortly before
//! the params are due, judged by the learner's send stamps of the last 16 rounds
//! ([`ParamsHeader::sent_ns`]), with its timer slack set to 1 ns. Polls and sleeps are bounded;
//! a longer wait blocks on the listener exactly as before, so liveness checks are unchanged.
//!
//! # Signals
//! Nodes are created with [`SignalHandlingMode::Disabled`]: iceoryx2 installs no SIGINT/SIGTERM
//! handler, so Ctrl-C and `kill` keep their default action and end the process at once. The peers
//! see a `Dead` node on their next liveness check and clean its resources up; a later run with the
//! same run id also cleans up on node creation. (With iceoryx2's default mode the signal would be
//! swallowed and only surface as an `Interrupt` error from whichever wait is running.) A caller
//! that wants a graceful Ctrl-C installs its own handler and calls [`LearnerLink::shutdown`].

#![allow(dead_code)] // the learner plugs in later; parts of the API are used by tests/tools only

use std::fmt::Debug;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::builder::event::EventOpenError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

/// Root directory of all iceoryx2 files of pireward runs (node records, event sockets). On a
/// tmpfs: iceoryx2 fsyncs every node and port record it writes, which on a disk filesystem cost
/// 5–15 ms each and about 100 ms per learner/worker start-up.
pub const IOX_ROOT: &str = "/dev/shm/pw-iox2/";
/// Longest accepted run id: root + prefix must stay under ~70 bytes because event sockets are
/// named `<root><prefix><30 digits>.event` and a Unix socket path holds at most 108 bytes.
pub const MAX_RUN_ID_LEN: usize = 40;
/// How long a wait runs before the waiting side checks that its peers are still alive.
pub const LIVENESS_SLICE: Duration = Duration::from_millis(50);
/// How long the learner polls for the workers' batches before it blocks on the listener
/// (`PIREWARD_MP_LEARNER_POLL_US` overrides; 0 = block at once). See "Waiting" above.
pub const LEARNER_POLL: Duration = Duration::from_micros(200);
/// How long a worker polls for the next parameters before it blocks on the listener
/// (`PIREWARD_MP_WORKER_POLL_US` overrides; 0 = block at once).
pub const WORKER_POLL: Duration = Duration::from_micros(2000);
/// A worker sleeps until this long (or 1/16 of the gap, if more) before the params are due by
/// the learner's usual update time, then polls (`PIREWARD_MP_WORKER_MARGIN_US` overrides). Its
/// sleeps end 15–50 µs late here even with 1 ns timer slack.
const PREDICT_MARGIN: Duration = Duration::from_micros(50);

const KIND_PARAMS: u32 = 1;
const KIND_SHUTDOWN: u32 = 2;
const KIND_REFUSED: u32 = 3;

const ATTR_WORKERS: &str = "pireward.n_workers";
const ATTR_MAX_PARAMS: &str = "pireward.max_params_len";
const ATTR_MAX_ITEMS: &str = "pireward.max_items";

/// Bound for a transition type carried through shared memory: `#[repr(C)]`, derive
/// `ZeroCopySend` (fields of primitives and arrays only), `Copy`, `Debug`; give it a
/// `#[type_name("...")]` so the identity checked by iceoryx2 survives module renames.
pub trait Transition: ZeroCopySend + Copy + Debug + 'static {}
impl<T: ZeroCopySend + Copy + Debug + 'static> Transition for T {}

/// User header of a params sample (learner → workers).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("pireward::shm::ParamsHeader")]
pub struct ParamsHeader {
    /// FNV-1a hash of the run id (guards against cross-talk even if prefixes were misconfigured).
    pub run_id_hash: u64,
    /// Lockstep round.
    pub round: u64,
    /// Version of the actor parameters.
    pub version: u64,
    /// Hash of the resolved configuration the learner runs with.
    pub config_hash: u64,
    /// `1` = params, `2` = shutdown, `3` = handshake refused.
    pub kind: u32,
    /// Number of workers of the run.
    pub n_workers: u32,
    /// `CLOCK_MONOTONIC` in ns when the learner sent this sample (workers time their polling
    /// with it; it never reaches a result).
    pub sent_ns: u64,
}

/// User header of a batch sample (worker → learner).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("pireward::shm::BatchHeader")]
pub struct BatchHeader {
    /// FNV-1a hash of the run id.
    pub run_id_hash: u64,
    /// Round this batch answers.
    pub round: u64,
    /// Sending worker.
    pub worker_id: u32,
    /// First environment index covered by the batch.
    pub env_start: u32,
    /// One past the last environment index covered by the batch.
    pub env_end: u32,
    /// Reserved, zero.
    pub reserved: u32,
}

/// Capacity of the version string in a [`Hello`].
pub const HELLO_VERSION_CAP: usize = 96;

/// Handshake record a worker announces once, before any params are sent.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("pireward::shm::Hello")]
pub struct Hello {
    pub run_id_hash: u64,
    pub config_hash: u64,
    pub worker_id: u32,
    pub pid: u32,
    pub version_len: u32,
    pub reserved: u32,
    pub version: [u8; HELLO_VERSION_CAP],
}

impl Hello {
    fn version_str(&self) -> String {
        let n = (self.version_len as usize).min(HELLO_VERSION_CAP);
        String::from_utf8_lossy(&self.version[..n]).into_owned()
    }
}

/// One worker's answer to one round, as handed to the learner.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch<T> {
    pub worker_id: u32,
    pub env_start: u32,
    pub env_end: u32,
    pub items: Vec<T>,
}

type Ipc = ipc::Service;

/// FNV-1a, 64 bit: small, stable across platforms and releases.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// The binary's version string for the handshake: crate version plus a build id derived from the
/// executable's size and modification time (so a rebuilt binary never pairs with an old one).
pub fn binary_version() -> String {
    let build = std::env::current_exe()
        .and_then(std::fs::metadata)
        .map(|m| {
            let mtime = m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos());
            let mut bytes = m.len().to_le_bytes().to_vec();
            bytes.extend_from_slice(&mtime.to_le_bytes());
            fnv1a64(&bytes)
        })
        .unwrap_or(0);
    format!("{}+{build:016x}", env!("CARGO_PKG_VERSION"))
}

fn check_run_id(run_id: &str) -> Result<()> {
    if run_id.is_empty()
        || run_id.len() > MAX_RUN_ID_LEN
        || !run_id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
    {
        // No '_': the prefix `pw_<id>_` must not be a prefix of another run's prefix.
        bail!("invalid run id {run_id:?}: use 1 to {MAX_RUN_ID_LEN} characters from [A-Za-z0-9-]");
    }
    Ok(())
}

/// The iceoryx2 configuration of one run: own prefix under [`IOX_ROOT`], no config files read.
fn run_config(run_id: &str) -> Result<Config> {
    check_run_id(run_id)?;
    let mut cfg = Config::default();
    cfg.global.prefix = FileName::new(format!("pw_{run_id}_").as_bytes())
        .map_err(|e| anyhow!("run id {run_id:?} is not a valid iceoryx2 prefix: {e:?}"))?;
    cfg.global.set_root_path(&Path::new(IOX_ROOT.as_bytes()).map_err(|e| anyhow!("bad iceoryx2 root: {e:?}"))?);
    Ok(cfg)
}

/// Removes what iceoryx2 leaves behind for good once every node of run `run_id` is gone: one
/// 16-byte management file per prefix in `/dev/shm`. Call it after the last link of the run was
/// dropped; it does nothing (and returns `Ok(false)`) while any node of the run still exists.
pub fn remove_run_leftovers(run_id: &str) -> Result<bool> {
    let cfg = run_config(run_id)?;
    let mut any = false;
    Node::<Ipc>::list(&cfg, |_| {
        any = true;
        CallbackProgression::Stop
    })
    .map_err(|e| anyhow!("cannot list iceoryx2 nodes: {e:?}"))?;
    if any {
        return Ok(false);
    }
    let prefix = format!("pw_{run_id}_");
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for entry in dir.flatten() {
            let name = entry.file_name();
            let name = name.to_string_lossy();
            if name.starts_with(&prefix) && name.ends_with("global_mgmt") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
    Ok(true)
}

/// Start-of-run hygiene across runs: finds every pireward run id with files under [`IOX_ROOT`]
/// or in `/dev/shm` and, where `is_over(run_id)` says no process of that run can still be
/// running, removes the stale resources of its crashed (`Dead`) nodes and the run's leftover
/// files. Runs in progress are not touched at all: a dead worker of a live run is its own
/// learner's to find (it reports "died"; had another run removed the node first, the learner
/// could only say the worker "left"). Returns the number of dead nodes cleaned up.
pub fn cleanup_stale_runs(is_over: impl Fn(&str) -> bool) -> Result<usize> {
    let mut ids = std::collections::BTreeSet::new();
    let nodes_dir = std::path::Path::new(IOX_ROOT).join("nodes");
    for dir in [nodes_dir.as_path(), std::path::Path::new("/dev/shm")] {
        if let Ok(entries) = std::fs::read_dir(dir) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if let Some(rest) = name.strip_prefix("pw_") {
                    if let Some((id, _)) = rest.split_once('_') {
                        if check_run_id(id).is_ok() {
                            ids.insert(id.to_owned());
                        }
                    }
                }
            }
        }
    }
    let mut cleaned = 0;
    for id in ids.iter().filter(|id| is_over(id)) {
        let cfg = run_config(id)?;
        let mut dead = Vec::new();
        Node::<Ipc>::list(&cfg, |state| {
            if let NodeState::Dead(v) = state {
                dead.push(v);
            }
            CallbackProgression::Continue
        })
        .map_err(|e| anyhow!("cannot list iceoryx2 nodes of run {id:?}: {e:?}"))?;
        for v in dead {
            if v.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        remove_run_leftovers(id)?;
    }
    Ok(cleaned)
}

fn learner_node_name(run_id: &str) -> String {
    format!("pw-{run_id}-learner")
}

fn worker_node_name(run_id: &str, worker: u32) -> String {
    format!("pw-{run_id}-w{worker}")
}

fn create_node(cfg: &Config, name: &str) -> Result<Node<Ipc>> {
    let node = NodeBuilder::new()
        .name(&NodeName::new(name).map_err(|e| anyhow!("bad node name {name:?}: {e:?}"))?)
        .config(cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| anyhow!("cannot create iceoryx2 node {name:?}: {e:?}"))?;
    // Creation already cleans dead nodes of this prefix; do it once more explicitly so a
    // previous crash of the same run id never leaves a half-alive service behind.
    node.try_cleanup_dead_nodes();
    Ok(node)
}

fn service_name(run_id: &str, what: &str) -> Result<ServiceName> {
    let s = format!("pireward/{run_id}/{what}");
    ServiceName::new(&s).map_err(|e| anyhow!("bad service name {s:?}: {e:?}"))
}

/// What `Node::list` says about the node with a given name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Peer {
    Alive,
    /// Crashed; the process id it had.
    Dead(u32),
    /// No such node: never started, or exited cleanly.
    Absent,
}

/// Looks up the named nodes of this run. Dead ones get their stale resources removed.
fn peer_states(cfg: &Config, names: &[String]) -> Result<Vec<Peer>> {
    let mut states = vec![Peer::Absent; names.len()];
    let mut dead = Vec::new();
    Node::<Ipc>::list(cfg, |state| {
        let (name, pid, is_dead) = match &state {
            NodeState::Alive(v) => (
                v.details().as_ref().map(|d| d.name().as_str().to_owned()),
                v.details().as_ref().map_or(0, |d| d.process_id().value()),
                false,
            ),
            NodeState::Dead(v) => (
                v.details().as_ref().map(|d| d.name().as_str().to_owned()),
                v.details().as_ref().map_or(0, |d| d.process_id().value()),
                true,
            ),
            _ => (None, 0, false),
        };
        if let Some(name) = name {
            if let Some(i) = names.iter().position(|n| *n == name) {
                if is_dead {
                    states[i] = Peer::Dead(pid as u32);
                    if let NodeState::Dead(v) = state {
                        dead.push(v);
                    }
                } else if states[i] == Peer::Absent {
                    states[i] = Peer::Alive;
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("cannot list iceoryx2 nodes: {e:?}"))?;
    for v in dead {
        let _ = v.try_remove_stale_resources();
    }
    Ok(states)
}

/// `CLOCK_MONOTONIC` in nanoseconds: one clock for all processes of the machine.
fn mono_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The poll budget of one side: `var` in microseconds if set and valid, else `default`.
fn poll_budget(var: &str, default: Duration) -> Duration {
    std::env::var(var).ok().and_then(|v| v.trim().parse().ok()).map_or(default, Duration::from_micros)
}

/// Polls `ready` for at most `budget`, with a pause hint between looks and a `sched_yield`
/// every 16 looks (so a process that shares the core runs first); `true` as soon as `ready()`
/// holds. Waking a blocked process costs tens of microseconds on these virtual machines (the
/// idle vCPU halts); a round trip that ends within the budget never pays it.
fn poll_briefly(budget: Duration, mut ready: impl FnMut() -> bool) -> bool {
    if budget.is_zero() {
        return false;
    }
    let start = Instant::now();
    let mut looks = 0u32;
    loop {
        if ready() {
            return true;
        }
        for _ in 0..16 {
            std::hint::spin_loop();
        }
        looks = looks.wrapping_add(1);
        if looks.is_multiple_of(16) {
            if start.elapsed() >= budget {
                return false;
            }
            std::thread::yield_now();
        }
    }
}

/// Consumes the notifications already pending on `listener` without waiting. Used after a poll
/// found the sample: every notification is sent after its sample, so none is lost by this.
fn drain(listener: &Listener<Ipc>) {
    let _ = listener.try_wait(|_| {});
}

/// Waits on a listener for at most `wait`; `Ok(true)` if at least one notification arrived.
fn wait_notified(listener: &Listener<Ipc>, wait: Duration) -> Result<bool> {
    use iceoryx2::port::listener::ListenerWaitError;
    match listener.timed_wait(|_| {}, wait) {
        Ok(n) => Ok(n > 0),
        // Not ours (signal handling is disabled), e.g. SIGCHLD with a handler: just re-check.
        Err(ListenerWaitError::InterruptSignal) => Ok(false),
        Err(e) => Err(anyhow!("event wait failed: {e:?}")),
    }
}

fn attr_usize(attrs: &AttributeSet, key: &str) -> Result<usize> {
    let k = key.try_into().map_err(|e| anyhow!("attribute key {key}: {e:?}"))?;
    let v = attrs.key_value(&k, 0).ok_or_else(|| anyhow!("service lacks attribute {key}"))?;
    let s = format!("{v}");
    s.parse().with_context(|| format!("attribute {key} = {s:?} is not a number"))
}

fn attrs(pairs: &[(&str, usize)]) -> Result<AttributeSpecifier> {
    let mut spec = AttributeSpecifier::new();
    for (k, v) in pairs {
        let key = (*k).try_into().map_err(|e| anyhow!("attribute key {k}: {e:?}"))?;
        let val = v.to_string().as_str().try_into().map_err(|e| anyhow!("attribute value {v}: {e:?}"))?;
        spec = spec.define(&key, &val).map_err(|e| anyhow!("attribute {k}: {e:?}"))?;
    }
    Ok(spec)
}

// ---------------------------------------------------------------------------------------------
// Learner side
// ---------------------------------------------------------------------------------------------

/// The learner's end of a run: creates all services, owns the params publisher and the batch
/// subscriber. Not `Send` (iceoryx2 `ipc` ports are not): create and use it on one thread.
pub struct LearnerLink<T: Transition> {
    run_id: String,
    run_hash: u64,
    cfg: Config,
    n_workers: usize,
    max_params_len: usize,
    max_items: usize,
    config_hash: u64,
    version: String,
    worker_names: Vec<String>,
    workers_ready: bool,
    shut_down: bool,
    // ports before services before node
    params_pub: Publisher<Ipc, [f64], ParamsHeader>,
    params_notifier: Notifier<Ipc>,
    batch_sub: Subscriber<Ipc, [T], BatchHeader>,
    batch_listener: Listener<Ipc>,
    poll: Duration,
    hello_sub: Subscriber<Ipc, Hello, ()>,
    params_svc: PubSubFactory<Ipc, [f64], ParamsHeader>,
    params_ev: EventFactory<Ipc>,
    batch_svc: PubSubFactory<Ipc, [T], BatchHeader>,
    batch_ev: EventFactory<Ipc>,
    hello_svc: PubSubFactory<Ipc, Hello, ()>,
    node: Node<Ipc>,
}

impl<T: Transition> LearnerLink<T> {
    /// Creates the services of run `run_id` for `n_workers` workers. Fails if a live run with
    /// the same id exists.
    pub fn create(
        run_id: &str,
        n_workers: usize,
        max_params_len: usize,
        max_transitions_per_worker: usize,
        config_hash: u64,
    ) -> Result<Self> {
        Self::create_with_version(
            run_id,
            n_workers,
            max_params_len,
            max_transitions_per_worker,
            config_hash,
            &binary_version(),
        )
    }

    /// [`LearnerLink::create`] with an explicit version string for the handshake.
    pub fn create_with_version(
        run_id: &str,
        n_workers: usize,
        max_params_len: usize,
        max_transitions_per_worker: usize,
        config_hash: u64,
        version: &str,
    ) -> Result<Self> {
        if n_workers == 0 || n_workers > u32::MAX as usize {
            bail!("need at least one worker, got {n_workers}");
        }
        let max_params_len = max_params_len.max(1);
        let max_items = max_transitions_per_worker.max(1);
        let cfg = run_config(run_id)?;
        let node = create_node(&cfg, &learner_node_name(run_id))?;
        let n = n_workers;
        let ctx =
            |what: &str| format!("cannot create service {what} of run {run_id:?} (is a run with this id still alive?)");

        // Order matters: workers open `params` first and retry until it exists, so it is created
        // last, after every port the workers talk to is in place (a hello sent to a service
        // without its subscriber would be lost).
        let batch_svc = node
            .service_builder(&service_name(run_id, "batches")?)
            .publish_subscribe::<[T]>()
            .user_header::<BatchHeader>()
            .enable_safe_overflow(false)
            .history_size(0)
            .subscriber_max_buffer_size(4)
            .subscriber_max_borrowed_samples(n + 2)
            .max_publishers(n)
            .max_subscribers(1)
            .max_nodes(n + 3)
            .create_with_attributes(&attrs(&[(ATTR_MAX_ITEMS, max_items)])?)
            .map_err(|e| anyhow!("{e:?}"))
            .with_context(|| ctx("batches"))?;
        let batch_sub = batch_svc
            .subscriber_builder()
            .buffer_size(4)
            .create()
            .map_err(|e| anyhow!("cannot create batch subscriber: {e:?}"))?;
        let batch_ev = node
            .service_builder(&service_name(run_id, "batches!")?)
            .event()
            .max_notifiers(n + 1)
            .max_listeners(2)
            .max_nodes(n + 3)
            .create()
            .map_err(|e| anyhow!("{e:?}"))
            .with_context(|| ctx("batches!"))?;
        let batch_listener =
            batch_ev.listener_builder().create().map_err(|e| anyhow!("cannot create batch listener: {e:?}"))?;

        let hello_svc = node
            .service_builder(&service_name(run_id, "hello")?)
            .publish_subscribe::<Hello>()
            .enable_safe_overflow(false)
            .history_size(0)
            .subscriber_max_buffer_size(2)
            .subscriber_max_borrowed_samples(2)
            .max_publishers(n)
            .max_subscribers(1)
            .max_nodes(n + 3)
            .create()
            .map_err(|e| anyhow!("{e:?}"))
            .with_context(|| ctx("hello"))?;

        let hello_sub = hello_svc
            .subscriber_builder()
            .buffer_size(2)
            .create()
            .map_err(|e| anyhow!("cannot create hello subscriber: {e:?}"))?;
        let params_ev = node
            .service_builder(&service_name(run_id, "params!")?)
            .event()
            .max_notifiers(2)
            .max_listeners(n + 1)
            .max_nodes(n + 3)
            .create()
            .map_err(|e| anyhow!("{e:?}"))
            .with_context(|| ctx("params!"))?;
        let params_notifier =
            params_ev.notifier_builder().create().map_err(|e| anyhow!("cannot create params notifier: {e:?}"))?;
        let params_svc = node
            .service_builder(&service_name(run_id, "params")?)
            .publish_subscribe::<[f64]>()
            .user_header::<ParamsHeader>()
            .enable_safe_overflow(false)
            .history_size(0)
            .subscriber_max_buffer_size(4)
            .subscriber_max_borrowed_samples(2)
            .max_publishers(1)
            .max_subscribers(n)
            .max_nodes(n + 3)
            .create_with_attributes(&attrs(&[(ATTR_WORKERS, n), (ATTR_MAX_PARAMS, max_params_len)])?)
            .map_err(|e| anyhow!("{e:?}"))
            .with_context(|| ctx("params"))?;
        let params_pub = params_svc
            .publisher_builder()
            .initial_max_slice_len(max_params_len)
            .allocation_strategy(AllocationStrategy::Static)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| anyhow!("cannot create params publisher: {e:?}"))?;
        Ok(Self {
            run_id: run_id.to_owned(),
            run_hash: fnv1a64(run_id.as_bytes()),
            cfg,
            n_workers,
            max_params_len,
            max_items,
            config_hash,
            version: version.to_owned(),
            worker_names: (0..n as u32).map(|w| worker_node_name(run_id, w)).collect(),
            workers_ready: false,
            shut_down: false,
            params_pub,
            params_notifier,
            batch_sub,
            batch_listener,
            poll: poll_budget("PIREWARD_MP_LEARNER_POLL_US", LEARNER_POLL),
            hello_sub,
            params_svc,
            params_ev,
            batch_svc,
            batch_ev,
            hello_svc,
            node,
        })
    }

    pub fn n_workers(&self) -> usize {
        self.n_workers
    }

    /// Handshake and start-up barrier: waits until every worker announced itself with the same
    /// binary version and config hash and has its params subscriber in place. On a mismatch the
    /// workers are told they were refused and the error names both values.
    pub fn wait_for_workers(&mut self, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        let mut hellos: Vec<Option<Hello>> = vec![None; self.n_workers];
        loop {
            while let Some(s) = self.hello_sub.receive().map_err(|e| anyhow!("hello receive failed: {e:?}"))? {
                let h = *s.payload();
                if h.run_id_hash != self.run_hash {
                    bail!("a worker of another run (run id hash {:#x}) joined run {:?}", h.run_id_hash, self.run_id);
                }
                let w = h.worker_id as usize;
                if w >= self.n_workers {
                    bail!(
                        "worker id {w} (pid {}) out of range: run {:?} has {} workers",
                        h.pid,
                        self.run_id,
                        self.n_workers
                    );
                }
                if let Some(prev) = &hellos[w] {
                    bail!("worker id {w} announced twice (pids {} and {})", prev.pid, h.pid);
                }
                hellos[w] = Some(h);
            }
            let subs = self.params_svc.dynamic_config().number_of_subscribers();
            if hellos.iter().all(Option::is_some) && subs >= self.n_workers {
                if subs > self.n_workers {
                    bail!(
                        "{subs} params subscribers for {} workers: a stray process uses run id {:?}",
                        self.n_workers,
                        self.run_id
                    );
                }
                break;
            }
            let now = Instant::now();
            if now >= deadline {
                let missing: Vec<String> =
                    hellos.iter().enumerate().filter(|(_, h)| h.is_none()).map(|(w, _)| w.to_string()).collect();
                bail!(
                    "handshake of run {:?}: worker(s) {} did not announce themselves within {timeout:?}",
                    self.run_id,
                    missing.join(", ")
                );
            }
            if !wait_notified(&self.batch_listener, LIVENESS_SLICE.min(deadline - now))? {
                let states = peer_states(&self.cfg, &self.worker_names)?;
                for (w, st) in states.iter().enumerate() {
                    if let Peer::Dead(pid) = st {
                        bail!("worker {w} (pid {pid}) died during the handshake");
                    }
                }
            }
        }

        let mut problems = Vec::new();
        for h in hellos.iter().flatten() {
            let wv = h.version_str();
            if h.config_hash != self.config_hash {
                problems.push(format!(
                    "worker {} (pid {}) has config hash {:#018x} but the learner has {:#018x}",
                    h.worker_id, h.pid, h.config_hash, self.config_hash
                ));
            }
            if wv != self.version {
                problems.push(format!(
                    "worker {} (pid {}) runs binary version {wv:?} but the learner runs {:?}",
                    h.worker_id, h.pid, self.version
                ));
            }
        }
        if !problems.is_empty() {
            let _ = self.send_control(KIND_REFUSED, 0);
            self.shut_down = true;
            bail!("handshake refused: {}", problems.join("; "));
        }
        self.workers_ready = true;
        Ok(())
    }

    fn send_control(&self, kind: u32, round: u64) -> Result<usize> {
        let mut s = self.params_pub.loan_slice_uninit(0).map_err(|e| anyhow!("loan failed: {e:?}"))?;
        *s.user_header_mut() = ParamsHeader {
            run_id_hash: self.run_hash,
            round,
            version: 0,
            config_hash: self.config_hash,
            kind,
            n_workers: self.n_workers as u32,
            sent_ns: mono_ns(),
        };
        let s = s.write_from_slice(&[]);
        let n = s.send().map_err(|e| anyhow!("send failed: {e:?}"))?;
        self.params_notifier.notify().map_err(|e| anyhow!("notify failed: {e:?}"))?;
        Ok(n)
    }

    /// Publishes parameters of `version` for `round`, copied straight into the shared-memory
    /// sample. Errors if any worker did not get them.
    pub fn publish_params(&mut self, round: u64, version: u64, params: &[f64]) -> Result<()> {
        self.publish_params_parts(round, version, &[params])
    }

    /// Like [`LearnerLink::publish_params`] for the concatenation of `parts`, each copied into
    /// the shared-memory sample in turn (no intermediate vector).
    pub fn publish_params_parts(&mut self, round: u64, version: u64, parts: &[&[f64]]) -> Result<()> {
        let len = parts.iter().map(|p| p.len()).sum();
        if !self.workers_ready {
            bail!("publish_params before wait_for_workers succeeded");
        }
        if len > self.max_params_len {
            bail!("round {round}: {len} parameters exceed the configured maximum {}", self.max_params_len);
        }
        let mut s = self
            .params_pub
            .loan_slice_uninit(len)
            .map_err(|e| anyhow!("round {round}: cannot loan params sample: {e:?}"))?;
        *s.user_header_mut() = ParamsHeader {
            run_id_hash: self.run_hash,
            round,
            version,
            config_hash: self.config_hash,
            kind: KIND_PARAMS,
            n_workers: self.n_workers as u32,
            sent_ns: 0,
        };
        let mut at = 0;
        for part in parts {
            for (dst, &x) in s.payload_mut()[at..at + part.len()].iter_mut().zip(part.iter()) {
                dst.write(x);
            }
            at += part.len();
        }
        // SAFETY: the loop above wrote all `len` elements (the parts' lengths sum to `len`).
        let mut s = unsafe { s.assume_init() };
        s.user_header_mut().sent_ns = mono_ns();
        let n = s.send().map_err(|e| anyhow!("round {round}: params send failed: {e:?}"))?;
        if n != self.n_workers {
            self.check_workers(round, &(0..self.n_workers).collect::<Vec<_>>())?;
            bail!("round {round}: params reached {n} of {} workers", self.n_workers);
        }
        self.params_notifier.notify().map_err(|e| anyhow!("round {round}: params notify failed: {e:?}"))?;
        Ok(())
    }

    /// Errors naming the first of `workers` that died or left.
    fn check_workers(&self, round: u64, workers: &[usize]) -> Result<()> {
        let states = peer_states(&self.cfg, &self.worker_names)?;
        for &w in workers {
            match states[w] {
                Peer::Alive => {}
                Peer::Dead(pid) => bail!("worker {w} (pid {pid}) died in round {round}"),
                Peer::Absent => bail!("worker {w} left the run in round {round}"),
            }
        }
        Ok(())
    }

    /// Waits for one batch of `round` from every worker and hands them to `f` in worker-id order
    /// while they are still in shared memory (no copy). Errors name the worker and the round if a
    /// worker died, left, sent something out of protocol, or sent nothing within `timeout`.
    pub fn collect_with(&mut self, round: u64, timeout: Duration, mut f: impl FnMut(&BatchHeader, &[T])) -> Result<()> {
        if !self.workers_ready {
            bail!("collect before wait_for_workers succeeded");
        }
        let deadline = Instant::now() + timeout;
        let mut slots: Vec<Option<Sample<Ipc, [T], BatchHeader>>> = (0..self.n_workers).map(|_| None).collect();
        let mut missing = self.n_workers;
        let mut last_check = Instant::now();
        loop {
            while let Some(s) =
                self.batch_sub.receive().map_err(|e| anyhow!("round {round}: batch receive failed: {e:?}"))?
            {
                let h = *s.user_header();
                let w = h.worker_id as usize;
                if h.run_id_hash != self.run_hash || w >= self.n_workers {
                    bail!("round {round}: batch from an unknown sender (worker id {w}, run hash {:#x})", h.run_id_hash);
                }
                if h.round != round {
                    bail!("worker {w} sent a batch for round {} while round {round} was collected", h.round);
                }
                if slots[w].is_some() {
                    bail!("worker {w} sent two batches in round {round}");
                }
                if h.env_start > h.env_end {
                    bail!("worker {w}, round {round}: env range {}..{} is reversed", h.env_start, h.env_end);
                }
                slots[w] = Some(s);
                missing -= 1;
            }
            if missing == 0 {
                break;
            }
            let pending: Vec<usize> = (0..self.n_workers).filter(|&w| slots[w].is_none()).collect();
            let now = Instant::now();
            if now >= deadline {
                self.check_workers(round, &pending)?;
                let list: Vec<String> = pending.iter().map(|w| w.to_string()).collect();
                bail!(
                    "round {round}: worker(s) {} sent no batch within {timeout:?} (alive but hung?)",
                    list.join(", ")
                );
            }
            if poll_briefly(self.poll.min(deadline - now), || self.batch_sub.has_samples().unwrap_or(false)) {
                drain(&self.batch_listener);
                continue;
            }
            let notified = wait_notified(&self.batch_listener, LIVENESS_SLICE.min(deadline - now))?;
            if !notified || last_check.elapsed() >= LIVENESS_SLICE {
                last_check = Instant::now();
                // A sample may have landed between the last receive and the check.
                if self.batch_sub.has_samples().unwrap_or(false) {
                    continue;
                }
                self.check_workers(round, &pending)?;
            }
        }
        for s in slots.iter().flatten() {
            f(s.user_header(), s.payload());
        }
        Ok(())
    }

    /// [`LearnerLink::collect_with`] copying each batch out: one [`Batch`] per worker, in
    /// worker-id order.
    pub fn collect(&mut self, round: u64, timeout: Duration) -> Result<Vec<Batch<T>>> {
        let mut out = Vec::with_capacity(self.n_workers);
        self.collect_with(round, timeout, |h, items| {
            out.push(Batch {
                worker_id: h.worker_id,
                env_start: h.env_start,
                env_end: h.env_end,
                items: items.to_vec(),
            })
        })?;
        Ok(out)
    }

    /// Tells every worker to exit (`recv_params` returns `None`) without waiting for them (a
    /// caller that owns the worker processes waits for those instead). Idempotent.
    pub fn request_shutdown(&mut self) -> Result<()> {
        if !self.shut_down {
            self.shut_down = true;
            self.send_control(KIND_SHUTDOWN, 0)?;
        }
        Ok(())
    }

    /// Tells every worker to exit (`recv_params` returns `None`) and waits up to `timeout` for
    /// them to disconnect. Dropping the link without calling this sends the message too, but does
    /// not wait.
    pub fn shutdown(mut self, timeout: Duration) -> Result<()> {
        self.shut_down = true;
        self.send_control(KIND_SHUTDOWN, 0)?;
        let deadline = Instant::now() + timeout;
        loop {
            // Wait for the worker nodes to be gone, not just their ports: a worker killed while
            // tearing down would otherwise leave a stale node behind.
            let states = peer_states(&self.cfg, &self.worker_names)?;
            let alive = states.iter().filter(|s| **s == Peer::Alive).count();
            if alive == 0 {
                return Ok(());
            }
            if Instant::now() >= deadline {
                bail!("{alive} worker(s) still running {timeout:?} after shutdown");
            }
            // Workers do not notify on exit; this is a bounded, low-rate poll at the very end.
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl<T: Transition> Drop for LearnerLink<T> {
    fn drop(&mut self) {
        if !self.shut_down {
            let _ = self.send_control(KIND_SHUTDOWN, 0);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Worker side
// ---------------------------------------------------------------------------------------------

/// A worker's end of a run. Not `Send`; create and use it on one thread.
pub struct WorkerLink<T: Transition> {
    run_id: String,
    run_hash: u64,
    cfg: Config,
    worker_id: u32,
    n_workers: usize,
    max_items: usize,
    config_hash: u64,
    version: String,
    learner_name: Vec<String>,
    current_round: Option<u64>,
    batch_pub: Publisher<Ipc, [T], BatchHeader>,
    batch_notifier: Notifier<Ipc>,
    hello_pub: Publisher<Ipc, Hello, ()>,
    params_listener: Listener<Ipc>,
    poll: Duration,
    /// How long before the params are due the sleep in `recv_params` ends (at least).
    margin: Duration,
    /// `CLOCK_MONOTONIC` when this worker's last batch went out, and the learner's send stamp
    /// of the params that followed.
    sent_at: Option<u64>,
    params_sent_ns: u64,
    /// The last 16 gaps between the two: the learner's update time (ring, `n_gaps` written).
    gaps: [Duration; 16],
    n_gaps: usize,
    params_sub: Subscriber<Ipc, [f64], ParamsHeader>,
    params_svc: PubSubFactory<Ipc, [f64], ParamsHeader>,
    params_ev: EventFactory<Ipc>,
    batch_svc: PubSubFactory<Ipc, [T], BatchHeader>,
    batch_ev: EventFactory<Ipc>,
    hello_svc: PubSubFactory<Ipc, Hello, ()>,
    node: Node<Ipc>,
}

/// Retries `open` while the service does not exist yet (the learner may still be creating it).
fn open_retry<R, E: Debug>(
    what: &str,
    deadline: Instant,
    retryable: impl Fn(&E) -> bool,
    mut open: impl FnMut() -> std::result::Result<R, E>,
) -> Result<R> {
    loop {
        match open() {
            Ok(r) => return Ok(r),
            Err(e) if retryable(&e) && Instant::now() < deadline => {
                // Start-up only: the learner creates its services within a few milliseconds.
                std::thread::sleep(Duration::from_millis(2));
            }
            Err(e) => bail!("cannot open service {what}: {e:?}"),
        }
    }
}

fn ps_retryable(e: &PublishSubscribeOpenError) -> bool {
    matches!(
        e,
        PublishSubscribeOpenError::DoesNotExist
            | PublishSubscribeOpenError::HangsInCreation
            | PublishSubscribeOpenError::ServiceInCorruptedState
            | PublishSubscribeOpenError::IsMarkedForDestruction
    )
}

fn ev_retryable(e: &EventOpenError) -> bool {
    matches!(
        e,
        EventOpenError::DoesNotExist
            | EventOpenError::HangsInCreation
            | EventOpenError::ServiceInCorruptedState
            | EventOpenError::IsMarkedForDestruction
    )
}

impl<T: Transition> WorkerLink<T> {
    /// Joins run `run_id` as worker `worker_id` and announces itself (handshake). Waits up to
    /// `open_timeout` for the learner to create the services.
    pub fn open(run_id: &str, worker_id: u32, config_hash: u64, open_timeout: Duration) -> Result<Self> {
        Self::open_with_version(run_id, worker_id, config_hash, open_timeout, &binary_version())
    }

    /// [`WorkerLink::open`] with an explicit version string for the handshake.
    pub fn open_with_version(
        run_id: &str,
        worker_id: u32,
        config_hash: u64,
        open_timeout: Duration,
        version: &str,
    ) -> Result<Self> {
        if version.len() > HELLO_VERSION_CAP {
            bail!("version string longer than {HELLO_VERSION_CAP} bytes: {version:?}");
        }
        let cfg = run_config(run_id)?;
        // The worker sleeps through the learner's update and must wake on time (`recv_params`);
        // Linux's default timer slack (50 µs) would make every such sleep late.
        // SAFETY: PR_SET_TIMERSLACK takes one integer argument and affects only this thread.
        unsafe {
            libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong);
        }
        let node = create_node(&cfg, &worker_node_name(run_id, worker_id))?;
        let deadline = Instant::now() + open_timeout;
        let ctx = |what: &str| format!("worker {worker_id}, run {run_id:?}: {what}");

        let params_name = service_name(run_id, "params")?;
        let params_svc = open_retry("params", deadline, ps_retryable, || {
            node.service_builder(&params_name)
                .publish_subscribe::<[f64]>()
                .user_header::<ParamsHeader>()
                .enable_safe_overflow(false)
                .open()
        })
        .with_context(|| ctx("joining"))?;
        let n_workers = attr_usize(params_svc.attributes(), ATTR_WORKERS)?;
        if worker_id as usize >= n_workers {
            bail!("worker id {worker_id} out of range: run {run_id:?} has {n_workers} workers");
        }
        let params_ev_name = service_name(run_id, "params!")?;
        let params_ev =
            open_retry("params!", deadline, ev_retryable, || node.service_builder(&params_ev_name).event().open())
                .with_context(|| ctx("joining"))?;
        let batch_name = service_name(run_id, "batches")?;
        let batch_svc = open_retry("batches", deadline, ps_retryable, || {
            node.service_builder(&batch_name)
                .publish_subscribe::<[T]>()
                .user_header::<BatchHeader>()
                .enable_safe_overflow(false)
                .open()
        })
        .with_context(|| ctx("joining (does the transition type match the learner's?)"))?;
        let max_items = attr_usize(batch_svc.attributes(), ATTR_MAX_ITEMS)?;
        let batch_ev_name = service_name(run_id, "batches!")?;
        let batch_ev =
            open_retry("batches!", deadline, ev_retryable, || node.service_builder(&batch_ev_name).event().open())
                .with_context(|| ctx("joining"))?;
        let hello_name = service_name(run_id, "hello")?;
        let hello_svc = open_retry("hello", deadline, ps_retryable, || {
            node.service_builder(&hello_name).publish_subscribe::<Hello>().enable_safe_overflow(false).open()
        })
        .with_context(|| ctx("joining"))?;

        let batch_pub = batch_svc
            .publisher_builder()
            .initial_max_slice_len(max_items)
            .allocation_strategy(AllocationStrategy::Static)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| anyhow!("cannot create batch publisher: {e:?}"))?;
        let batch_notifier =
            batch_ev.notifier_builder().create().map_err(|e| anyhow!("cannot create batch notifier: {e:?}"))?;
        let hello_pub = hello_svc
            .publisher_builder()
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| anyhow!("cannot create hello publisher: {e:?}"))?;
        let params_listener =
            params_ev.listener_builder().create().map_err(|e| anyhow!("cannot create params listener: {e:?}"))?;
        // Last port: once the learner sees this subscriber (and the hello), the worker is ready.
        let params_sub = params_svc
            .subscriber_builder()
            .buffer_size(4)
            .create()
            .map_err(|e| anyhow!("cannot create params subscriber: {e:?}"))?;

        let run_hash = fnv1a64(run_id.as_bytes());
        let mut hello = Hello {
            run_id_hash: run_hash,
            config_hash,
            worker_id,
            pid: std::process::id(),
            version_len: version.len() as u32,
            reserved: 0,
            version: [0; HELLO_VERSION_CAP],
        };
        hello.version[..version.len()].copy_from_slice(version.as_bytes());
        let n = hello_pub.send_copy(hello).map_err(|e| anyhow!("hello send failed: {e:?}"))?;
        if n != 1 {
            bail!("worker {worker_id}: the learner of run {run_id:?} did not receive the hello ({n} receivers)");
        }
        batch_notifier.notify().map_err(|e| anyhow!("notify failed: {e:?}"))?;

        Ok(Self {
            run_id: run_id.to_owned(),
            run_hash,
            cfg,
            worker_id,
            n_workers,
            max_items,
            config_hash,
            version: version.to_owned(),
            learner_name: vec![learner_node_name(run_id)],
            current_round: None,
            sent_at: None,
            params_sent_ns: 0,
            gaps: [Duration::ZERO; 16],
            n_gaps: 0,
            batch_pub,
            batch_notifier,
            hello_pub,
            params_listener,
            poll: poll_budget("PIREWARD_MP_WORKER_POLL_US", WORKER_POLL),
            margin: poll_budget("PIREWARD_MP_WORKER_MARGIN_US", PREDICT_MARGIN),
            params_sub,
            params_svc,
            params_ev,
            batch_svc,
            batch_ev,
            hello_svc,
            node,
        })
    }

    pub fn worker_id(&self) -> u32 {
        self.worker_id
    }

    pub fn n_workers(&self) -> usize {
        self.n_workers
    }

    /// Largest batch the learner accepts from one worker.
    pub fn max_transitions(&self) -> usize {
        self.max_items
    }

    fn check_learner(&self) -> Result<()> {
        if self.params_svc.dynamic_config().number_of_publishers() == 0 {
            bail!("worker {}: the learner of run {:?} has gone", self.worker_id, self.run_id);
        }
        match peer_states(&self.cfg, &self.learner_name)?[0] {
            Peer::Alive => Ok(()),
            Peer::Dead(pid) => {
                bail!("worker {}: the learner (pid {pid}) of run {:?} died", self.worker_id, self.run_id)
            }
            Peer::Absent => bail!("worker {}: the learner of run {:?} has gone", self.worker_id, self.run_id),
        }
    }

    /// The learner's expected time from this worker's batch to the next params: the shortest
    /// of the last 16 (zero before the first).
    pub fn expected_gap(&self) -> Duration {
        self.gaps[..self.n_gaps.min(16)].iter().min().copied().unwrap_or_default()
    }

    /// Waits for the next params sample and copies it into `params`. `Ok(Some((round, version)))`
    /// for parameters, `Ok(None)` when the learner shuts the run down. Errors if the learner died
    /// or left (noticed within about [`LIVENESS_SLICE`]), refused this worker at the handshake, or
    /// sent nothing within `timeout`.
    pub fn recv_params(&mut self, timeout: Duration, params: &mut Vec<f64>) -> Result<Option<(u64, u64)>> {
        let deadline = Instant::now() + timeout;
        // Sleep through most of the learner's usual update time (at most one liveness slice), so
        // that the poll that follows neither takes CPU from the learner nor starts long before
        // the params. A plain sleep: iceoryx2's timed wait overshoots by ~200 µs here.
        let sent = self.sent_at.take();
        if let Some(sent) = sent {
            // The shortest of the last 16 gaps: evaluations and episode ends make single rounds
            // long, and waking late costs more than polling a little longer.
            let gap = self.expected_gap();
            let early = gap.saturating_sub(self.margin.max(gap / 16));
            let since = Duration::from_nanos(mono_ns().saturating_sub(sent));
            let left = early.saturating_sub(since).min(timeout).min(LIVENESS_SLICE);
            if !left.is_zero() && !self.params_sub.has_samples().unwrap_or(false) {
                std::thread::sleep(left);
            }
        }
        let result = self.recv_params_until(deadline, timeout, params);
        if let (Ok(Some(_)), Some(sent)) = (&result, sent) {
            // The learner's own time between this batch and the params (its send stamp), not
            // when this worker noticed them: a late wake-up must not lengthen the estimate.
            self.gaps[self.n_gaps % 16] = Duration::from_nanos(self.params_sent_ns.saturating_sub(sent));
            self.n_gaps += 1;
        }
        result
    }

    fn recv_params_until(
        &mut self,
        deadline: Instant,
        timeout: Duration,
        params: &mut Vec<f64>,
    ) -> Result<Option<(u64, u64)>> {
        let mut last_check = Instant::now();
        loop {
            if let Some(s) = self.params_sub.receive().map_err(|e| anyhow!("params receive failed: {e:?}"))? {
                let h = *s.user_header();
                if h.run_id_hash != self.run_hash {
                    bail!("worker {}: params of another run (hash {:#x})", self.worker_id, h.run_id_hash);
                }
                match h.kind {
                    KIND_PARAMS => {
                        if h.config_hash != self.config_hash {
                            bail!("worker {}: learner config hash {:#018x} differs from the worker's {:#018x}", self.worker_id, h.config_hash, self.config_hash);
                        }
                        params.clear();
                        params.extend_from_slice(s.payload());
                        self.params_sent_ns = h.sent_ns;
                        self.current_round = Some(h.round);
                        return Ok(Some((h.round, h.version)));
                    }
                    KIND_SHUTDOWN => return Ok(None),
                    KIND_REFUSED => bail!(
                        "worker {}: the learner refused the handshake (learner config hash {:#018x}, this worker {:#018x}, this worker's version {:?}); see the learner's error",
                        self.worker_id,
                        h.config_hash,
                        self.config_hash,
                        self.version
                    ),
                    k => bail!("worker {}: unknown params kind {k}", self.worker_id),
                }
            }
            let now = Instant::now();
            if now >= deadline {
                self.check_learner()?;
                bail!("worker {}: no parameters from the learner within {timeout:?}", self.worker_id);
            }
            if poll_briefly(self.poll.min(deadline - now), || self.params_sub.has_samples().unwrap_or(false)) {
                drain(&self.params_listener);
                continue;
            }
            let notified = wait_notified(&self.params_listener, LIVENESS_SLICE.min(deadline - now))?;
            if !notified || last_check.elapsed() >= LIVENESS_SLICE {
                last_check = Instant::now();
                if self.params_sub.has_samples().unwrap_or(false) {
                    continue;
                }
                self.check_learner()?;
            }
        }
    }

    /// Sends this worker's batch for `round` (the round of the last params received).
    pub fn send_batch(&mut self, round: u64, env_start: u32, env_end: u32, items: &[T]) -> Result<()> {
        self.send_batch_with(round, env_start, env_end, items.len(), |i| items[i])
    }

    /// Like [`WorkerLink::send_batch`], but item `i` is produced by `f(i)` straight into shared
    /// memory.
    pub fn send_batch_with(
        &mut self,
        round: u64,
        env_start: u32,
        env_end: u32,
        len: usize,
        f: impl FnMut(usize) -> T,
    ) -> Result<()> {
        if self.current_round != Some(round) {
            bail!(
                "worker {}: batch for round {round} but the last params were for round {:?}",
                self.worker_id,
                self.current_round
            );
        }
        if len > self.max_items {
            bail!("worker {}, round {round}: {len} transitions exceed the maximum {}", self.worker_id, self.max_items);
        }
        let mut s = self
            .batch_pub
            .loan_slice_uninit(len)
            .map_err(|e| anyhow!("worker {}, round {round}: loan failed: {e:?}", self.worker_id))?;
        *s.user_header_mut() = BatchHeader {
            run_id_hash: self.run_hash,
            round,
            worker_id: self.worker_id,
            env_start,
            env_end,
            reserved: 0,
        };
        let s = s.write_from_fn(f);
        let n = s.send().map_err(|e| anyhow!("worker {}, round {round}: send failed: {e:?}", self.worker_id))?;
        if n != 1 {
            self.check_learner()?;
            bail!("worker {}, round {round}: the batch reached {n} learners instead of 1", self.worker_id);
        }
        self.current_round = None;
        self.batch_notifier.notify().map_err(|e| anyhow!("worker {}: notify failed: {e:?}", self.worker_id))?;
        self.sent_at = Some(mono_ns());
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Test helpers and benchmark (hidden subcommands of the `pireward` binary)
// ---------------------------------------------------------------------------------------------

/// Subcommands of the shared-memory transport, flattened into the `pireward` command.
#[derive(clap::Subcommand, Debug)]
pub enum ShmCommand {
    /// Measure one lockstep round and transition throughput over shared memory versus a
    /// Unix-domain socket with postcard serialisation.
    BenchShm {
        /// Print the results as JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Rounds per measurement.
        #[arg(long, default_value_t = 2000)]
        rounds: u64,
        /// Number of f64 parameters sent out per round.
        #[arg(long, default_value_t = 4096)]
        params_len: usize,
    },
    /// (test helper) Echo worker: answers every params sample with deterministic transitions.
    #[command(hide = true)]
    ShmEchoWorker(EchoWorkerArgs),
    /// (test helper) Echo learner: runs lockstep rounds and checks every batch.
    #[command(hide = true)]
    ShmEchoLearner(EchoLearnerArgs),
}

#[derive(clap::Args, Debug)]
pub struct EchoWorkerArgs {
    #[arg(long)]
    run_id: Option<String>,
    #[arg(long)]
    worker: u32,
    #[arg(long, default_value_t = 1)]
    config_hash: u64,
    /// Announce this version string instead of the binary's.
    #[arg(long)]
    fake_version: Option<String>,
    #[arg(long, default_value_t = 10_000)]
    open_timeout_ms: u64,
    /// Talk over this Unix-domain socket (postcard frames) instead of shared memory.
    #[arg(long)]
    uds: Option<std::path::PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct EchoLearnerArgs {
    #[arg(long)]
    run_id: String,
    #[arg(long)]
    workers: usize,
    #[arg(long, default_value_t = 100)]
    rounds: u64,
    /// Transitions per worker and round.
    #[arg(long, default_value_t = 16)]
    items: usize,
    #[arg(long, default_value_t = 64)]
    params_len: usize,
    #[arg(long, default_value_t = 1)]
    config_hash: u64,
    /// Sleep this long after each round (lets tests kill processes mid-run).
    #[arg(long, default_value_t = 0)]
    round_delay_ms: u64,
    #[arg(long, default_value_t = 10_000)]
    timeout_ms: u64,
}

/// The transition type of the echo worker and the benchmark (112 bytes, like a small control
/// problem: 4-dimensional state, scalar action).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize)]
#[repr(C)]
#[type_name("pireward::shm::EchoTransition")]
pub struct EchoTransition {
    pub env: u32,
    pub step: u32,
    pub round: u64,
    pub version: u64,
    pub obs: [f64; 4],
    pub action: f64,
    pub reward: f64,
    pub next_obs: [f64; 4],
    pub done: u64,
}

/// Parameters the echo learner sends: `params[0]` = transitions per worker, the rest depends on
/// round and index.
pub fn echo_params(round: u64, items: usize, len: usize) -> Vec<f64> {
    let mut p: Vec<f64> = (0..len.max(1)).map(|i| (round as f64) * 0.25 + (i as f64) * 1e-3).collect();
    p[0] = items as f64;
    p
}

/// The echo worker's answer: environments `worker*n .. (worker+1)*n`, one transition each.
pub fn echo_batch(worker: u32, params: &[f64]) -> (u32, u32, usize) {
    let n = params.first().copied().unwrap_or(0.0) as usize;
    let start = worker * n as u32;
    (start, start + n as u32, n)
}

/// Transition `j` of the echo worker's batch.
pub fn echo_item(worker: u32, round: u64, version: u64, params: &[f64], j: usize) -> EchoTransition {
    let n = params.first().copied().unwrap_or(0.0) as u32;
    let len = params.len();
    let obs: [f64; 4] = std::array::from_fn(|k| params[(1 + j * 4 + k) % len]);
    let action = obs[0] + obs[1] - obs[2] * 0.5 + obs[3];
    EchoTransition {
        env: worker * n + j as u32,
        step: round as u32,
        round,
        version,
        obs,
        action,
        reward: -(action * action) + version as f64,
        next_obs: std::array::from_fn(|k| obs[k] * 0.5 + round as f64),
        done: (round + j as u64) % 7,
    }
}

pub fn run_command(cmd: ShmCommand) -> Result<()> {
    match cmd {
        ShmCommand::BenchShm { json, rounds, params_len } => bench::run(json, rounds, params_len),
        ShmCommand::ShmEchoWorker(a) => echo_worker(a),
        ShmCommand::ShmEchoLearner(a) => echo_learner(a),
    }
}

fn echo_worker(a: EchoWorkerArgs) -> Result<()> {
    if let Some(path) = &a.uds {
        return bench::uds_worker(path, a.worker);
    }
    let run_id = a.run_id.as_deref().ok_or_else(|| anyhow!("--run-id is required without --uds"))?;
    let version = a.fake_version.clone().unwrap_or_else(binary_version);
    let mut link = WorkerLink::<EchoTransition>::open_with_version(
        run_id,
        a.worker,
        a.config_hash,
        Duration::from_millis(a.open_timeout_ms),
        &version,
    )?;
    let mut params = Vec::new();
    while let Some((round, version)) = link.recv_params(Duration::from_secs(3600), &mut params)? {
        let (s, e, n) = echo_batch(a.worker, &params);
        let w = a.worker;
        link.send_batch_with(round, s, e, n, |j| echo_item(w, round, version, &params, j))?;
    }
    Ok(())
}

fn echo_learner(a: EchoLearnerArgs) -> Result<()> {
    use std::io::Write;
    let mut link = LearnerLink::<EchoTransition>::create(&a.run_id, a.workers, a.params_len, a.items, a.config_hash)?;
    let timeout = Duration::from_millis(a.timeout_ms);
    link.wait_for_workers(timeout)?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "ready")?;
    out.flush()?;
    let mut checksum = 0u64;
    for round in 0..a.rounds {
        let version = round + 1;
        let params = echo_params(round, a.items, a.params_len);
        link.publish_params(round, version, &params)?;
        let batches = link.collect(round, timeout)?;
        if batches.len() != a.workers {
            bail!("round {round}: {} batches for {} workers", batches.len(), a.workers);
        }
        for (w, b) in batches.iter().enumerate() {
            let (s, e, n) = echo_batch(w as u32, &params);
            let expected: Vec<EchoTransition> =
                (0..n).map(|j| echo_item(w as u32, round, version, &params, j)).collect();
            if b.worker_id != w as u32 || b.env_start != s || b.env_end != e || b.items != expected {
                bail!("round {round}: batch {w} differs from the expected echo: {:?}", b.items.first());
            }
            for it in &b.items {
                checksum = checksum.wrapping_mul(31).wrapping_add(it.reward.to_bits() ^ it.env as u64);
            }
        }
        writeln!(out, "round {round} ok")?;
        out.flush()?;
        if a.round_delay_ms > 0 {
            std::thread::sleep(Duration::from_millis(a.round_delay_ms));
        }
    }
    link.shutdown(Duration::from_secs(5))?;
    remove_run_leftovers(&a.run_id)?;
    writeln!(out, "done rounds={} checksum={checksum:016x}", a.rounds)?;
    Ok(())
}

mod bench {
    use super::*;
    use std::io::{Read, Write};
    use std::os::unix::net::{UnixListener, UnixStream};
    use std::process::{Child, Command, Stdio};

    #[derive(serde::Serialize, serde::Deserialize)]
    struct UdsParams {
        kind: u32,
        round: u64,
        version: u64,
        params: Vec<f64>,
    }

    #[derive(serde::Serialize, serde::Deserialize)]
    struct UdsBatch {
        worker_id: u32,
        round: u64,
        env_start: u32,
        env_end: u32,
        items: Vec<EchoTransition>,
    }

    fn write_frame(s: &mut UnixStream, buf: &mut Vec<u8>, v: &impl serde::Serialize) -> Result<()> {
        buf.clear();
        buf.extend_from_slice(&[0; 4]);
        let mut buf2 = std::mem::take(buf);
        buf2 = postcard::to_extend(v, buf2)?;
        let n = (buf2.len() - 4) as u32;
        buf2[..4].copy_from_slice(&n.to_le_bytes());
        s.write_all(&buf2)?;
        *buf = buf2;
        Ok(())
    }

    fn read_frame<'a, T: serde::Deserialize<'a>>(s: &mut UnixStream, buf: &'a mut Vec<u8>) -> Result<T> {
        let mut len = [0u8; 4];
        s.read_exact(&mut len)?;
        buf.resize(u32::from_le_bytes(len) as usize, 0);
        s.read_exact(buf)?;
        Ok(postcard::from_bytes(buf)?)
    }

    pub(super) fn uds_worker(path: &std::path::Path, worker: u32) -> Result<()> {
        let mut s = UnixStream::connect(path).with_context(|| format!("connect {}", path.display()))?;
        let mut rbuf = Vec::new();
        let mut wbuf = Vec::new();
        loop {
            let p: UdsParams = read_frame(&mut s, &mut rbuf)?;
            if p.kind != KIND_PARAMS {
                return Ok(());
            }
            let (env_start, env_end, n) = echo_batch(worker, &p.params);
            let items = (0..n).map(|j| echo_item(worker, p.round, p.version, &p.params, j)).collect();
            let b = UdsBatch { worker_id: worker, round: p.round, env_start, env_end, items };
            write_frame(&mut s, &mut wbuf, &b)?;
        }
    }

    struct KillOnDrop(Child);
    impl Drop for KillOnDrop {
        fn drop(&mut self) {
            // Give the worker time to tear down its node (a kill mid-teardown leaves stale files).
            let t = Instant::now();
            while let Ok(None) = self.0.try_wait() {
                if t.elapsed() > Duration::from_secs(2) {
                    let _ = self.0.kill();
                    break;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            let _ = self.0.wait();
        }
    }

    fn spawn_worker(args: &[&str]) -> Result<KillOnDrop> {
        let exe = std::env::current_exe()?;
        let child = Command::new(exe)
            .arg("shm-echo-worker")
            .args(args)
            .stdin(Stdio::null())
            .spawn()
            .context("cannot spawn the echo worker")?;
        Ok(KillOnDrop(child))
    }

    fn median(v: &mut [f64]) -> f64 {
        v.sort_by(|a, b| a.total_cmp(b));
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            (v[n / 2 - 1] + v[n / 2]) / 2.0
        }
    }

    #[derive(serde::Serialize)]
    struct Row {
        transport: &'static str,
        batch: usize,
        params_len: usize,
        rounds: u64,
        median_round_us: f64,
        p90_round_us: f64,
        transitions_per_s: f64,
        bytes_per_round: usize,
    }

    fn row(transport: &'static str, batch: usize, params_len: usize, mut us: Vec<f64>) -> Row {
        let rounds = us.len() as u64;
        let med = median(&mut us);
        let p90 = us[(us.len() * 9 / 10).min(us.len() - 1)];
        Row {
            transport,
            batch,
            params_len,
            rounds,
            median_round_us: med,
            p90_round_us: p90,
            transitions_per_s: batch as f64 / (med * 1e-6),
            bytes_per_round: params_len * 8 + batch * std::mem::size_of::<EchoTransition>(),
        }
    }

    fn bench_shm(run_id: &str, batch: usize, params_len: usize, rounds: u64) -> Result<Vec<f64>> {
        let mut link = LearnerLink::<EchoTransition>::create(run_id, 1, params_len, batch, 1)?;
        let _w = spawn_worker(&["--run-id", run_id, "--worker", "0"])?;
        link.wait_for_workers(Duration::from_secs(20))?;
        let params = echo_params(0, batch, params_len);
        let warm = rounds / 10 + 10;
        let mut us = Vec::with_capacity(rounds as usize);
        let mut sink = 0.0;
        for round in 0..warm + rounds {
            let t = Instant::now();
            link.publish_params(round, round, &params)?;
            link.collect_with(round, Duration::from_secs(10), |_, items| {
                // Touch every transition once, as the UDS side does by deserialising.
                for it in items {
                    sink += it.reward;
                }
            })?;
            if round >= warm {
                us.push(t.elapsed().as_secs_f64() * 1e6);
            }
        }
        std::hint::black_box(sink);
        link.shutdown(Duration::from_secs(5))?;
        drop(_w);
        remove_run_leftovers(run_id)?;
        Ok(us)
    }

    fn bench_uds(path: &std::path::Path, batch: usize, params_len: usize, rounds: u64) -> Result<Vec<f64>> {
        let _ = std::fs::remove_file(path);
        let listener = UnixListener::bind(path)?;
        let ps = path.to_str().ok_or_else(|| anyhow!("non-UTF-8 socket path"))?;
        let _w = spawn_worker(&["--uds", ps, "--worker", "0"])?;
        let (mut s, _) = listener.accept()?;
        let params = echo_params(0, batch, params_len);
        let mut wbuf = Vec::new();
        let mut rbuf = Vec::new();
        let warm = rounds / 10 + 10;
        let mut us = Vec::with_capacity(rounds as usize);
        let mut sink = 0.0;
        for round in 0..warm + rounds {
            let t = Instant::now();
            let msg = UdsParams { kind: KIND_PARAMS, round, version: round, params: params.clone() };
            write_frame(&mut s, &mut wbuf, &msg)?;
            let b: UdsBatch = read_frame(&mut s, &mut rbuf)?;
            if b.items.len() != batch || b.round != round {
                bail!("uds: bad batch in round {round}");
            }
            for it in &b.items {
                sink += it.reward;
            }
            if round >= warm {
                us.push(t.elapsed().as_secs_f64() * 1e6);
            }
        }
        std::hint::black_box(sink);
        write_frame(&mut s, &mut wbuf, &UdsParams { kind: KIND_SHUTDOWN, round: 0, version: 0, params: vec![] })?;
        drop(s);
        let _ = std::fs::remove_file(path);
        Ok(us)
    }

    pub(super) fn run(json: bool, rounds: u64, params_len: usize) -> Result<()> {
        let pid = std::process::id();
        let mut rows = Vec::new();
        for (i, &batch) in [1usize, 64, 4096].iter().enumerate() {
            // Fewer rounds for the big batch keeps the run short without losing the median.
            let r = if batch >= 4096 { (rounds / 4).max(50) } else { rounds };
            let us = bench_shm(&format!("bench{pid}x{i}"), batch, params_len, r)?;
            rows.push(row("shm (iceoryx2)", batch, params_len, us));
            let path = std::env::temp_dir().join(format!("pireward-bench-{pid}-{i}.sock"));
            let us = bench_uds(&path, batch, params_len, r)?;
            rows.push(row("uds + postcard", batch, params_len, us));
        }
        if json {
            println!("{}", serde_json::to_string_pretty(&rows)?);
        } else {
            println!(
                "{:<16} {:>6} {:>7} {:>7} {:>12} {:>12} {:>16} {:>10}",
                "transport", "batch", "params", "rounds", "median µs", "p90 µs", "transitions/s", "bytes"
            );
            for r in &rows {
                println!(
                    "{:<16} {:>6} {:>7} {:>7} {:>12.1} {:>12.1} {:>16.0} {:>10}",
                    r.transport,
                    r.batch,
                    r.params_len,
                    r.rounds,
                    r.median_round_us,
                    r.p90_round_us,
                    r.transitions_per_s,
                    r.bytes_per_round
                );
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_ids_are_checked() {
        assert!(check_run_id("p123-s7-0").is_ok());
        assert!(check_run_id("").is_err());
        assert!(check_run_id("a_b").is_err()); // '_' would make one prefix a prefix of another
        assert!(check_run_id("a/b").is_err());
        assert!(check_run_id(&"x".repeat(MAX_RUN_ID_LEN + 1)).is_err());
        // Longest root + prefix + event socket name stays well inside a Unix socket path.
        let longest = IOX_ROOT.len() + "pw_".len() + MAX_RUN_ID_LEN + 1 + 30 + ".event".len();
        assert!(longest < 108, "{longest}");
    }

    /// Learner and worker in one process, one thread each (ports are not `Send`, so each thread
    /// builds its own link).
    #[test]
    fn in_process_round_trip() {
        let run = format!("u{}-inproc", std::process::id());
        let mut learner = LearnerLink::<EchoTransition>::create(&run, 1, 8, 3, 7).unwrap();
        let r2 = run.clone();
        let worker = std::thread::spawn(move || {
            let mut link = WorkerLink::<EchoTransition>::open(&r2, 0, 7, Duration::from_secs(5)).unwrap();
            let mut p = Vec::new();
            let mut rounds = 0;
            while let Some((round, version)) = link.recv_params(Duration::from_secs(5), &mut p).unwrap() {
                let (s, e, n) = echo_batch(0, &p);
                link.send_batch_with(round, s, e, n, |j| echo_item(0, round, version, &p, j)).unwrap();
                rounds += 1;
            }
            rounds
        });
        learner.wait_for_workers(Duration::from_secs(5)).unwrap();
        for round in 0..10 {
            let params = echo_params(round, 3, 8);
            learner.publish_params(round, round + 1, &params).unwrap();
            let b = learner.collect(round, Duration::from_secs(5)).unwrap();
            assert_eq!(b.len(), 1);
            assert_eq!((b[0].worker_id, b[0].env_start, b[0].env_end), (0, 0, 3));
            let expect: Vec<_> = (0..3).map(|j| echo_item(0, round, round + 1, &params, j)).collect();
            assert_eq!(b[0].items, expect);
        }
        assert!(learner.publish_params(10, 11, &[0.0; 9]).is_err(), "too many params accepted");
        learner.shutdown(Duration::from_secs(5)).unwrap();
        assert_eq!(worker.join().unwrap(), 10);
        assert!(remove_run_leftovers(&run).unwrap());
    }

    #[test]
    fn poll_stops_when_ready_or_after_its_budget() {
        let mut calls = 0;
        assert!(!poll_briefly(Duration::ZERO, || true), "a zero budget never polls");
        assert!(poll_briefly(Duration::from_secs(5), || {
            calls += 1;
            calls == 100
        }));
        assert_eq!(calls, 100);
        let t = Instant::now();
        assert!(!poll_briefly(Duration::from_millis(3), || false));
        let took = t.elapsed();
        assert!(took >= Duration::from_millis(3) && took < Duration::from_millis(200), "{took:?}");
    }

    /// Params published in parts arrive as their concatenation, and the worker learns the
    /// learner's update time from the send stamps (here a 4 ms "update" between rounds), not
    /// from when it happened to notice the params.
    #[test]
    fn parts_concatenate_and_the_worker_learns_the_update_time() {
        let run = format!("u{}-parts", std::process::id());
        let mut learner = LearnerLink::<EchoTransition>::create(&run, 1, 16, 3, 7).unwrap();
        let r2 = run.clone();
        let worker = std::thread::spawn(move || {
            let mut link = WorkerLink::<EchoTransition>::open(&r2, 0, 7, Duration::from_secs(5)).unwrap();
            let mut p = Vec::new();
            let mut got = Vec::new();
            while let Some((round, version)) = link.recv_params(Duration::from_secs(5), &mut p).unwrap() {
                got.push(p.clone());
                let (s, e, n) = echo_batch(0, &p);
                link.send_batch_with(round, s, e, n, |j| echo_item(0, round, version, &p, j)).unwrap();
            }
            (got, link.expected_gap())
        });
        learner.wait_for_workers(Duration::from_secs(5)).unwrap();
        let mut sent = Vec::new();
        for round in 0..12 {
            let params = echo_params(round, 3, 11);
            learner.publish_params_parts(round, round, &[&params[..2], &[], &params[2..]]).unwrap();
            learner.collect(round, Duration::from_secs(5)).unwrap();
            sent.push(params);
            std::thread::sleep(Duration::from_millis(4));
        }
        learner.shutdown(Duration::from_secs(5)).unwrap();
        let (got, gap) = worker.join().unwrap();
        assert_eq!(got, sent);
        assert!(gap >= Duration::from_millis(4) && gap < Duration::from_millis(100), "expected gap {gap:?}");
        assert!(remove_run_leftovers(&run).unwrap());
    }
}
