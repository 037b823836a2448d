//! `pireward budgets` on the committed results (docs/results/): at every budget the verdicts are
//! those the committed report of the same runs states (final and best policies, both models);
//! a seed in two tables of one budget counts once; two budgets of one method are refused by
//! `pool` with a pointer here; and a run trained with other settings is refused with its file
//! and line.

use std::fs;
use std::path::{Path, PathBuf};

use crate::common::{ok, refused, run, scratch};

fn results(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/results").join(name)
}

fn table(name: &str) -> String {
    results(name).join("table.csv").display().to_string()
}

/// Run `budgets` over the committed `names` into `out`; return budgets.csv's rows as maps.
fn budgets(names: &[&str], out: &Path) -> Vec<std::collections::BTreeMap<String, String>> {
    let mut args: Vec<String> = vec!["budgets".into()];
    args.extend(names.iter().map(|n| table(n)));
    args.extend(["--out".into(), out.display().to_string()]);
    ok(&run(&args));
    let mut reader = csv::Reader::from_path(out.join("budgets.csv")).unwrap();
    let header = reader.headers().unwrap().clone();
    reader
        .records()
        .map(|r| header.iter().map(String::from).zip(r.unwrap().iter().map(String::from)).collect())
        .collect()
}

/// The verdicts of a committed report's **Outcome** lines: (model title, policy, claim) → the
/// verdict's text.
fn outcomes(report: &str) -> Vec<(String, String, String, String)> {
    let mut out = Vec::new();
    for line in report.lines().filter(|l| l.starts_with("- ") && l.contains(" policy: ")) {
        let (head, list) = line[2..].split_once(" policy: ").unwrap();
        let (model, policy) = head.split_once(", ").unwrap();
        for item in
            list.split("; DDPG").enumerate().map(|(i, s)| if i == 0 { s.to_string() } else { format!("DDPG{s}") })
        {
            let Some((claim, verdict)) = item.split_once(" — **") else { continue };
            let verdict = verdict.trim_end_matches("**").to_string();
            out.push((model.to_string(), policy.to_string(), claim.to_string(), verdict));
        }
    }
    out
}

/// The claim sentence of a budgets.csv key, as the report states it.
fn claim_text(key: &str) -> String {
    let label = |m: &str| if m == "iasa" { "DDPG-IASA".to_string() } else { format!("DDPG-qua-{m}") };
    match key.split_once(' ') {
        Some((m, "error")) => format!("{} cuts qua's steady-state error at little reward cost", label(m)),
        Some(("abs", "jerk")) => "DDPG-abs fluctuates more than DDPG-qua".into(),
        Some((m, "vs abs")) => format!("{} avoids DDPG-abs's jerky control", label(m)),
        _ => panic!("unknown claim key {key}"),
    }
}

/// Every verdict of budgets.csv for `env` at `steps` against the Outcome lines of `report`; with
/// `all_stated` the report must state every claim (reports written before session 16 lack the
/// "avoids abs's jerky control" lines).
fn check_against(
    rows: &[std::collections::BTreeMap<String, String>],
    env: &str,
    steps: &str,
    report: &Path,
    all_stated: bool,
) -> usize {
    let text = fs::read_to_string(report).unwrap();
    let title = if env == "acc" { "ACC" } else { "lane change" };
    let stated = outcomes(&text);
    let mut checked = 0;
    for r in rows.iter().filter(|r| r["env"] == env && r["env_steps"] == steps) {
        if r["verdict"] == "—" {
            continue;
        }
        let claim = claim_text(&r["claim"]);
        let Some(found) = stated.iter().find(|(m, p, c, _)| m == title && *p == r["policy"] && *c == claim) else {
            assert!(!all_stated, "{}: no outcome for {title} {} {claim}", report.display(), r["policy"]);
            continue;
        };
        let v = &r["verdict"];
        assert!(
            found.3 == *v || found.3.starts_with(&format!("{v} (")),
            "{env} {steps} {} {claim}: budgets says {v}, {} says {}",
            r["policy"],
            report.display(),
            found.3
        );
        checked += 1;
    }
    checked
}

#[test]
fn every_budget_gives_the_verdicts_of_its_committed_report() {
    let dir = scratch("budgets-all");
    let names = [
        "default_pooled",
        "acc_160k_30_seeds",
        "acc_320k_pooled",
        "acc_480k_pooled",
        "acc_640k_pooled",
        "lane_150k_pooled",
        "lane_200k_pooled",
    ];
    let rows = budgets(&names, &dir);
    let mut checked = 0;
    for (env, steps, name) in [
        ("acc", "80000", "default_pooled"),
        ("lane", "50000", "default_pooled"),
        ("acc", "160000", "acc_160k_30_seeds"),
        ("acc", "320000", "acc_320k_pooled"),
        ("acc", "480000", "acc_480k_pooled"),
        ("acc", "640000", "acc_640k_pooled"),
        ("lane", "150000", "lane_150k_pooled"),
        ("lane", "200000", "lane_200k_pooled"),
    ] {
        checked += check_against(&rows, env, steps, &results(name).join("report.md"), name != "acc_160k_30_seeds");
    }
    // On each policy: five claims, six where IASA ran (ACC 1× and 4×, lane 1× and 4×), the
    // three that ACC 2×'s older report states, and ACC 6×'s one (only qua and pi2 ran).
    assert_eq!(checked, 2 * (6 + 6 + 3 + 6 + 1 + 5 + 5 + 6));
    // The multiple of the default, and the numbers behind a verdict.
    let pi2 = rows
        .iter()
        .find(|r| {
            r["env"] == "acc" && r["env_steps"] == "640000" && r["policy"] == "final" && r["claim"] == "pi2 error"
        })
        .unwrap();
    assert_eq!((pi2["multiple"].as_str(), pi2["verdict"].as_str()), ("8", "reproduced"));
    let p: f64 = pi2["p_1"].parse().unwrap();
    let report = fs::read_to_string(results("acc_640k_pooled").join("report.md")).unwrap();
    assert!(report.contains(&format!("DDPG-qua-pi2: P(sse < qua's) = {p:.2} [")), "{p}");
    let md = fs::read_to_string(dir.join("budgets.md")).unwrap();
    assert!(md.contains("| 640000 steps (8×) |"), "{md}");
    assert!(md.contains("![ACC: final policies at each budget"), "{md}");
    for env in ["acc", "lane"] {
        let svg = fs::read_to_string(dir.join(format!("figures/budgets_{env}.svg"))).unwrap();
        assert!(svg.starts_with("<svg") && svg.matches("<circle").count() >= 12, "{env}: {}", svg.len());
    }
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_seed_in_two_tables_of_one_budget_counts_once() {
    let dir = scratch("budgets-overlap");
    // Seeds 60–89 are in both tables, with the same digests.
    let rows = budgets(&["acc_640k_seeds_60_89", "acc_640k_seeds_60_109"], &dir);
    let n = check_against(&rows, "acc", "640000", &results("acc_640k_seeds_60_109").join("report.md"), true);
    assert!(n >= 10, "{n}");
    let md = fs::read_to_string(dir.join("budgets.md")).unwrap();
    assert!(md.contains("(120 rows in more than one table, counted once)"), "{md}");
    assert!(md.contains("qua 50 (seeds 60–109)"), "{md}");
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn pool_points_to_budgets_and_other_settings_are_refused() {
    let dir = scratch("budgets-refused");
    let out = dir.join("out").display().to_string();
    let (a, b) = (table("acc_320k_pooled"), table("acc_640k_pooled"));
    refused(&["pool", &a, &b, "--out", &out], &["different budgets", "pireward budgets"]);
    // Runs with four updates a step: their config_hash is not the built-in configuration's.
    let utd = results("updates_per_step/lane_utd_4").join("table.csv").display().to_string();
    refused(&["budgets", &a, &utd, "--out", &out], &["lane_utd_4/table.csv: line", "--set"]);
    refused(&["budgets", "--out", &out], &["TABLE.csv"]);
    let _ = fs::remove_dir_all(&dir);
}

/// docs/results/budgets/ is what `pireward budgets` writes today from the committed tables its
/// first lines name (the command is on line 3): budgets.csv byte for byte, budgets.md from its
/// first model section on (the lines before name the tables' paths as given).
#[test]
fn the_committed_budget_tables_are_what_budgets_writes_today() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = root.join("docs/results/budgets");
    let committed = fs::read_to_string(dir.join("budgets.md")).unwrap();
    let command = committed.lines().nth(2).and_then(|l| l.split('`').nth(1)).expect("the command on line 3");
    let words: Vec<&str> = command.split_whitespace().collect();
    let out_at = words.iter().position(|w| *w == "--out").expect("--out");
    let names: Vec<String> = words[2..out_at]
        .iter()
        .map(|t| t.strip_prefix("docs/results/").and_then(|t| t.strip_suffix("/table.csv")).unwrap().to_string())
        .collect();
    assert!(names.len() >= 7, "{names:?}");
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let scratch_dir = scratch("budgets-committed");
    budgets(&refs, &scratch_dir);
    let today = fs::read_to_string(scratch_dir.join("budgets.md")).unwrap();
    let body = |t: &str| t.split_once("\n## ").map(|(_, b)| b.to_string());
    assert!(body(&today).is_some());
    assert_eq!(body(&today), body(&committed));
    assert_eq!(fs::read(scratch_dir.join("budgets.csv")).unwrap(), fs::read(dir.join("budgets.csv")).unwrap());
    assert_eq!(fs::read(scratch_dir.join("slips.csv")).unwrap(), fs::read(dir.join("slips.csv")).unwrap());
    let _ = fs::remove_dir_all(&scratch_dir);
}

/// The slip of every run is its table row's `100 · (best − final) / |best|` of the evaluated
/// episodic reward, never negative, and the slip table's median and count are those of the runs.
#[test]
fn the_slips_are_the_tables_final_against_best() {
    let dir = scratch("budgets-slips");
    budgets(&["acc_640k_pooled"], &dir);
    // The committed table: (method, seed) → (final, best) episodic reward.
    let mut reader = csv::Reader::from_path(results("acc_640k_pooled").join("table.csv")).unwrap();
    let header = reader.headers().unwrap().clone();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let (m, s, f, b) = (col("method"), col("seed"), col("final_episodic_reward"), col("best_episodic_reward"));
    let mut table = std::collections::BTreeMap::new();
    for r in reader.records() {
        let r = r.unwrap();
        if let (Ok(last), Ok(best)) = (r[f].parse::<f64>(), r[b].parse::<f64>()) {
            table.insert((r[m].to_string(), r[s].to_string()), (last, best));
        }
    }
    let mut reader = csv::Reader::from_path(dir.join("slips.csv")).unwrap();
    let mut per_method: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    for r in reader.records() {
        let r = r.unwrap();
        let (last, best) = table[&(r[2].to_string(), r[3].to_string())];
        let slip: f64 = r[7].parse().unwrap();
        assert_eq!(slip, 100.0 * (best - last) / best.abs(), "{r:?}");
        assert!(slip >= 0.0, "{r:?}");
        per_method.entry(r[2].to_string()).or_default().push(slip);
    }
    assert_eq!(per_method.values().map(Vec::len).sum::<usize>(), 220);
    let md = fs::read_to_string(dir.join("budgets.md")).unwrap();
    let row = md.lines().find(|l| l.starts_with("| 640000 steps") && l.contains(" over 10 %")).expect("the slip row");
    // P(slip_pi2 < slip_qua): the Mann–Whitney probability, ties counted as one half.
    let (pi2, qua) = (&per_method["pi2"], &per_method["qua"]);
    let wins: f64 = pi2
        .iter()
        .flat_map(|x| {
            qua.iter().map(move |y| {
                if x < y {
                    1.0
                } else if x == y {
                    0.5
                } else {
                    0.0
                }
            })
        })
        .sum();
    let p = wins / (pi2.len() * qua.len()) as f64;
    assert!(row.contains(&format!("P(< qua's) {p:.2} [")), "{p} in {row}");
    for (method, mut xs) in per_method {
        xs.sort_by(f64::total_cmp);
        let n = xs.len();
        let median = if n % 2 == 1 { xs[n / 2] } else { 0.5 * (xs[n / 2 - 1] + xs[n / 2]) };
        let over = xs.iter().filter(|&&x| x > 10.0).count();
        let cell = format!("{median:.1} % [");
        assert!(
            row.contains(&cell) && row.contains(&format!("{over} of {n} over 10 %")),
            "{method}: {cell} {over}/{n} in {row}"
        );
    }
    let _ = fs::remove_dir_all(&dir);
}
