//! `pireward train --init-from DIR` (docs/spec.md §8.1 f, beyond the paper): the warm-started run
//! begins with exactly the source run's networks (with no update its parameter digest is the
//! source's), trains the same bits in-process and with worker processes, records its source in
//! `init_from.json`, and refuses a source of another model or shape and `--resume`.

use std::path::Path;

use crate::common::{ok, refused, run, scratch, stdout};

const SMOKE_ACC: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/smoke/acc.toml");

/// `pireward train` on the smoke ACC config into `out`; returns (params_digest, curve_digest).
fn train(reward: &str, out: &Path, extra: &[&str]) -> (String, String) {
    let mut args = vec!["train", "--env", "acc", "--reward", reward, "--config", SMOKE_ACC, "--out"];
    let out = out.to_str().unwrap();
    args.push(out);
    args.extend_from_slice(extra);
    let o = run(&args);
    ok(&o);
    let text = stdout(&o);
    let field = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(name).map(|v| v.trim().to_string()))
            .unwrap_or_else(|| panic!("no {name} in:\n{text}"))
    };
    (field("params_digest"), field("curve_digest"))
}

#[test]
fn a_warm_start_begins_with_the_source_networks_and_is_reproducible() {
    let root = scratch("warm-start");
    let source = root.join("qua");
    let (source_params, _) = train("qua", &source, &[]);
    let src = source.to_str().unwrap();

    // No update at all (the whole budget is warm-up): the networks are the source's, bit for bit.
    let (untouched, _) = train(
        "pi1",
        &root.join("untouched"),
        &["--init-from", src, "--set", "ddpg.warmup_steps=1000000", "--env-steps", "150"],
    );
    assert_eq!(untouched, source_params, "the warm start loads exactly the source's parameters");
    let provenance = std::fs::read_to_string(root.join("untouched/init_from.json")).unwrap();
    assert!(provenance.contains(&source_params) && provenance.contains("\"source_reward\": \"qua\""), "{provenance}");

    // Fine-tuning: the same bits in-process and with two worker processes, not a fresh run's.
    let in_process = train("pi1", &root.join("pi1-local"), &["--init-from", src]);
    let workers = train("pi1", &root.join("pi1-workers"), &["--init-from", src, "--workers", "2"]);
    assert_eq!(in_process, workers);
    let fresh = train("pi1", &root.join("pi1-fresh"), &[]);
    assert_ne!(in_process.0, fresh.0, "the warm start changed nothing");

    // Refusals name the cause.
    let args = |extra: &[&str]| {
        let mut a =
            vec!["train", "--env", "acc", "--reward", "pi1", "--config", SMOKE_ACC, "--init-from", src, "--out"];
        a.extend_from_slice(extra);
        a.iter().map(|s| s.to_string()).collect::<Vec<String>>()
    };
    let out = root.join("refused");
    let out = out.to_str().unwrap();
    refused(&args(&[out, "--resume"]), &["--init-from", "--resume"]);
    refused(&args(&[out, "--set", "ddpg.hidden=[8, 8]"]), &["--init-from", "actor sizes"]);
    refused(
        &["train", "--env", "lane", "--reward", "pi1", "--init-from", src, "--out", out],
        &["the source is a run of `acc`"],
    );
    refused(&args(&[root.join("pi1-local").to_str().unwrap()]), &["already holds a run"]);
}
