//! The configuration contract: the canonical TOML text of both default configs (what a run
//! directory's `config.toml` holds and its config hash is taken over) is unchanged and
//! round-trips; the model is one `Vehicle` (no config names one model and carries the other's
//! section); and every size bound of `Config::validate` accepts its limit and refuses one past it
//! with a message naming that key.

use pireward::config::limits;
use pireward::{Config, EnvKind, Error, Vehicle};
use sha2::{Digest, Sha256};

use crate::common::config;

/// The canonical text, as the harness's `config::to_text` writes it.
fn canonical(cfg: &Config) -> String {
    toml::to_string(cfg).expect("a Config serialises")
}

fn sha256_hex(text: &str) -> String {
    Sha256::digest(text.as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
}

/// SHA-256 of the canonical text of `configs/acc.toml` and `configs/lane.toml`. Run directories
/// hash this text (plus reward and seed): if it changes, every existing run directory stops
/// resuming. Never re-mint these to make a change pass; make the text match instead. Re-minted
/// once, on purpose, when the budget moved to environment steps (issue 13: `train.episodes`,
/// `eval_every`, `checkpoint_every` became `train.env_steps`, `eval_every_steps`,
/// `checkpoint_every_steps`): runs of episode budgets are other runs. Re-minted again when
/// session 4's search under the all-variant rule (docs/recipe.md) turned on the PI-weight ramp
/// (`pi.omega4_ramp_fraction = 0.5`, both models) and the Huber critic loss (lane change): pi1
/// and pi2 runs (ACC) and every run (lane change) at the old defaults are other runs; ACC's qua,
/// abs and IASA runs keep their hashes (`[pi]` enters only pi1's and pi2's). Re-minted (lane
/// change only) when session 5 set the lane change's `ddpg.critic_lr` to 1e-4 (the critic-lr
/// check on session 4's recipe won under the same rule, docs/recipe.md).
const CANONICAL_SHA256: [(EnvKind, &str); 2] = [
    (EnvKind::Acc, "7e369a6cb86f993257900a56db558c5998d1fec8655ac982e71a51a880051de1"),
    (EnvKind::Lane, "1850da2e8edc84471dfa9b6f3727275dd20f8c87dab7515309ab0bbdbc856f4c"),
];

#[test]
fn canonical_text_of_the_default_configs_is_unchanged_and_round_trips() {
    for (env, want) in CANONICAL_SHA256 {
        let cfg = config(env);
        let text = canonical(&cfg);
        assert_eq!(sha256_hex(&text), want, "{}: canonical text changed:\n{text}", env.name());
        assert!(text.starts_with(&format!("env = \"{}\"\n", env.name())), "{text}");
        assert!(text.contains(&format!("\n[{}]\n", env.name())), "{text}");
        let back: Config = toml::from_str(&text).expect("the canonical text parses");
        assert_eq!(back, cfg, "{}: parse of the canonical text differs", env.name());
        assert_eq!(canonical(&back), text, "{}: re-serialising is not a fixed point", env.name());
        assert_eq!(back.env(), env);
    }
}

#[track_caller]
fn refused(text: &str, key: &str) {
    let msg = match toml::from_str::<Config>(text) {
        Err(e) => e.to_string(),
        Ok(cfg) => match cfg.validate() {
            Err(e) => e.to_string(),
            Ok(()) => panic!("accepted, expected a refusal naming `{key}`"),
        },
    };
    assert!(msg.contains(key), "the message must name `{key}`: {msg}");
}

#[test]
fn a_config_carries_exactly_the_section_of_its_model() {
    let acc = include_str!("../configs/acc.toml");
    let lane = include_str!("../configs/lane.toml");
    refused(&acc.replace("env = \"acc\"", "env = \"lane\""), "[lane]");
    refused(&lane.replace("env = \"lane\"", "env = \"acc\""), "[acc]");
    let lane_section = &lane[lane.find("[lane]").unwrap()..lane.find("[envelope]").unwrap()];
    refused(&acc.replace("[envelope]", &format!("{lane_section}[envelope]")), "[lane]");
    assert!(matches!(config(EnvKind::Acc).vehicle, Vehicle::Acc(_)));
    assert!(matches!(config(EnvKind::Lane).vehicle, Vehicle::Lane(_)));
}

/// `cfg` with one field set by `set`, validated: the message on refusal, `None` on acceptance.
fn validate_with(env: EnvKind, set: impl Fn(&mut Config)) -> Option<String> {
    let mut cfg = config(env);
    set(&mut cfg);
    cfg.validate().err().map(|e| {
        assert!(matches!(e, Error::Config { .. }), "a range error is Error::Config: {e:?}");
        e.to_string()
    })
}

#[track_caller]
fn check_bound(key: &str, max: u64, set: impl Fn(&mut Config, u64)) {
    for env in [EnvKind::Acc, EnvKind::Lane] {
        if let Some(msg) = validate_with(env, |c| set(c, max)) {
            panic!("{}: `{key}` = {max} (the bound) is refused: {msg}", env.name());
        }
        match validate_with(env, |c| set(c, max + 1)) {
            None => panic!("{}: `{key}` = {} (one past the bound) is accepted", env.name(), max + 1),
            Some(msg) => assert!(msg.contains(&format!("`{key}`")), "the message must name `{key}`: {msg}"),
        }
    }
}

#[test]
fn every_size_bound_accepts_its_limit_and_refuses_one_past_it() {
    check_bound("model.horizon", limits::HORIZON as u64, |c, v| c.model.horizon = v as usize);
    check_bound("ddpg.hidden", limits::HIDDEN_LAYERS as u64, |c, v| c.ddpg.hidden = vec![4; v as usize]);
    check_bound("ddpg.hidden[1]", limits::HIDDEN_WIDTH as u64, |c, v| c.ddpg.hidden[1] = v as usize);
    check_bound("ddpg.batch_size", limits::BATCH_SIZE as u64, |c, v| c.ddpg.batch_size = v as usize);
    check_bound("ddpg.replay_capacity", limits::REPLAY_CAPACITY as u64, |c, v| c.ddpg.replay_capacity = v as usize);
    check_bound("ddpg.warmup_steps", limits::WARMUP_STEPS, |c, v| c.ddpg.warmup_steps = v);
    check_bound("ddpg.td3_policy_delay", limits::TD3_POLICY_DELAY, |c, v| c.ddpg.td3_policy_delay = v);
    check_bound("train.env_steps", limits::ENV_STEPS, |c, v| c.train.env_steps = v);
    check_bound("train.eval_every_steps", limits::EVERY, |c, v| c.train.eval_every_steps = v);
    check_bound("train.checkpoint_every_steps", limits::EVERY, |c, v| c.train.checkpoint_every_steps = v);
    check_bound("train.n_envs", limits::N_ENVS as u64, |c, v| c.train.n_envs = v as usize);
    check_bound("train.steps_per_round", limits::STEPS_PER_ROUND as u64, |c, v| c.train.steps_per_round = v as usize);
    check_bound("train.updates_per_round", limits::UPDATES_PER_ROUND as u64, |c, v| {
        c.train.updates_per_round = v as usize
    });
    check_bound("train.extra_step_work", limits::EXTRA_STEP_WORK, |c, v| c.train.extra_step_work = v);
    // The product of the two round sizes has its own bound, named under the second factor.
    check_bound("train.steps_per_round", (limits::TRANSITIONS_PER_ROUND / 1000) as u64, |c, v| {
        c.train.n_envs = 1000;
        c.train.steps_per_round = v as usize;
    });
}

#[test]
fn an_oversized_size_is_refused_under_its_own_name() {
    // The two cases of issue 11: a huge batch used to be blamed on `ddpg.replay_capacity`, and a
    // huge horizon used to abort on a failed 4.8 TB allocation.
    let msg = validate_with(EnvKind::Acc, |c| c.ddpg.batch_size = 100_000_000).expect("refused");
    assert!(msg.contains("`ddpg.batch_size`"), "{msg}");
    let msg = validate_with(EnvKind::Acc, |c| c.model.horizon = 99_999_999_999).expect("refused");
    assert!(msg.contains("`model.horizon`"), "{msg}");
    // The relation between the two is still checked, under the smaller one's name.
    let msg = validate_with(EnvKind::Lane, |c| c.ddpg.replay_capacity = 10).expect("refused");
    assert!(msg.contains("`ddpg.replay_capacity`") && msg.contains("ddpg.batch_size"), "{msg}");
}

/// `ddpg.precision` (session 4 rule): at "f64" it is left out of the canonical text, so a config
/// with the key has the text (and config hash) of the same config without it; "f32" appears in
/// the text and round-trips; another value is refused naming the key.
#[test]
fn precision_key_leaves_the_f64_text_unchanged() {
    for (env, text) in
        [(EnvKind::Acc, include_str!("../configs/acc.toml")), (EnvKind::Lane, include_str!("../configs/lane.toml"))]
    {
        assert!(text.contains("\nprecision = \"f64\""), "{}: the default file names the key", env.name());
        let without: String =
            text.lines().filter(|l| !l.starts_with("precision =")).map(|l| format!("{l}\n")).collect();
        let with: Config = toml::from_str(text).unwrap();
        let bare: Config = toml::from_str(&without).unwrap();
        assert_eq!(with.ddpg.precision, pireward::config::Precision::F64);
        assert_eq!(canonical(&with), canonical(&bare), "{}", env.name());
        assert!(!canonical(&with).contains("precision"), "{}", env.name());

        let f32_text = text.replace("precision = \"f64\"", "precision = \"f32\"");
        let f32_cfg: Config = toml::from_str(&f32_text).unwrap();
        assert_eq!(f32_cfg.ddpg.precision, pireward::config::Precision::F32);
        let canon = canonical(&f32_cfg);
        assert!(canon.contains("precision = \"f32\""), "{canon}");
        assert_ne!(canon, canonical(&with));
        assert_eq!(toml::from_str::<Config>(&canon).unwrap(), f32_cfg);

        refused(&text.replace("precision = \"f64\"", "precision = \"f16\""), "f16");
    }
}
