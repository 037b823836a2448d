//! The Slurm backend's pieces: the plan file `DIR/jobs.tsv` (one line per run: run directory, a
//! full shell command), the job-array script `DIR/slurm/array.sbatch`, and the calls to `sbatch`,
//! `squeue` and `scancel`. A run directory stays the unit of truth: a task only ever runs the
//! plan's command for its run, which starts, resumes or skips by what the directory holds, so a
//! requeued or preempted task picks up from its checkpoint. `DIR` must be on a filesystem the
//! compute nodes share with the submitting machine (docs/cluster.md).

use std::borrow::Cow;
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};

/// One line of the plan: the run directory and the command (argv, program first) that makes it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PlanLine {
    pub dir: PathBuf,
    pub argv: Vec<String>,
}

/// Quote one word for a POSIX shell: unchanged when it holds only characters no shell treats
/// specially, otherwise in single quotes (a single quote inside becomes `'\''`).
pub fn shell_quote(word: &str) -> Cow<'_, str> {
    let plain = !word.is_empty() && word.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_./=:,+@%^".contains(&b));
    if plain {
        Cow::Borrowed(word)
    } else {
        Cow::Owned(format!("'{}'", word.replace('\'', r"'\''")))
    }
}

/// The words of `argv`, quoted and joined by spaces: one line `sh -c` (and GNU parallel) runs.
pub fn shell_command(argv: &[String]) -> String {
    argv.iter().map(|w| shell_quote(w)).collect::<Vec<_>>().join(" ")
}

/// The text of `jobs.tsv`: `run directory TAB command`, one line per run, in plan order. A tab or
/// newline in a path would break the format, so such a path is refused.
pub fn plan_text(lines: &[PlanLine]) -> Result<String> {
    let mut text = String::new();
    for line in lines {
        let dir = line.dir.to_str().ok_or_else(|| anyhow!("run directory {} is not UTF-8", line.dir.display()))?;
        for word in std::iter::once(dir).chain(line.argv.iter().map(String::as_str)) {
            if word.contains(['\t', '\n', '\r']) {
                bail!("`{}` holds a tab or a line break, which jobs.tsv cannot carry", word.escape_debug());
            }
        }
        writeln!(text, "{dir}\t{}", shell_command(&line.argv)).expect("writing to a String");
    }
    Ok(text)
}

/// Write `sweep_dir/jobs.tsv` (atomically: a task reading it never sees half a file).
pub fn write_plan(sweep_dir: &Path, lines: &[PlanLine]) -> Result<PathBuf> {
    let path = sweep_dir.join("jobs.tsv");
    write_atomic(&path, &plan_text(lines)?)?;
    Ok(path)
}

/// Read a `jobs.tsv`: `(run directory, command)` per line.
pub fn read_plan(path: &Path) -> Result<Vec<(PathBuf, String)>> {
    let text = fs::read_to_string(path).with_context(|| format!("cannot read the plan {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.is_empty())
        .map(|(i, l)| {
            let (dir, cmd) = l.split_once('\t').ok_or_else(|| {
                anyhow!("{} line {}: no tab between run directory and command", path.display(), i + 1)
            })?;
            Ok((PathBuf::from(dir), cmd.to_string()))
        })
        .collect()
}

fn write_atomic(path: &Path, text: &str) -> Result<()> {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
    }
    let tmp = path.with_extension("tmp");
    fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    fs::rename(&tmp, path).with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))
}

/// What the user asked of `sbatch`.
#[derive(Clone, Debug, Default)]
pub struct SlurmOptions {
    /// `--partition`, if any (otherwise the cluster's default partition).
    pub partition: Option<String>,
    /// `--time` limit of one task, in any form sbatch accepts (`30`, `1:00:00`, `1-0`).
    pub time: Option<String>,
    /// Further arguments for `sbatch`, passed as they are (they override the script's lines).
    pub extra: Vec<String>,
    /// Tasks running at once (the `%J` of `--array`).
    pub throttle: usize,
    /// CPUs one task needs (`--cpus-per-task`): the learner plus its worker processes.
    pub cpus_per_task: usize,
    /// The job name shown by squeue.
    pub job_name: String,
}

/// Seconds before the time limit at which Slurm sends SIGTERM to the task: `pireward train`
/// then finishes its round and writes its checkpoint (a round takes well under a minute).
pub const TERM_LEAD_S: u32 = 60;

/// The job-array script: task `t` runs line `todo[t]` (0-based) of `plan`, by `exec`, so that
/// the signals Slurm sends to the batch shell (`--signal=B:TERM`, `scancel`) reach `pireward
/// train` itself. Paths are absolute: the task may start in another directory on another node.
pub fn array_script(sweep_dir: &Path, plan: &Path, todo: &[usize], opts: &SlurmOptions) -> Result<String> {
    if todo.is_empty() {
        bail!("no run needs work: nothing to submit");
    }
    let sweep_dir = absolute(sweep_dir)?;
    let plan = absolute(plan)?;
    let logs = sweep_dir.join("slurm");
    let utf8 = |p: &Path| p.to_str().map(str::to_owned).ok_or_else(|| anyhow!("{} is not UTF-8", p.display()));
    let mut s = String::new();
    let mut line = |t: &str| {
        s.push_str(t);
        s.push('\n');
    };
    line("#!/bin/bash");
    line(&format!("# Written by pireward: {} run(s) of {}, one array task each.", todo.len(), utf8(&plan)?));
    line("# Each task runs its line of the plan; the plan's command resumes from the run's checkpoint.");
    line(&format!("#SBATCH --job-name={}", opts.job_name));
    line(&format!("#SBATCH --array=0-{}%{}", todo.len() - 1, opts.throttle.max(1)));
    line("#SBATCH --ntasks=1");
    line(&format!("#SBATCH --cpus-per-task={}", opts.cpus_per_task.max(1)));
    line("#SBATCH --requeue");
    line(&format!("#SBATCH --signal=B:TERM@{TERM_LEAD_S}"));
    line("#SBATCH --open-mode=append");
    line(&format!("#SBATCH --output={}/%A_%a.log", utf8(&logs)?));
    if let Some(p) = &opts.partition {
        line(&format!("#SBATCH --partition={p}"));
    }
    if let Some(t) = &opts.time {
        line(&format!("#SBATCH --time={t}"));
    }
    line("set -euo pipefail");
    let todo_words: Vec<String> = todo.iter().map(usize::to_string).collect();
    line(&format!("lines=({})", todo_words.join(" ")));
    line(&format!("plan={}", shell_quote(&utf8(&plan)?)));
    line("n=$(( ${lines[$SLURM_ARRAY_TASK_ID]} + 1 ))");
    line("entry=$(sed -n \"${n}p\" \"$plan\")");
    line("[ -n \"$entry\" ] || { echo \"pireward: line $n of $plan is missing\" >&2; exit 2; }");
    line("echo \"pireward: task $SLURM_ARRAY_TASK_ID of job $SLURM_ARRAY_JOB_ID (line $n of the plan) on $(hostname), restart ${SLURM_RESTART_COUNT:-0}: ${entry%%$'\\t'*}\"");
    line("eval \"exec ${entry#*$'\\t'}\"");
    Ok(s)
}

/// Write the script to `sweep_dir/slurm/array.sbatch`.
pub fn write_array_script(sweep_dir: &Path, plan: &Path, todo: &[usize], opts: &SlurmOptions) -> Result<PathBuf> {
    let path = sweep_dir.join("slurm").join("array.sbatch");
    write_atomic(&path, &array_script(sweep_dir, plan, todo, opts)?)?;
    Ok(path)
}

/// `path` made absolute against the current directory (it need not exist yet).
fn absolute(path: &Path) -> Result<PathBuf> {
    std::path::absolute(path).with_context(|| format!("cannot make {} absolute", path.display()))
}

/// The log Slurm writes for task `task` of array job `job` (the script's `--output`).
pub fn task_log(sweep_dir: &Path, job: &str, task: usize) -> PathBuf {
    sweep_dir.join("slurm").join(format!("{job}_{task}.log"))
}

/// The last `n` non-empty lines of a log, for an error message (or why there are none).
pub fn log_tail(path: &Path, n: usize) -> String {
    match fs::read_to_string(path) {
        Ok(text) => {
            let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
            let tail = &lines[lines.len().saturating_sub(n)..];
            if tail.is_empty() {
                "(the log is empty)".into()
            } else {
                tail.iter().map(|l| format!("    {l}")).collect::<Vec<_>>().join("\n")
            }
        }
        Err(e) => format!("(cannot read the log: {e})"),
    }
}

/// Find a Slurm client program on PATH, or say what to do without it.
fn tool(name: &str) -> Result<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path).map(|d| d.join(name)).find(|p| p.is_file()).ok_or_else(|| {
        anyhow!(
            "`{name}` is not on PATH: --backend slurm needs the Slurm client tools (sbatch, squeue, scancel) \
             on the machine that submits; install them (Debian: apt-get install slurm-client) or use --backend local"
        )
    })
}

/// Run a Slurm client; its stdout on success, an error quoting its stderr otherwise.
fn call(name: &str, args: &[String]) -> Result<String> {
    let exe = tool(name)?;
    let out = Command::new(&exe)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("cannot run {}", exe.display()))?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        bail!("`{name} {}` failed ({}): {}", args.join(" "), out.status, stderr.trim());
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Submit `script` with `sbatch --parsable` plus the user's extra arguments; the job id.
pub fn submit(script: &Path, extra: &[String]) -> Result<String> {
    let mut args = vec!["--parsable".to_string()];
    args.extend(extra.iter().cloned());
    args.push(script.to_str().ok_or_else(|| anyhow!("{} is not UTF-8", script.display()))?.to_string());
    let out = call("sbatch", &args).context("sbatch refused the job array")?;
    parse_job_id(&out).ok_or_else(|| anyhow!("sbatch printed no job id: `{}`", out.trim()))
}

/// `sbatch --parsable` prints `ID` or `ID;CLUSTER`.
fn parse_job_id(out: &str) -> Option<String> {
    let id = out.trim().split(';').next()?.trim();
    (!id.is_empty() && id.bytes().all(|b| b.is_ascii_digit())).then(|| id.to_string())
}

/// The state of one array task as squeue reports it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TaskState {
    Pending,
    Running,
    /// Completing, suspended, requeued and the like: still the scheduler's.
    Other,
}

/// Parse `squeue -h -r -j ID -o '%K %T'`: one `TASK STATE` per line. Pending tasks that squeue
/// still folds into one line (`2-4%2 PENDING`, or `[2-4%2]`) are expanded.
pub fn parse_squeue(text: &str) -> Result<Vec<(usize, TaskState)>> {
    let mut tasks = Vec::new();
    for line in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
        let (ids, state) = line.split_once(' ').ok_or_else(|| anyhow!("unexpected squeue line `{line}`"))?;
        let state = match state.trim() {
            "PENDING" => TaskState::Pending,
            "RUNNING" => TaskState::Running,
            _ => TaskState::Other,
        };
        let ids = ids.trim_start_matches('[').trim_end_matches(']');
        let ids = ids.split('%').next().unwrap_or(ids);
        let bad = || anyhow!("unexpected array task ids `{ids}` in squeue line `{line}`");
        for part in ids.split(',') {
            match part.split_once('-') {
                Some((a, b)) => {
                    let (a, b): (usize, usize) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
                    tasks.extend((a..=b).map(|t| (t, state)));
                }
                None => tasks.push((part.parse().map_err(|_| bad())?, state)),
            }
        }
    }
    Ok(tasks)
}

/// The tasks of array job `job` still known to the scheduler (pending, running, …); empty once
/// the whole job has left the queue (squeue then reports an invalid job id, or nothing).
pub fn queue(job: &str) -> Result<Vec<(usize, TaskState)>> {
    let exe = tool("squeue")?;
    let out = Command::new(&exe)
        .args(["-h", "-r", "-j", job, "-o", "%K %T"])
        .stdin(Stdio::null())
        .output()
        .with_context(|| format!("cannot run {}", exe.display()))?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    if !out.status.success() {
        if stderr.contains("Invalid job id") {
            return Ok(Vec::new());
        }
        bail!("`squeue -j {job}` failed ({}): {}", out.status, stderr.trim());
    }
    parse_squeue(&String::from_utf8_lossy(&out.stdout))
}

/// `scancel JOB`: Slurm sends SIGTERM to every task (which checkpoints), SIGKILL after KillWait.
pub fn cancel(job: &str) -> Result<()> {
    call("scancel", &[job.to_string()]).map(drop)
}

/// Whether a Slurm controller answers here (`sinfo` succeeds).
pub fn controller_answers() -> bool {
    tool("sinfo").is_ok_and(|exe| {
        Command::new(exe)
            .arg("-h")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    })
}

/// Who is working on a sweep directory's runs, recorded in `DIR/claim.json` while they run, so
/// that a local run and a cluster job never train the same run directories at once.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "backend", rename_all = "lowercase")]
pub enum Claim {
    /// A `pireward` process on `host` runs the children itself.
    Local { host: String, pid: u32 },
    /// Slurm array job `job` runs them: task `t` makes line `tasks[t]` of `jobs.tsv`.
    Slurm { job: String, tasks: Vec<usize> },
}

pub fn claim_path(sweep_dir: &Path) -> PathBuf {
    sweep_dir.join("claim.json")
}

/// The claim recorded in `sweep_dir`, if any (an unreadable one is an error naming the file).
pub fn read_claim(sweep_dir: &Path) -> Result<Option<Claim>> {
    let path = claim_path(sweep_dir);
    match fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .with_context(|| format!("{} is not a pireward claim; remove it if no run is in progress", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
    }
}

pub fn write_claim(sweep_dir: &Path, claim: &Claim) -> Result<()> {
    write_atomic(&claim_path(sweep_dir), &serde_json::to_string_pretty(claim).expect("a claim serialises"))
}

/// Remove the claim if it is still `claim` (another process may have taken over meanwhile).
pub fn release_claim(sweep_dir: &Path, claim: &Claim) {
    if read_claim(sweep_dir).ok().flatten().as_ref() == Some(claim) {
        let _ = fs::remove_file(claim_path(sweep_dir));
    }
}

/// This machine's host name, for a local claim.
pub fn host_name() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "unknown".into())
}

/// Whether the process of a local claim is alive. Only this host's processes can be checked;
/// one on another host counts as alive (the user must clear it by hand, the message says how).
pub fn local_claim_alive(host: &str, pid: u32) -> bool {
    if host != host_name() {
        return true;
    }
    if pid == std::process::id() {
        return false;
    }
    // Signal 0 checks existence without delivering anything.
    // SAFETY: kill(2) with signal 0 has no effect on the target.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(dir: &str, argv: &[&str]) -> PlanLine {
        PlanLine { dir: dir.into(), argv: argv.iter().map(|s| s.to_string()).collect() }
    }

    #[test]
    fn quoting_survives_a_shell() {
        assert_eq!(shell_quote("--set"), "--set");
        assert_eq!(shell_quote("ddpg.hidden=[64,64]"), "'ddpg.hidden=[64,64]'");
        assert_eq!(shell_quote("it's"), r"'it'\''s'");
        assert_eq!(shell_quote(""), "''");
        // The quoted command, run by a real shell, gives back every word exactly.
        let words = ["a b", "it's", "$HOME", "x=[1,2]", "*", "", "tab\\t"];
        let argv: Vec<String> = words.iter().map(|s| s.to_string()).collect();
        let script = format!("for w in {}; do printf '<%s>' \"$w\"; done", shell_command(&argv));
        let out = Command::new("sh").args(["-c", &script]).output().unwrap();
        let want: String = words.iter().map(|w| format!("<{w}>")).collect();
        assert_eq!(String::from_utf8(out.stdout).unwrap(), want);
    }

    #[test]
    fn plan_is_one_line_per_run_and_reads_back() {
        let lines = vec![
            line(
                "/s/runs/acc-qua-seed0",
                &["/bin/pireward", "train", "--env", "acc", "--out", "/s/runs/acc-qua-seed0"],
            ),
            line("/s/runs/a b", &["/bin/pireward", "train", "--set", "ddpg.hidden=[8,8]", "--out", "/s/runs/a b"]),
        ];
        let text = plan_text(&lines).unwrap();
        assert_eq!(
            text,
            "/s/runs/acc-qua-seed0\t/bin/pireward train --env acc --out /s/runs/acc-qua-seed0\n\
             /s/runs/a b\t/bin/pireward train --set 'ddpg.hidden=[8,8]' --out '/s/runs/a b'\n"
        );
        let dir = std::env::temp_dir().join(format!("pireward-slurm-plan-{}", std::process::id()));
        let path = write_plan(&dir, &lines).unwrap();
        let back = read_plan(&path).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[1].0, PathBuf::from("/s/runs/a b"));
        assert_eq!(back[1].1, "/bin/pireward train --set 'ddpg.hidden=[8,8]' --out '/s/runs/a b'");
        let _ = fs::remove_dir_all(&dir);
        assert!(plan_text(&[line("/s/x\ty", &["p"])]).unwrap_err().to_string().contains("tab"));
    }

    #[test]
    fn array_script_runs_its_line_of_the_plan() {
        let opts = SlurmOptions {
            partition: Some("debug".into()),
            time: Some("1:00:00".into()),
            extra: vec![],
            throttle: 2,
            cpus_per_task: 3,
            job_name: "pireward-reproduce".into(),
        };
        let s = array_script(Path::new("/s"), Path::new("/s/jobs.tsv"), &[1, 4, 5], &opts).unwrap();
        for want in [
            "#SBATCH --array=0-2%2\n",
            "#SBATCH --requeue\n",
            "#SBATCH --signal=B:TERM@60\n",
            "#SBATCH --output=/s/slurm/%A_%a.log\n",
            "#SBATCH --partition=debug\n",
            "#SBATCH --time=1:00:00\n",
            "#SBATCH --cpus-per-task=3\n",
            "lines=(1 4 5)\n",
            "plan=/s/jobs.tsv\n",
            "eval \"exec ${entry#*$'\\t'}\"\n",
        ] {
            assert!(s.contains(want), "script lacks {want:?}:\n{s}");
        }
        assert!(s.starts_with("#!/bin/bash\n"));
        assert!(array_script(Path::new("/s"), Path::new("/s/jobs.tsv"), &[], &opts).is_err());

        // The script's body, run by bash as task 1, execs line 4 (0-based) of the plan.
        let dir = std::env::temp_dir().join(format!("pireward-slurm-script-{}", std::process::id()));
        let lines: Vec<PlanLine> =
            (0..6).map(|i| line(&format!("/r/{i}"), &["echo", &format!("run {i}"), "it's"])).collect();
        let plan = write_plan(&dir, &lines).unwrap();
        let script = write_array_script(&dir, &plan, &[1, 4, 5], &opts).unwrap();
        let out = Command::new("bash")
            .arg(&script)
            .env("SLURM_ARRAY_TASK_ID", "1")
            .env("SLURM_ARRAY_JOB_ID", "7")
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let stdout = String::from_utf8(out.stdout).unwrap();
        assert!(stdout.contains("task 1 of job 7 (line 5 of the plan)") && stdout.contains(": /r/4\n"), "{stdout}");
        assert!(stdout.ends_with("run 4 it's\n"), "{stdout}");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn squeue_lines_parse() {
        let text = "2-4%2 PENDING\n1 RUNNING\n0 COMPLETING\n[7,9] PENDING\n";
        let got = parse_squeue(text).unwrap();
        use TaskState::*;
        assert_eq!(
            got,
            vec![(2, Pending), (3, Pending), (4, Pending), (1, Running), (0, Other), (7, Pending), (9, Pending)]
        );
        assert_eq!(parse_squeue("").unwrap(), vec![]);
        assert!(parse_squeue("x RUNNING").is_err());
        assert!(parse_squeue("RUNNING").is_err());
    }

    #[test]
    fn job_ids_parse() {
        assert_eq!(parse_job_id("123\n").as_deref(), Some("123"));
        assert_eq!(parse_job_id("123;cluster\n").as_deref(), Some("123"));
        assert_eq!(parse_job_id("Submitted batch job 5"), None);
    }

    #[test]
    fn claims_round_trip() {
        let dir = std::env::temp_dir().join(format!("pireward-slurm-claim-{}", std::process::id()));
        assert_eq!(read_claim(&dir).unwrap(), None);
        let c = Claim::Slurm { job: "12".into(), tasks: vec![0, 3] };
        write_claim(&dir, &c).unwrap();
        assert_eq!(read_claim(&dir).unwrap(), Some(c.clone()));
        release_claim(&dir, &Claim::Local { host: "h".into(), pid: 1 });
        assert!(read_claim(&dir).unwrap().is_some(), "another's claim stays");
        release_claim(&dir, &c);
        assert_eq!(read_claim(&dir).unwrap(), None);
        // This process's own claim is not a rival; init (pid 1) is alive; a foreign host counts as alive.
        let me = host_name();
        assert!(local_claim_alive("elsewhere", 1));
        assert!(!local_claim_alive(&me, std::process::id()));
        assert!(local_claim_alive(&me, 1));
        let _ = fs::remove_dir_all(&dir);
    }
}
