//! Bad input never crashes: every key of both default configs (`configs/acc.toml`,
//! `configs/lane.toml`) is perturbed — huge, zero, negative, NaN, ±inf, tiny, the wrong type,
//! another enum variant, missing, an unknown key beside it — and each case must either load and
//! train one short episode or be refused with a message naming that key. A panic fails the case;
//! an abort (a failed allocation) would kill the test binary. The fixed perturbations are
//! enumerated exhaustively; proptest adds random values on random keys.

use std::panic::{catch_unwind, AssertUnwindSafe};

use pireward::train::Trainer;
use pireward::{Env, EnvKind, RewardKind};
use proptest::prelude::*;
use toml::Value;

use super::{default_text, from_value};

/// One step of a path into the TOML tree.
#[derive(Clone, Debug)]
enum Seg {
    Key(String),
    Index(usize),
}

/// The dotted key of a path, as the loader's messages spell it (`model.initial_state[2]`).
fn dotted(path: &[Seg]) -> String {
    let mut s = String::new();
    for seg in path {
        match seg {
            Seg::Key(k) if s.is_empty() => s.push_str(k),
            Seg::Key(k) => {
                s.push('.');
                s.push_str(k);
            }
            Seg::Index(i) => s.push_str(&format!("[{i}]")),
        }
    }
    s
}

/// Every table, key and array element below `v` (the root excluded), parents before children.
fn paths(v: &Value, prefix: &mut Vec<Seg>, out: &mut Vec<Vec<Seg>>) {
    match v {
        Value::Table(t) => {
            for (k, child) in t {
                prefix.push(Seg::Key(k.clone()));
                out.push(prefix.clone());
                paths(child, prefix, out);
                prefix.pop();
            }
        }
        Value::Array(a) => {
            for (i, child) in a.iter().enumerate() {
                prefix.push(Seg::Index(i));
                out.push(prefix.clone());
                paths(child, prefix, out);
                prefix.pop();
            }
        }
        _ => {}
    }
}

fn node_mut<'a>(root: &'a mut Value, path: &[Seg]) -> &'a mut Value {
    path.iter().fold(root, |node, seg| match seg {
        Seg::Key(k) => node.get_mut(k.as_str()).expect("the path was read off this tree"),
        Seg::Index(i) => node.get_mut(*i).expect("the path was read off this tree"),
    })
}

/// What is done to the node at a path.
#[derive(Clone, Debug)]
enum Perturbation {
    /// Replace the value.
    Set(Value),
    /// Remove the key or array element.
    Remove,
    /// Add an unknown key to the table at the path.
    AddUnknown,
}

/// The fixed perturbations of a node, by the type of its default value.
fn perturbations(v: &Value) -> Vec<Perturbation> {
    use Perturbation::*;
    let mut p: Vec<Perturbation> = Vec::new();
    let floats = [1e300, f64::MAX, 0.0, -0.0, -1.0, -1e300, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e-300, 1.5];
    let ints = [i64::MAX, 1 << 40, 99_999_999_999, 100_000_000, 0, 1, -1, i64::MIN];
    match v {
        Value::Integer(_) | Value::Float(_) => {
            p.extend(floats.iter().map(|&f| Set(Value::Float(f))));
            p.extend(ints.iter().map(|&i| Set(Value::Integer(i))));
        }
        Value::Boolean(b) => p.extend([Set(Value::Boolean(!b)), Set(Value::Integer(1))]),
        Value::String(_) => {
            let words = ["acc", "lane", "ddpg", "td3", "symmetric", "affine", "base", "variant", "", "bogus"];
            p.extend(words.iter().map(|w| Set(Value::String((*w).into()))));
            p.push(Set(Value::Integer(0)));
        }
        Value::Array(a) => {
            p.push(Set(Value::Array(Vec::new())));
            let mut longer = a.clone();
            longer.extend(a.first().cloned());
            p.push(Set(Value::Array(longer)));
            p.push(Set(Value::Integer(3)));
        }
        Value::Table(_) => p.extend([Set(Value::Table(toml::Table::new())), Set(Value::Integer(5)), AddUnknown]),
        Value::Datetime(_) => {}
    }
    // Wrong types every node can take, and removal.
    p.extend([Set(Value::String("x".into())), Set(Value::Boolean(true)), Remove]);
    p.push(Set(Value::Array(vec![Value::String("x".into())])));
    p
}

fn apply(root: &mut Value, path: &[Seg], p: &Perturbation) {
    match p {
        Perturbation::Set(v) => *node_mut(root, path) = v.clone(),
        Perturbation::AddUnknown => {
            if let Some(t) = node_mut(root, path).as_table_mut() {
                t.insert("no_such_key".into(), Value::Integer(1));
            }
        }
        Perturbation::Remove => {
            let (last, parent) = path.split_last().expect("paths are non-empty");
            match (node_mut(root, parent), last) {
                (Value::Table(t), Seg::Key(k)) => {
                    t.remove(k);
                }
                (Value::Array(a), Seg::Index(i)) => {
                    a.remove(*i);
                }
                _ => unreachable!("a path's parent holds its last segment"),
            }
        }
    }
}

/// How one case ended (a panic is caught and reported as a failure by the caller).
#[derive(Debug, PartialEq)]
enum Outcome {
    /// Refused by the loader or `Config::validate`, naming the key.
    Refused,
    /// Loaded and trained one horizon of steps.
    Trained,
    /// Loaded, and training stopped with `Error::NonFinite` (extreme physical values overflow).
    TrainingError,
}

/// The default config of `env` with a tiny budget: one horizon of steps, evaluated once, a few
/// updates.
fn base(env: EnvKind) -> Value {
    let mut v: Value = default_text(env).parse().expect("the default config is TOML");
    let horizon = v["model"]["horizon"].as_integer().expect("model.horizon is an integer");
    v["train"]["env_steps"] = Value::Integer(horizon);
    v["train"]["eval_every_steps"] = Value::Integer(horizon);
    // Warm up for all but the last few steps, so the learner's update runs a few times.
    v["ddpg"]["warmup_steps"] = Value::Integer(horizon - 4);
    v
}

/// Whether `msg` names `key` as a whole dotted key: not as part of a longer name (`env` is not
/// named by `envelope`), but a sub-key counts (`model[0]`, `model.dt_s`: a replacement that holds
/// elements may be refused at one of them).
fn names(msg: &str, key: &str) -> bool {
    let is_name = |c: char| c.is_ascii_alphanumeric() || c == '_';
    msg.match_indices(key).any(|(i, _)| {
        let before = msg[..i].chars().next_back().is_none_or(|c| !is_name(c) && c != '.');
        let after = msg[i + key.len()..].chars().next().is_none_or(|c| !is_name(c));
        before && after
    })
}

/// Load `value`; on refusal check that the message names `path`; else train one short episode.
fn run_case(value: Value, path: &[Seg], p: &Perturbation, kind: RewardKind) -> std::result::Result<Outcome, String> {
    let key = dotted(path);
    let cfg = match from_value(value, "(case)") {
        Err(e) => {
            let msg = format!("{e:#}");
            // A removed key is reported by serde as "missing field `leaf`" at its parent, and a
            // removed or added array element as a wrong length of the array.
            let leaf = match (p, path.last()) {
                (Perturbation::Remove, Some(Seg::Key(k))) => format!("`{k}`"),
                (Perturbation::Remove, Some(Seg::Index(_))) => format!("`{}`", dotted(&path[..path.len() - 1])),
                (Perturbation::AddUnknown, _) => "`no_such_key`".to_string(),
                _ => format!("`{key}`"),
            };
            // A number out of its key's range may be refused under a key it must agree with
            // (`model.u_min < model.u_max`): the message then names both.
            let names_key = names(&msg, &key) || msg.contains(&leaf);
            return if names_key {
                Ok(Outcome::Refused)
            } else {
                Err(format!("refused without naming `{key}`: {msg}"))
            };
        }
        Ok(cfg) => cfg,
    };
    let env = Env::from_config(&cfg).map_err(|e| format!("validated but Env::from_config failed: {e}"))?;
    match cfg.ddpg.precision {
        pireward::config::Precision::F64 => train_briefly::<f64>(&cfg, &env, kind),
        pireward::config::Precision::F32 => train_briefly::<f32>(&cfg, &env, kind),
    }
}

/// Train a loaded configuration to its budget with a learner of precision `F`.
fn train_briefly<F: pireward::nn::Float>(
    cfg: &pireward::Config,
    env: &Env,
    kind: RewardKind,
) -> std::result::Result<Outcome, String> {
    let mut trainer = Trainer::<F>::new(cfg, env, kind, 7);
    let mut stepper = trainer.local_stepper(cfg, env);
    while !trainer.is_done(cfg) {
        match trainer.run_round(cfg, env, &mut stepper) {
            Ok(_) => {}
            // Runaway numbers from extreme physical values are reported, not crashed on.
            Err(pireward::Error::NonFinite { .. }) => return Ok(Outcome::TrainingError),
            Err(e) => return Err(format!("validated but training failed: {e}")),
        }
    }
    Ok(Outcome::Trained)
}

/// Run one case with panics caught; return the outcome or a description of the failure.
fn case(env: EnvKind, path: &[Seg], p: &Perturbation, kind: RewardKind) -> std::result::Result<Outcome, String> {
    let mut value = base(env);
    apply(&mut value, path, p);
    let what = format!("{} `{}` {:?} ({})", env.name(), dotted(path), p, kind.name());
    match catch_unwind(AssertUnwindSafe(|| run_case(value, path, p, kind))) {
        Ok(Ok(outcome)) => Ok(outcome),
        Ok(Err(msg)) => Err(format!("{what}: {msg}")),
        Err(_) => Err(format!("{what}: panicked")),
    }
}

fn all_paths(env: EnvKind) -> Vec<Vec<Seg>> {
    let mut out = Vec::new();
    paths(&base(env), &mut Vec::new(), &mut out);
    out
}

#[test]
fn every_key_of_both_default_configs_perturbed_loads_and_trains_or_is_refused_by_name() {
    let (mut tried, mut refused, mut trained, mut training_errors) = (0, 0, 0, 0);
    let mut failures = Vec::new();
    // Keys whose extreme values (1e300, f64::MAX, 1e-300) validate but overflow in training; the
    // core stops those runs with `Error::NonFinite`, not a panic.
    let mut error_keys = std::collections::BTreeSet::new();
    for env in [EnvKind::Acc, EnvKind::Lane] {
        // Unknown keys at the top level, beside the sections.
        let mut cases: Vec<(Vec<Seg>, Perturbation)> = vec![(Vec::new(), Perturbation::AddUnknown)];
        for path in all_paths(env) {
            let node = node_mut(&mut base(env), &path).clone();
            cases.extend(perturbations(&node).into_iter().map(|p| (path.clone(), p)));
        }
        for (path, p) in cases {
            let kind = RewardKind::METHODS[tried % RewardKind::METHODS.len()];
            tried += 1;
            match case(env, &path, &p, kind) {
                Ok(Outcome::Refused) => refused += 1,
                Ok(Outcome::Trained) => trained += 1,
                Ok(Outcome::TrainingError) => {
                    training_errors += 1;
                    error_keys.insert(format!("{}:{}", env.name(), dotted(&path)));
                }
                Err(f) => failures.push(f),
            }
        }
    }
    eprintln!(
        "perturbed configs: {tried} cases, {refused} refused by name, {trained} trained one horizon of steps, \
         {training_errors} stopped training with a non-finite error (keys: {})",
        error_keys.into_iter().collect::<Vec<_>>().join(", ")
    );
    assert!(failures.is_empty(), "{} of {tried} cases failed:\n{}", failures.len(), failures.join("\n"));
    assert!(trained > 0 && refused > 0, "both outcomes must occur");
}

/// Any TOML scalar: every f64 bit pattern class, every i64, small integers, short strings, bools.
fn any_scalar() -> impl Strategy<Value = Value> {
    prop_oneof![
        any::<f64>().prop_map(Value::Float),
        (-1e6f64..1e6).prop_map(Value::Float),
        any::<i64>().prop_map(Value::Integer),
        (-2i64..3).prop_map(Value::Integer),
        "[a-z0-9]{0,6}".prop_map(Value::String),
        any::<bool>().prop_map(Value::Boolean),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1024, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn a_random_value_on_a_random_key_loads_and_trains_or_is_refused_by_name(
        lane in any::<bool>(),
        pick in any::<prop::sample::Index>(),
        value in any_scalar(),
        kind in prop::sample::select(RewardKind::METHODS.to_vec()),
    ) {
        let env = if lane { EnvKind::Lane } else { EnvKind::Acc };
        let paths = all_paths(env);
        let path = pick.get(&paths);
        let outcome = case(env, path, &Perturbation::Set(value), kind);
        prop_assert!(outcome.is_ok(), "{}", outcome.unwrap_err());
    }
}
