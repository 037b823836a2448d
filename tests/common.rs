//! Shared fixtures: the built-in configurations, parsed and validated the way the core sees them.

use pireward::{Config, EnvKind};

/// The default configuration of a model (`configs/acc.toml` or `configs/lane.toml`).
pub fn config(env: EnvKind) -> Config {
    let text = match env {
        EnvKind::Acc => include_str!("../configs/acc.toml"),
        EnvKind::Lane => include_str!("../configs/lane.toml"),
    };
    let cfg: Config = toml::from_str(text).expect("the built-in config parses");
    cfg.validate().expect("the built-in config is valid");
    cfg
}
