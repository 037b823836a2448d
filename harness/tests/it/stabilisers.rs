//! The stabilisers of docs/spec.md §8.1 keep the determinism contract: with each key on, a smoke
//! run trains (its digests leave the snapshot's) and gives the same bits in-process, with two
//! worker processes and stopped-then-resumed (`pireward verify --set`, whose table prints the
//! three ways' digests). The PI-weight ramp is laid over the budget, so the half-then-extended
//! resume of `verify` is refused for it by the config hash instead.

use crate::common::{run, scratch, stdout};

/// The digests `pireward verify` prints per case and way, with `sets` applied to the smoke configs.
fn ways(name: &str, cases: &[&str], ways: &[&str], sets: &[&str]) -> Vec<(String, Vec<String>, String)> {
    let dir = scratch(&format!("stabilisers-{name}"));
    let mut args: Vec<String> = vec!["verify".into(), "--work-dir".into(), dir.display().to_string()];
    for c in cases {
        args.extend(["--case".to_string(), c.to_string()]);
    }
    for w in ways {
        args.extend(["--way".to_string(), w.to_string()]);
    }
    for s in sets {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    let o = run(&args);
    let text = stdout(&o) + &String::from_utf8_lossy(&o.stderr);
    cases
        .iter()
        .map(|c| {
            let row = text
                .lines()
                .find(|l| l.split_whitespace().next() == Some(c))
                .unwrap_or_else(|| panic!("{name}: no row for {c} in:\n{text}"));
            let cells: Vec<String> = row.split_whitespace().map(str::to_string).collect();
            (cells[1].clone(), cells[2..2 + ways.len()].to_vec(), text.clone())
        })
        .collect()
}

#[test]
fn every_stabiliser_is_bit_identical_in_process_with_workers_and_resumed() {
    let all = ["in-process", "workers", "resume"];
    for (name, sets) in [
        ("cap", &["envelope.penalty_cap=5.0"][..]),
        ("observe", &["model.observe_time_and_integral=true"][..]),
        ("huber", &["critic.loss=\"huber\"", "critic.huber_delta=0.1"][..]),
        ("popart", &["critic.value_norm=\"popart\"", "critic.popart_beta=0.01"][..]),
        ("td3-popart", &["ddpg.learner=\"td3\"", "critic.value_norm=\"popart\"", "critic.loss=\"huber\""][..]),
    ] {
        for (expected, got, text) in ways(name, &["acc-pi1", "lane-qua"], &all, sets) {
            assert!(got.iter().all(|g| g == &got[0]), "{name}: the ways differ: {got:?}\n{text}");
            assert_ne!(got[0], expected, "{name}: the key changed nothing\n{text}");
        }
    }
    // The ramp concerns the PI term only: pi2 moves, qua does not; in-process = workers.
    let ramp = ways("ramp", &["lane-pi2", "acc-qua"], &["in-process", "workers"], &["pi.omega4_ramp_fraction=0.5"]);
    assert!(ramp.iter().all(|(_, got, text)| got[0] == got[1] && !text.contains("ERROR")), "{ramp:?}");
    assert_ne!(ramp[0].1[0], ramp[0].0, "the ramp moved pi2");
    assert_eq!(ramp[1].1[0], ramp[1].0, "the ramp leaves qua alone");
    let (_, got, text) = &ways("ramp-resume", &["acc-pi1"], &["resume"], &["pi.omega4_ramp_fraction=0.5"])[0];
    assert_eq!(got[0], "ERROR", "extending a ramped run's budget must be refused");
    assert!(text.contains("written with a different configuration"), "{text}");
}
