//! The reproducibility gate itself: `pireward verify` passes on the committed snapshots and fails,
//! with a readable table, when one hyper-parameter of the smoke config is perturbed.

use std::process::Command;

fn verify(args: &[&str]) -> (bool, String) {
    let out = Command::new(crate::common::BIN).arg("verify").args(args).output().expect("pireward runs");
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

#[test]
fn the_gate_passes_on_the_committed_snapshots() {
    let (ok, text) = verify(&["--case", "acc-pi1", "--case", "lane-qua", "--way", "in-process", "--way", "resume"]);
    assert!(ok, "{text}");
    assert!(text.contains("acc-pi1") && text.contains("lane-qua") && text.contains(" ok"), "{text}");
}

#[test]
fn a_perturbed_hyper_parameter_fails_the_gate_with_a_table() {
    let (ok, text) = verify(&["--case", "acc-qua", "--way", "in-process", "--set", "ddpg.critic_lr=2e-3"]);
    assert!(!ok, "a perturbed run must fail the gate:\n{text}");
    assert!(text.contains("MISMATCH"), "{text}");
    assert!(text.contains("expected (snapshot)"), "the table header names the columns:\n{text}");
    assert!(text.contains("do not match"), "{text}");
}

#[test]
fn an_unknown_case_is_refused() {
    let (ok, text) = verify(&["--case", "acc-pid"]);
    assert!(!ok);
    assert!(text.contains("no such case"), "{text}");
}
