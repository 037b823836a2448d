//! The rival method IASA (docs/spec.md §12) end to end: its smoke cases give the committed digests
//! in-process, with two worker processes and stopped-then-resumed (its penalty fade is laid over
//! the budget, so `verify` resumes it from a mid-run checkpoint of the same configuration); an
//! `[iasa]` key moves IASA's digests the same way in every way and leaves the other methods alone.

use crate::common::{run, scratch, stdout};

/// The `(expected, [ways…])` digest cells `pireward verify` prints per case, with `sets`.
fn ways(name: &str, cases: &[&str], sets: &[&str]) -> (Vec<(String, Vec<String>)>, bool, String) {
    let dir = scratch(&format!("iasa-{name}"));
    let mut args: Vec<String> = vec!["verify".into(), "--work-dir".into(), dir.display().to_string()];
    for c in cases {
        args.extend(["--case".to_string(), c.to_string()]);
    }
    for s in sets {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    let o = run(&args);
    let text = stdout(&o) + &String::from_utf8_lossy(&o.stderr);
    let rows = cases
        .iter()
        .map(|c| {
            let row = text
                .lines()
                .find(|l| l.split_whitespace().next() == Some(c))
                .unwrap_or_else(|| panic!("{name}: no row for {c} in:\n{text}"));
            let cells: Vec<String> = row.split_whitespace().map(str::to_string).collect();
            (cells[1].clone(), cells[2..5].to_vec())
        })
        .collect();
    let _ = std::fs::remove_dir_all(&dir);
    (rows, o.status.success(), text)
}

#[test]
fn iasa_is_bit_identical_in_process_with_workers_and_resumed() {
    let (rows, ok, text) = ways("gate", &["acc-iasa", "lane-iasa"], &[]);
    assert!(ok, "{text}");
    for (expected, got) in rows {
        assert!(got.iter().all(|g| *g == expected), "{got:?} vs {expected}\n{text}");
    }
}

#[test]
fn an_iasa_key_moves_iasa_alike_in_every_way_and_leaves_qua_alone() {
    let (rows, _, text) = ways("past", &["acc-iasa", "lane-qua"], &["iasa.past_errors=3", "iasa.antiwindup_gain=0.5"]);
    let (iasa_expected, iasa) = &rows[0];
    assert!(iasa.iter().all(|g| g == &iasa[0]), "the ways differ: {iasa:?}\n{text}");
    assert_ne!(&iasa[0], iasa_expected, "the keys changed nothing\n{text}");
    let (qua_expected, qua) = &rows[1];
    assert!(qua.iter().all(|g| g == qua_expected), "qua does not read [iasa]: {qua:?}\n{text}");
}
