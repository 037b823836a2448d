//! Helpers every integration-test module uses: the binary under test, scratch directories,
//! running it, and reading what it printed.

use std::ffi::OsStr;
use std::path::PathBuf;
use std::process::{Command, Output};

/// The `pireward` binary under test.
pub const BIN: &str = env!("CARGO_BIN_EXE_pireward");

/// A fresh, empty scratch directory under the system temp dir, unique per process and name
/// (every test passes its own name: the modules share one process).
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pireward-it-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Run the binary to completion.
pub fn run<S: AsRef<OsStr>>(args: &[S]) -> Output {
    Command::new(BIN).args(args).output().expect("the pireward binary runs")
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Assert success; return stderr (where progress and reports go).
pub fn ok(o: &Output) -> String {
    let err = stderr(o);
    assert!(o.status.success(), "failed:\n{err}\nstdout:\n{}", stdout(o));
    err
}

/// Run and expect a refusal: exit code 1 (refused by pireward) or 2 (by clap, a usage error),
/// never a signal's code or a panic's; an `error: ` line and every `needles` entry in stderr.
pub fn refused<S: AsRef<OsStr> + std::fmt::Debug>(args: &[S], needles: &[&str]) {
    let o = run(args);
    let err = stderr(&o);
    assert!(!o.status.success(), "{args:?} must fail, stdout: {}", stdout(&o));
    assert!(matches!(o.status.code(), Some(1 | 2)), "{args:?}: {:?} {err}", o.status);
    for n in needles {
        assert!(err.contains(n), "{args:?}: stderr lacks `{n}`:\n{err}");
    }
    assert!(err.starts_with("error: "), "{err}");
}
