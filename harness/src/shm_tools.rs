//! Tools that exercise the shared-memory transport ([`crate::shm`]) alone: the hidden
//! `shm-echo-learner` / `shm-echo-worker` subcommands (the transport's multi-process tests drive
//! them, harness/tests/shm.rs) and `pireward bench-shm`, one lockstep round over shared memory
//! against a Unix-domain socket with postcard frames (docs/shm.md).

use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};

use crate::shm::{binary_version, remove_run_leftovers, Capacity, LearnerLink, Plain, WorkerLink};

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

/// The echo learner's round command: how many transitions each worker answers with.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[repr(C)]
pub struct EchoCommand {
    pub items: u64,
}

// SAFETY: `repr(C)`, one `u64`: self-contained, no padding, every bit pattern valid.
unsafe impl Plain for EchoCommand {
    const TYPE_NAME: &'static str = "pireward::shm_tools::EchoCommand";
}

/// The transition type of the echo worker and the benchmark (112 bytes, like a small control
/// problem: 4-dimensional state, scalar action).
#[derive(Debug, Default, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[repr(C)]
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

// SAFETY: `repr(C)` of `u32`, `u64`, `f64` and `f64` arrays, laid out without padding (two `u32`
// first, then 8-byte fields): self-contained, every bit pattern valid.
unsafe impl Plain for EchoTransition {
    const TYPE_NAME: &'static str = "pireward::shm_tools::EchoTransition";
}

/// Parameters the echo learner sends: values that depend on round and index (at least one).
pub fn echo_params(round: u64, len: usize) -> Vec<f64> {
    (0..len.max(1)).map(|i| (round as f64) * 0.25 + (i as f64) * 1e-3).collect()
}

/// The echo worker's answer to `items`: environments `worker*n .. (worker+1)*n`, one
/// transition each.
pub fn echo_batch(worker: u32, items: u64) -> (u32, u32, usize) {
    let n = items as u32;
    let start = worker * n;
    (start, start + n, n as usize)
}

/// Transition `j` of the echo worker's batch of `items`.
pub fn echo_item(worker: u32, round: u64, version: u64, items: u64, params: &[f64], j: usize) -> EchoTransition {
    let n = items as u32;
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
    let mut link = WorkerLink::<EchoCommand, EchoTransition>::open(
        run_id,
        a.worker,
        a.config_hash,
        Duration::from_millis(a.open_timeout_ms),
        &version,
    )?;
    let (mut params, mut state) = (Vec::new(), Vec::new());
    while let Some(r) = link.recv_round(Duration::from_secs(3600), &mut params, &mut state)? {
        let (s, e, n) = echo_batch(a.worker, r.command.items);
        let w = a.worker;
        link.send_batch_with(r.round, s, e, n, |j| echo_item(w, r.round, r.version, r.command.items, &params, j))?;
    }
    Ok(())
}

fn echo_learner(a: EchoLearnerArgs) -> Result<()> {
    use std::io::Write;
    let cap = Capacity { params: a.params_len, batch: a.items, state: 0 };
    let mut link = LearnerLink::<EchoCommand, EchoTransition>::create(&a.run_id, a.workers, cap, a.config_hash)?;
    let timeout = Duration::from_millis(a.timeout_ms);
    link.wait_for_workers(timeout)?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "ready")?;
    out.flush()?;
    let mut checksum = 0u64;
    for round in 0..a.rounds {
        let version = round + 1;
        let params = echo_params(round, a.params_len);
        let cmd = EchoCommand { items: a.items as u64 };
        link.publish_round(round, version, &cmd, &[&params], &[])?;
        let mut w = 0u32;
        let mut bad = None;
        link.collect_with(round, timeout, |h, items| {
            let (s, e, n) = echo_batch(w, cmd.items);
            let expected = (0..n).map(|j| echo_item(w, round, version, cmd.items, &params, j));
            if h.worker_id != w || h.env_start != s || h.env_end != e || !items.iter().copied().eq(expected) {
                bad.get_or_insert(format!(
                    "round {round}: batch {w} differs from the expected echo: {:?}",
                    items.first()
                ));
            }
            for it in items {
                checksum = checksum.wrapping_mul(31).wrapping_add(it.reward.to_bits() ^ it.env as u64);
            }
            w += 1;
        })?;
        if let Some(e) = bad {
            bail!(e);
        }
        if w as usize != a.workers {
            bail!("round {round}: {w} batches for {} workers", a.workers);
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

    /// A params frame: `kind` is [`PARAMS`] or [`SHUTDOWN`].
    #[derive(serde::Serialize, serde::Deserialize)]
    struct UdsParams {
        kind: u32,
        round: u64,
        version: u64,
        command: EchoCommand,
        params: Vec<f64>,
    }

    const PARAMS: u32 = 1;
    const SHUTDOWN: u32 = 2;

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
            if p.kind != PARAMS {
                return Ok(());
            }
            let items_n = p.command.items;
            let (env_start, env_end, n) = echo_batch(worker, items_n);
            let items = (0..n).map(|j| echo_item(worker, p.round, p.version, items_n, &p.params, j)).collect();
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
        us.sort_by(f64::total_cmp);
        let med = crate::results::median(&us);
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
        let cap = Capacity { params: params_len, batch, state: 0 };
        let mut link = LearnerLink::<EchoCommand, EchoTransition>::create(run_id, 1, cap, 1)?;
        let _w = spawn_worker(&["--run-id", run_id, "--worker", "0"])?;
        link.wait_for_workers(Duration::from_secs(20))?;
        let params = echo_params(0, params_len);
        let cmd = EchoCommand { items: batch as u64 };
        let warm = rounds / 10 + 10;
        let mut us = Vec::with_capacity(rounds as usize);
        let mut sink = 0.0;
        for round in 0..warm + rounds {
            let t = Instant::now();
            link.publish_round(round, round, &cmd, &[&params], &[])?;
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
        let params = echo_params(0, params_len);
        let command = EchoCommand { items: batch as u64 };
        let mut wbuf = Vec::new();
        let mut rbuf = Vec::new();
        let warm = rounds / 10 + 10;
        let mut us = Vec::with_capacity(rounds as usize);
        let mut sink = 0.0;
        for round in 0..warm + rounds {
            let t = Instant::now();
            let msg = UdsParams { kind: PARAMS, round, version: round, command, params: params.clone() };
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
        let bye = UdsParams { kind: SHUTDOWN, round: 0, version: 0, command, params: vec![] };
        write_frame(&mut s, &mut wbuf, &bye)?;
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

    /// What an echo worker thread saw: per round its parameters and state records, and its
    /// estimate of the learner's update time at the end.
    type Seen = (Vec<(Vec<f64>, Vec<EchoTransition>)>, Duration);

    /// An echo worker on its own thread (ports are not `Send`, so the thread builds its link).
    fn echo_thread(run: &str) -> std::thread::JoinHandle<Seen> {
        let run = run.to_owned();
        std::thread::spawn(move || {
            let mut link =
                WorkerLink::<EchoCommand, EchoTransition>::open(&run, 0, 7, Duration::from_secs(5), &binary_version())
                    .unwrap();
            let (mut p, mut state) = (Vec::new(), Vec::new());
            let mut seen = Vec::new();
            while let Some(r) = link.recv_round(Duration::from_secs(5), &mut p, &mut state).unwrap() {
                seen.push((p.clone(), state.clone()));
                let (s, e, n) = echo_batch(0, r.command.items);
                link.send_batch_with(r.round, s, e, n, |j| echo_item(0, r.round, r.version, r.command.items, &p, j))
                    .unwrap();
            }
            (seen, link.expected_gap())
        })
    }

    /// Learner and worker in one process, one thread each. Round 0 carries state records, later
    /// rounds none.
    #[test]
    fn in_process_round_trip() {
        let run = format!("u{}-inproc", std::process::id());
        let cap = Capacity { params: 8, batch: 3, state: 2 };
        let mut learner = LearnerLink::<EchoCommand, EchoTransition>::create(&run, 1, cap, 7).unwrap();
        let worker = echo_thread(&run);
        learner.wait_for_workers(Duration::from_secs(5)).unwrap();
        let first = [echo_item(9, 1, 2, 3, &[0.5], 0), echo_item(9, 4, 5, 6, &[0.25], 1)];
        for round in 0..10 {
            let params = echo_params(round, 8);
            let cmd = EchoCommand { items: 3 };
            let state: &[EchoTransition] = if round == 0 { &first } else { &[] };
            learner.publish_round(round, round + 1, &cmd, &[&params], state).unwrap();
            let mut got = Vec::new();
            learner.collect_with(round, Duration::from_secs(5), |h, items| got.push((*h, items.to_vec()))).unwrap();
            assert_eq!(got.len(), 1);
            assert_eq!((got[0].0.worker_id, got[0].0.env_start, got[0].0.env_end), (0, 0, 3));
            let expect: Vec<_> = (0..3).map(|j| echo_item(0, round, round + 1, 3, &params, j)).collect();
            assert_eq!(got[0].1, expect);
        }
        let cmd = EchoCommand { items: 1 };
        assert!(learner.publish_round(10, 11, &cmd, &[&[0.0; 9]], &[]).is_err(), "too many params accepted");
        assert!(learner.publish_round(10, 11, &cmd, &[&[0.0]], &[first[0]; 3]).is_err(), "too much state accepted");
        learner.shutdown(Duration::from_secs(5)).unwrap();
        let states: Vec<_> = worker.join().unwrap().0.into_iter().map(|(_, state)| state).collect();
        assert_eq!(states.len(), 10);
        assert_eq!(states[0], first);
        assert!(states[1..].iter().all(Vec::is_empty));
        assert!(remove_run_leftovers(&run).unwrap());
    }

    /// Params published in parts arrive as their concatenation, and the worker learns the
    /// learner's update time from the send stamps (here a 4 ms "update" between rounds), not
    /// from when it happened to notice the params.
    #[test]
    fn parts_concatenate_and_the_worker_learns_the_update_time() {
        let run = format!("u{}-parts", std::process::id());
        let cap = Capacity { params: 16, batch: 3, state: 0 };
        let mut learner = LearnerLink::<EchoCommand, EchoTransition>::create(&run, 1, cap, 7).unwrap();
        let worker = echo_thread(&run);
        learner.wait_for_workers(Duration::from_secs(5)).unwrap();
        let mut sent = Vec::new();
        for round in 0..12 {
            let params = echo_params(round, 11);
            let cmd = EchoCommand { items: 3 };
            learner.publish_round(round, round, &cmd, &[&params[..2], &[], &params[2..]], &[]).unwrap();
            learner.collect_with(round, Duration::from_secs(5), |_, _| {}).unwrap();
            sent.push(params);
            std::thread::sleep(Duration::from_millis(4));
        }
        learner.shutdown(Duration::from_secs(5)).unwrap();
        let (seen, gap) = worker.join().unwrap();
        let got: Vec<Vec<f64>> = seen.into_iter().map(|(p, _)| p).collect();
        assert_eq!(got, sent);
        assert!(gap >= Duration::from_millis(4) && gap < Duration::from_millis(100), "expected gap {gap:?}");
        assert!(remove_run_leftovers(&run).unwrap());
    }
}
