//! `pireward pool` on the committed results (docs/results/): one table pooled alone gives its
//! report's sections and its table byte for byte; a table split in two pools back to the whole;
//! overlapping tables count shared runs once; and every mix of different experiments is refused
//! with the file and line.

use std::fs;
use std::path::{Path, PathBuf};

use crate::common::{ok, refused, run, scratch};

/// A committed result directory of the repository.
fn results(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/results").join(name)
}

/// The lines of `text` from the one starting with `start` up to (not including) the next line
/// starting with `## ` after it.
fn section<'a>(text: &'a str, start: &str) -> &'a str {
    let i = text.find(start).unwrap_or_else(|| panic!("no `{start}` in the report"));
    let rest = &text[i + start.len()..];
    let end = rest.find("\n## ").map_or(text.len(), |j| i + start.len() + j + 1);
    &text[i..end]
}

/// Pool `tables` into `out`; return report.md.
fn pool(tables: &[&Path], extra: &[&str], out: &Path) -> String {
    let mut args: Vec<String> = vec!["pool".into()];
    args.extend(tables.iter().map(|t| t.display().to_string()));
    args.extend(extra.iter().map(|s| s.to_string()));
    args.extend(["--out".into(), out.display().to_string()]);
    let o = run(&args);
    ok(&o);
    fs::read_to_string(out.join("report.md")).unwrap()
}

/// Write `table`'s header and the rows `keep` accepts (by line, 1 = the first row) to `path`.
fn table_subset(table: &Path, path: &Path, keep: impl Fn(usize, &str) -> bool) -> PathBuf {
    let text = fs::read_to_string(table).unwrap();
    let mut lines = text.lines();
    let mut out = format!("{}\n", lines.next().unwrap());
    for (i, l) in lines.enumerate() {
        if keep(i + 1, l) {
            out.push_str(l);
            out.push('\n');
        }
    }
    fs::write(path, out).unwrap();
    path.to_path_buf()
}

/// The seed column of a run row (empty for the optimum's).
fn seed_of(line: &str) -> Option<u64> {
    line.split(',').nth(2).and_then(|s| s.parse().ok())
}

#[test]
fn one_table_pools_to_its_own_report_and_table() {
    let dir = scratch("pool-one");
    let src = results("lane_200k_seeds_70_99");
    let text = pool(&[&src.join("table.csv")], &[], &dir);
    let original = fs::read_to_string(src.join("report.md")).unwrap();
    for start in
        ["## Verdict", "## Rate fluctuations", "## Per-seed values", "## Table IV — lane change (final policy)"]
    {
        assert_eq!(section(&text, start), section(&original, start), "{start}");
    }
    let outcome = |t: &str| t[t.find("**Outcome**").unwrap()..].split("\n\n## ").next().unwrap().to_string();
    assert_eq!(outcome(&text), outcome(&original));
    assert_eq!(fs::read(dir.join("table.csv")).unwrap(), fs::read(src.join("table.csv")).unwrap());
    assert!(text.contains("| lane change | DDPG-qua-pi2 | 70–99 | 30 | 200000 |"), "{text}");
    // The per-seed dot plot the report embeds: one dot per run and policy, 240 in all.
    let svg = fs::read_to_string(dir.join("figures/seeds_lane.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.matches("<circle").count() >= 240, "{}", svg.len());
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_split_table_pools_back_to_the_whole_and_shared_runs_count_once() {
    let dir = scratch("pool-split");
    let table = results("lane_200k_seeds_70_99").join("table.csv");
    let low = table_subset(&table, &dir.join("low.csv"), |_, l| seed_of(l).is_none_or(|s| s < 85));
    let high = table_subset(&table, &dir.join("high.csv"), |_, l| seed_of(l).is_none_or(|s| s >= 80));
    let whole = pool(&[&table], &[], &dir.join("whole"));
    let parts = pool(&[&high, &low], &[], &dir.join("parts"));
    for start in ["**Outcome**", "## Verdict", "## Per-seed values"] {
        assert_eq!(section(&parts, start), section(&whole, start), "{start}");
    }
    assert_eq!(fs::read(dir.join("parts/table.csv")).unwrap(), fs::read(dir.join("whole/table.csv")).unwrap());
    // Seeds 80–84 of four methods are in both parts.
    assert!(parts.contains("- 20 runs appear in more than one table"), "{parts}");
    let _ = fs::remove_dir_all(&dir);
}

/// `line` with the cell of column `name` (as `header` names them) set to `value`.
fn with_cell(header: &str, line: &str, name: &str, value: &str) -> String {
    let i = header.split(',').position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"));
    let mut cells: Vec<&str> = line.split(',').collect();
    cells[i] = value;
    cells.join(",")
}

#[test]
fn pool_refuses_mixed_experiments_and_names_the_file_and_line() {
    let dir = scratch("pool-refusals");
    let table = results("lane_200k_seeds_70_99").join("table.csv");
    let text = fs::read_to_string(&table).unwrap();
    let header = text.lines().next().unwrap().to_string();
    // Index among the lines of the first run row (lane qua seed 70); the file's line numbers
    // count from 1.
    let first = text.lines().position(|l| seed_of(l).is_some()).unwrap();
    let at = format!("line {}", first + 1);
    // A copy of the table with the cell `name` of the lines `which` accepts set to `value`.
    let edit = |file: &str, which: &dyn Fn(usize, &str) -> bool, name: &str, value: &str| -> String {
        let body: Vec<String> = text
            .lines()
            .enumerate()
            .map(|(i, l)| if which(i, l) { with_cell(&header, l, name, value) } else { l.to_string() })
            .collect();
        let p = dir.join(file);
        fs::write(&p, body.join("\n") + "\n").unwrap();
        p.display().to_string()
    };
    let only_first = |i: usize, _: &str| i == first;
    let t = table.display().to_string();
    let out = dir.join("out").display().to_string();

    // The same seed with another digest: both places named.
    let other = edit("digest.csv", &only_first, "params_digest", "0000000000000000");
    refused(
        &["pool", &t, &other, "--out", &out],
        &[&format!("digest.csv: {at}"), "params_digest", &format!("table.csv: {at}")],
    );
    // Another step budget for some runs of one method.
    let late = |_: usize, l: &str| l.starts_with("lane,qua,") && seed_of(l).is_some_and(|s| s >= 85);
    let budget = edit("budget.csv", &late, "env_steps_budget", "150000");
    refused(&["pool", &budget, "--out", &out], &["budget.csv: line", "150000"]);
    // A config hash that is not the built-in configuration's.
    let hash = edit("hash.csv", &only_first, "config_hash", &"0".repeat(64));
    refused(&["pool", &hash, "--out", &out], &[&format!("hash.csv: {at}"), "lane qua seed 70", "--set"]);
    // Runs trained without an override the pool is told of; a prefix that names no model.
    refused(
        &["pool", &t, "--set", "lane:ddpg.critic_lr=3e-4", "--out", &out],
        &[&at, "--set lane:ddpg.critic_lr=3e-4"],
    );
    refused(&["pool", &t, "--set", "mars:ddpg.gamma=0.9", "--out", &out], &["unknown model prefix `mars:`"]);
    // An optimum that differs between two tables.
    let opt = edit("optimum.csv", &|_, l| l.starts_with("lane,optimal-qua,"), "final_episodic_reward", "-3.79");
    refused(&["pool", &t, &opt, "--out", &out], &["optimum.csv: line 2", "optimum lane-qua"]);
    // Not a table; a bad number; a bad method; no file; no table at all.
    let not = dir.join("not.csv");
    fs::write(&not, text.replacen("params_digest", "digest", 1)).unwrap();
    refused(&["pool", &not.display().to_string(), "--out", &out], &["not.csv: line 1", "`digest`", "`params_digest`"]);
    let num = edit("num.csv", &only_first, "env_steps_budget", "2e5x");
    refused(
        &["pool", &num, "--out", &out],
        &[&format!("num.csv: {at}"), "`env_steps_budget`", "`2e5x` is not a number"],
    );
    let method = edit("method.csv", &only_first, "method", "quad");
    refused(&["pool", &method, "--out", &out], &[&format!("method.csv: {at}"), "`quad` is not a method"]);
    refused(&["pool", &dir.join("missing.csv").display().to_string(), "--out", &out], &["missing.csv"]);
    refused(&["pool", "--out", &out], &["TABLE.csv"]);
    assert!(!dir.join("out").exists(), "a refused pool writes nothing");
    let _ = fs::remove_dir_all(&dir);
}

/// The committed pooled reports (docs/results/*_pooled/) are what `pool` writes today from the
/// committed tables their first line names: they need no run directory, so every session can
/// regenerate them, and a change to the report's text or statistics shows here.
#[test]
fn committed_pooled_reports_are_what_pool_writes_today() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut checked = 0;
    for entry in fs::read_dir(root.join("docs/results")).unwrap() {
        let dir = entry.unwrap().path();
        if !dir.file_name().unwrap().to_string_lossy().ends_with("_pooled") {
            continue;
        }
        let committed = fs::read_to_string(dir.join("report.md")).unwrap();
        let command = committed.lines().nth(2).and_then(|l| l.split('`').nth(1)).expect("the command on line 3");
        let words: Vec<&str> = command.split_whitespace().collect();
        let out_at = words.iter().position(|w| *w == "--out").expect("--out");
        let tables: Vec<PathBuf> = words[2..out_at].iter().map(|t| root.join(t)).collect();
        let refs: Vec<&Path> = tables.iter().map(|p| p.as_path()).collect();
        let scratch_dir = scratch(&format!("pool-committed-{checked}"));
        let today = pool(&refs, &[], &scratch_dir);
        // The first lines name the command and the tables' paths; the rest must be equal.
        let body = |t: &str| t.split("\n| Model | Method | seeds |").nth(1).map(str::to_string);
        assert_eq!(body(&today), body(&committed), "{}", dir.display());
        assert!(body(&today).is_some());
        assert_eq!(fs::read(scratch_dir.join("table.csv")).unwrap(), fs::read(dir.join("table.csv")).unwrap());
        let _ = fs::remove_dir_all(&scratch_dir);
        checked += 1;
    }
    assert!(checked >= 3, "the pooled reports of session 26 are committed");
}

/// Runs trained with a `--set` pool only when the pool is told of it: session 21–22's lane runs
/// at 4 updates a step, seeds 0–9 and 10–29.
#[test]
fn runs_trained_with_an_override_pool_with_that_override() {
    let dir = scratch("pool-set");
    let utd = results("updates_per_step");
    let (a, b) = (utd.join("lane_utd_4/table.csv"), utd.join("lane_utd_4_seeds_10_29/table.csv"));
    let out = dir.join("out").display().to_string();
    let (a_s, b_s) = (a.display().to_string(), b.display().to_string());
    refused(&["pool", &a_s, &b_s, "--out", &out], &["lane_utd_4/table.csv: line 6", "lane qua seed 0"]);
    let text = pool(&[&a, &b], &["--set", "lane:train.updates_per_round=4"], &dir.join("out"));
    assert!(text.contains("at its step budget and `--set lane:train.updates_per_round=4`"), "{text}");
    assert!(text.contains("| lane change | DDPG-qua-pi2 | 0–29 | 30 | 50000 |"), "{text}");
    let _ = fs::remove_dir_all(&dir);
}
