//! Shared-memory transport for multi-process training (iceoryx2 `=0.10.0`).
//!
//! One learner process and `n` worker processes run lockstep rounds (docs/spec.md §9): the learner
//! publishes the round's command and the actor parameters of version `k`
//! ([`LearnerLink::publish_round`]), every worker receives them ([`WorkerLink::recv_round`]),
//! steps its environments and answers with exactly one batch of records
//! ([`WorkerLink::send_batch_with`]), and the learner takes the batches in worker-id order while
//! they are still in shared memory ([`LearnerLink::collect_with`]).
//!
//! This module is the transport only and the only one that names iceoryx2. What a round command
//! and a record are is its user's business: `C` and `T` of [`LearnerLink<C, T>`] are plain
//! `#[repr(C)]` records that implement [`Plain`]; the transport wraps them for iceoryx2
//! ([`Wire`]). The multi-process trainer (`mp`) and the echo tools (`shm_tools`) are its users.
//!
//! # Services of one run
//! Everything lives under the iceoryx2 root [`IOX_ROOT`] with the file prefix `pw_<run id>_`, so two
//! runs on one machine never see each other's nodes or services:
//!
//! | service                  | pattern  | direction        | payload / header                      |
//! |--------------------------|----------|------------------|---------------------------------------|
//! | `pireward/<run>/params`  | pub-sub  | learner → all    | `[f64]` / `ParamsHeader<C>`           |
//! | `pireward/<run>/params!` | event    | learner → all    | wakes workers after a params sample   |
//! | `pireward/<run>/state`   | pub-sub  | learner → all    | `[T]` / `StateHeader` (see below)     |
//! | `pireward/<run>/batches` | pub-sub  | workers → learner| `[T]` / [`BatchHeader`]               |
//! | `pireward/<run>/batches!`| event    | workers → learner| wakes the learner (batches and hellos)|
//! | `pireward/<run>/hello`   | pub-sub  | workers → learner| [`Hello`] (handshake)                 |
//!
//! A params sample carries the transport's fields (run, round, version, config hash, kind, send
//! stamp), the user's round command `C` and, as payload, the parameters and nothing else. Records
//! the workers need once (`mp`: the environment snapshots of the first round) go out on `state`
//! just before the params sample that announces their number; a worker takes them with it.
//!
//! # No silent loss
//! Every pub-sub service has `enable_safe_overflow(false)` and the publishers use
//! [`BackpressureStrategy::DiscardData`], so a full buffer never overwrites a sample and never
//! blocks; instead `send()` reports fewer receivers, which is turned into an error. Buffers are
//! sized for the lockstep protocol (at most one params sample plus one shutdown sample in flight
//! per worker, at most one state sample and one batch per worker per round).
//!
//! # Liveness
//! Every wait is a listener `timed_wait` in slices of [`LIVENESS_SLICE`]; after each slice that
//! ended without a notification the waiting side looks at its peers: `Node::list` (a crashed
//! process is reported `Dead`; its stale resources are removed on the spot) and the peer's port
//! counts (a peer that exited cleanly is not "dead", it is gone). A crashed worker therefore
//! turns the learner's `collect_with` into an error naming the worker and round within about 100 ms,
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
const ATTR_MAX_STATE: &str = "pireward.max_state_items";

/// A record the transport may carry between processes: a round command (`C`) or an item of a
/// batch or of the state (`T`).
///
/// # Safety
/// The implementor guarantees what iceoryx2's `ZeroCopySend` asks of a type that another process
/// reads in place: `#[repr(C)]`; fields of integers, floats and arrays of them only, so no
/// pointers, references or handles that mean nothing in another address space; and, because a
/// peer process may hand over any bytes, every bit pattern is a valid value (no `bool`, `char`,
/// enum or reference fields).
pub unsafe trait Plain: Copy + Debug + Default + 'static {
    /// The name iceoryx2 compares when a worker opens the learner's service; fixed, so it does
    /// not depend on module paths.
    const TYPE_NAME: &'static str;
}

/// A [`Plain`] record as iceoryx2 sees it. `repr(transparent)`: same layout as `T`, so a slice of
/// `Wire<T>` is a slice of `T` ([`unwire`]).
#[derive(Debug, Default, Clone, Copy)]
#[repr(transparent)]
struct Wire<T>(T);

// SAFETY: `T: Plain` promises the `ZeroCopySend` requirements for `T` (self-contained, `repr(C)`,
// every bit pattern valid), and `Wire<T>` has exactly `T`'s layout. The type name is `T`'s
// fixed name, so both ends agree on it whatever the module layout.
unsafe impl<T: Plain> ZeroCopySend for Wire<T> {
    unsafe fn type_name() -> &'static str {
        T::TYPE_NAME
    }
}

/// The records of a received sample without their wrapper.
fn unwire<T>(items: &[Wire<T>]) -> &[T] {
    // SAFETY: `Wire<T>` is `repr(transparent)` over `T`, so the slices have the same layout and
    // length; the lifetime is carried over unchanged.
    unsafe { std::slice::from_raw_parts(items.as_ptr().cast::<T>(), items.len()) }
}

/// User header of a params sample (learner → workers). Its type name is fixed whatever `C` is:
/// iceoryx2 still compares the header's size and alignment, and the handshake makes sure both
/// ends run the same binary before a worker reads any command.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("pireward::shm::ParamsHeader")]
struct ParamsHeader<C: Plain> {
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
    /// Records sent on the `state` service just before this sample (0: none).
    pub n_state: u64,
    /// The user's command for this round (`Default` in control samples).
    pub command: Wire<C>,
}

/// User header of a state sample (learner → workers).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("pireward::shm::StateHeader")]
struct StateHeader {
    pub run_id_hash: u64,
    /// The round of the params sample that follows.
    pub round: u64,
}

/// What a worker receives at the start of a round.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoundStart<C> {
    pub round: u64,
    /// Version of the parameters.
    pub version: u64,
    pub command: C,
}

/// How much one run's samples may hold; the shared memory is sized for it once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capacity {
    /// Parameters per params sample.
    pub params: usize,
    /// Records per batch (one worker, one round).
    pub batch: usize,
    /// Records per state sample.
    pub state: usize,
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

type Ipc = ipc::Service;
/// A worker's batch as the learner holds it, still in shared memory.
type BatchSample<T> = Sample<Ipc, [Wire<T>], BatchHeader>;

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

/// The services of one run and the node that created or opened them: a link holds them for its
/// whole life (its ports need them), only `params` is looked at (its port counts).
struct RunServices<C: Plain, T: Plain> {
    params: PubSubFactory<Ipc, [f64], ParamsHeader<C>>,
    _params_ev: EventFactory<Ipc>,
    _state: PubSubFactory<Ipc, [Wire<T>], StateHeader>,
    _batches: PubSubFactory<Ipc, [Wire<T>], BatchHeader>,
    _batches_ev: EventFactory<Ipc>,
    _hello: PubSubFactory<Ipc, Hello, ()>,
    // Last: the services go before their node.
    _node: Node<Ipc>,
}

// ---------------------------------------------------------------------------------------------
// Learner side
// ---------------------------------------------------------------------------------------------

/// The learner's end of a run: creates all services, owns the params publisher and the batch
/// subscriber. Not `Send` (iceoryx2 `ipc` ports are not): create and use it on one thread.
pub struct LearnerLink<C: Plain, T: Plain> {
    run_id: String,
    run_hash: u64,
    cfg: Config,
    n_workers: usize,
    cap: Capacity,
    config_hash: u64,
    version: String,
    worker_names: Vec<String>,
    workers_ready: bool,
    shut_down: bool,
    // ports before services before node
    params_pub: Publisher<Ipc, [f64], ParamsHeader<C>>,
    params_notifier: Notifier<Ipc>,
    state_pub: Publisher<Ipc, [Wire<T>], StateHeader>,
    batch_sub: Subscriber<Ipc, [Wire<T>], BatchHeader>,
    batch_listener: Listener<Ipc>,
    poll: Duration,
    hello_sub: Subscriber<Ipc, Hello, ()>,
    // Declared last, so dropped after the ports.
    svc: RunServices<C, T>,
}

impl<C: Plain, T: Plain> LearnerLink<C, T> {
    /// Creates the services of run `run_id` for `n_workers` workers, with shared memory for
    /// samples of `cap`, and announces `config_hash` and this binary's version for the handshake.
    /// Fails if a live run with the same id exists.
    pub fn create(run_id: &str, n_workers: usize, cap: Capacity, config_hash: u64) -> Result<Self> {
        if n_workers == 0 || n_workers > u32::MAX as usize {
            bail!("need at least one worker, got {n_workers}");
        }
        let version = binary_version();
        let cap = Capacity { params: cap.params.max(1), batch: cap.batch.max(1), state: cap.state.max(1) };
        let (max_params_len, max_items) = (cap.params, cap.batch);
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
            .publish_subscribe::<[Wire<T>]>()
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
        let state_svc = node
            .service_builder(&service_name(run_id, "state")?)
            .publish_subscribe::<[Wire<T>]>()
            .user_header::<StateHeader>()
            .enable_safe_overflow(false)
            .history_size(0)
            .subscriber_max_buffer_size(2)
            .subscriber_max_borrowed_samples(1)
            .max_publishers(1)
            .max_subscribers(n)
            .max_nodes(n + 3)
            .create_with_attributes(&attrs(&[(ATTR_MAX_STATE, cap.state)])?)
            .map_err(|e| anyhow!("{e:?}"))
            .with_context(|| ctx("state"))?;
        let state_pub = state_svc
            .publisher_builder()
            .initial_max_slice_len(cap.state)
            .allocation_strategy(AllocationStrategy::Static)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| anyhow!("cannot create state publisher: {e:?}"))?;
        let params_svc = node
            .service_builder(&service_name(run_id, "params")?)
            .publish_subscribe::<[f64]>()
            .user_header::<ParamsHeader<C>>()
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
            cap,
            config_hash,
            version,
            worker_names: (0..n as u32).map(|w| worker_node_name(run_id, w)).collect(),
            workers_ready: false,
            shut_down: false,
            params_pub,
            params_notifier,
            state_pub,
            batch_sub,
            batch_listener,
            poll: poll_budget("PIREWARD_MP_LEARNER_POLL_US", LEARNER_POLL),
            hello_sub,
            svc: RunServices {
                params: params_svc,
                _params_ev: params_ev,
                _state: state_svc,
                _batches: batch_svc,
                _batches_ev: batch_ev,
                _hello: hello_svc,
                _node: node,
            },
        })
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
            let subs = self.svc.params.dynamic_config().number_of_subscribers();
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
            n_state: 0,
            command: Wire::default(),
        };
        let s = s.write_from_slice(&[]);
        let n = s.send().map_err(|e| anyhow!("send failed: {e:?}"))?;
        self.params_notifier.notify().map_err(|e| anyhow!("notify failed: {e:?}"))?;
        Ok(n)
    }

    /// Starts `round`: sends `state` (if not empty) to every worker, then `command` with the
    /// parameters of `version`, the concatenation of `params`, each part copied straight into
    /// the shared-memory sample. Errors if any worker did not get them.
    pub fn publish_round(
        &mut self,
        round: u64,
        version: u64,
        command: &C,
        params: &[&[f64]],
        state: &[T],
    ) -> Result<()> {
        let len = params.iter().map(|p| p.len()).sum();
        if !self.workers_ready {
            bail!("publish_round before wait_for_workers succeeded");
        }
        if len > self.cap.params {
            bail!("round {round}: {len} parameters exceed the configured maximum {}", self.cap.params);
        }
        if state.len() > self.cap.state {
            bail!("round {round}: {} state records exceed the configured maximum {}", state.len(), self.cap.state);
        }
        if !state.is_empty() {
            let mut s = self
                .state_pub
                .loan_slice_uninit(state.len())
                .map_err(|e| anyhow!("round {round}: cannot loan state sample: {e:?}"))?;
            *s.user_header_mut() = StateHeader { run_id_hash: self.run_hash, round };
            let s = s.write_from_fn(|i| Wire(state[i]));
            let n = s.send().map_err(|e| anyhow!("round {round}: state send failed: {e:?}"))?;
            if n != self.n_workers {
                self.check_workers(round, &(0..self.n_workers).collect::<Vec<_>>())?;
                bail!("round {round}: the state reached {n} of {} workers", self.n_workers);
            }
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
            n_state: state.len() as u64,
            command: Wire(*command),
        };
        let mut at = 0;
        for part in params {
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
        let mut slots: Vec<Option<BatchSample<T>>> = (0..self.n_workers).map(|_| None).collect();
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
            f(s.user_header(), unwire(s.payload()));
        }
        Ok(())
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

impl<C: Plain, T: Plain> Drop for LearnerLink<C, T> {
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
pub struct WorkerLink<C: Plain, T: Plain> {
    run_id: String,
    run_hash: u64,
    cfg: Config,
    worker_id: u32,
    max_items: usize,
    config_hash: u64,
    version: String,
    learner_name: Vec<String>,
    current_round: Option<u64>,
    batch_pub: Publisher<Ipc, [Wire<T>], BatchHeader>,
    batch_notifier: Notifier<Ipc>,
    _hello_pub: Publisher<Ipc, Hello, ()>,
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
    params_sub: Subscriber<Ipc, [f64], ParamsHeader<C>>,
    state_sub: Subscriber<Ipc, [Wire<T>], StateHeader>,
    // Declared last, so dropped after the ports.
    svc: RunServices<C, T>,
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

/// Opens the learner's service `what` of records `T` with header `H`.
fn open_records<T: Plain, H: Debug + ZeroCopySend>(
    node: &Node<Ipc>,
    run_id: &str,
    what: &str,
    deadline: Instant,
) -> Result<PubSubFactory<Ipc, [Wire<T>], H>> {
    let name = service_name(run_id, what)?;
    open_retry(what, deadline, ps_retryable, || {
        node.service_builder(&name)
            .publish_subscribe::<[Wire<T>]>()
            .user_header::<H>()
            .enable_safe_overflow(false)
            .open()
    })
    .context("does the record type match the learner's?")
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

impl<C: Plain, T: Plain> WorkerLink<C, T> {
    /// Joins run `run_id` as worker `worker_id` and announces itself with `config_hash` and
    /// `version` (normally [`binary_version`]) for the handshake. Waits up to `open_timeout` for
    /// the learner to create the services.
    pub fn open(run_id: &str, worker_id: u32, config_hash: u64, open_timeout: Duration, version: &str) -> Result<Self> {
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
                .user_header::<ParamsHeader<C>>()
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
        let state_svc =
            open_records::<T, StateHeader>(&node, run_id, "state", deadline).with_context(|| ctx("joining"))?;
        let batch_svc =
            open_records::<T, BatchHeader>(&node, run_id, "batches", deadline).with_context(|| ctx("joining"))?;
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
        let state_sub = state_svc
            .subscriber_builder()
            .buffer_size(2)
            .create()
            .map_err(|e| anyhow!("cannot create state subscriber: {e:?}"))?;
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
            _hello_pub: hello_pub,
            params_listener,
            poll: poll_budget("PIREWARD_MP_WORKER_POLL_US", WORKER_POLL),
            margin: poll_budget("PIREWARD_MP_WORKER_MARGIN_US", PREDICT_MARGIN),
            params_sub,
            state_sub,
            svc: RunServices {
                params: params_svc,
                _params_ev: params_ev,
                _state: state_svc,
                _batches: batch_svc,
                _batches_ev: batch_ev,
                _hello: hello_svc,
                _node: node,
            },
        })
    }

    fn check_learner(&self) -> Result<()> {
        if self.svc.params.dynamic_config().number_of_publishers() == 0 {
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

    /// Waits for the start of the next round: copies its parameters into `params` and the state
    /// records sent with it into `state` (left empty when none were). `Ok(Some(..))` with the
    /// round, version and command, `Ok(None)` when the learner shuts the run down. Errors if the
    /// learner died or left (noticed within about [`LIVENESS_SLICE`]), refused this worker at the
    /// handshake, or sent nothing within `timeout`.
    pub fn recv_round(
        &mut self,
        timeout: Duration,
        params: &mut Vec<f64>,
        state: &mut Vec<T>,
    ) -> Result<Option<RoundStart<C>>> {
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
        let result = self.recv_round_until(deadline, timeout, params, state);
        if let (Ok(Some(_)), Some(sent)) = (&result, sent) {
            // The learner's own time between this batch and the params (its send stamp), not
            // when this worker noticed them: a late wake-up must not lengthen the estimate.
            self.gaps[self.n_gaps % 16] = Duration::from_nanos(self.params_sent_ns.saturating_sub(sent));
            self.n_gaps += 1;
        }
        result
    }

    fn recv_round_until(
        &mut self,
        deadline: Instant,
        timeout: Duration,
        params: &mut Vec<f64>,
        state: &mut Vec<T>,
    ) -> Result<Option<RoundStart<C>>> {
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
                        self.take_state(h.round, h.n_state, state)?;
                        self.params_sent_ns = h.sent_ns;
                        self.current_round = Some(h.round);
                        return Ok(Some(RoundStart { round: h.round, version: h.version, command: h.command.0 }));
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

    /// Copies the `n` state records the learner sent ahead of the params of `round` into `state`.
    /// They were queued before the params sample was, so they are already here.
    fn take_state(&mut self, round: u64, n: u64, state: &mut Vec<T>) -> Result<()> {
        state.clear();
        if n == 0 {
            return Ok(());
        }
        let w = self.worker_id;
        let s = self
            .state_sub
            .receive()
            .map_err(|e| anyhow!("worker {w}, round {round}: state receive failed: {e:?}"))?
            .ok_or_else(|| anyhow!("worker {w}, round {round}: the params announce {n} state records, none arrived"))?;
        let h = *s.user_header();
        if h.run_id_hash != self.run_hash || h.round != round || s.payload().len() as u64 != n {
            bail!(
                "worker {w}, round {round}: state sample of round {} with {} records where {n} were announced",
                h.round,
                s.payload().len()
            );
        }
        state.extend_from_slice(unwire(s.payload()));
        Ok(())
    }

    /// Sends this worker's batch for `round` (the round of the last params received): `len`
    /// records, record `i` produced by `f(i)` straight into shared memory.
    pub fn send_batch_with(
        &mut self,
        round: u64,
        env_start: u32,
        env_end: u32,
        len: usize,
        mut f: impl FnMut(usize) -> T,
    ) -> Result<()> {
        if self.current_round != Some(round) {
            bail!(
                "worker {}: batch for round {round} but the last params were for round {:?}",
                self.worker_id,
                self.current_round
            );
        }
        if len > self.max_items {
            bail!("worker {}, round {round}: {len} records exceed the maximum {}", self.worker_id, self.max_items);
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
        let s = s.write_from_fn(|i| Wire(f(i)));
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
}
