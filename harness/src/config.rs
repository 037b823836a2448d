//! Reading configuration files: the embedded defaults (`configs/*.toml`), `--config FILE`, and
//! dotted `KEY=VALUE` overrides. Every refusal names the file, the key and what is allowed.

use std::path::Path;

use anyhow::{anyhow, Context, Result};
use pireward::{Config, EnvKind};

pub const ACC_DEFAULT: &str = include_str!("../../configs/acc.toml");
pub const LANE_DEFAULT: &str = include_str!("../../configs/lane.toml");

/// The embedded default configuration text of a model.
pub fn default_text(env: EnvKind) -> &'static str {
    match env {
        EnvKind::Acc => ACC_DEFAULT,
        EnvKind::Lane => LANE_DEFAULT,
    }
}

/// Parse and validate configuration text; `origin` names the file in messages.
pub fn parse(text: &str, origin: &str) -> Result<Config> {
    let value: toml::Value =
        text.parse::<toml::Value>().map_err(|e| anyhow!("{origin}: not valid TOML: {}", e.message()))?;
    from_value(value, origin)
}

fn from_value(value: toml::Value, origin: &str) -> Result<Config> {
    let cfg: Config = serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        if path == "." || path.is_empty() {
            // Top-level messages name their key themselves ("missing field `env`", the core's
            // "config key `acc`: section `[acc]` is required ...").
            anyhow!("{origin}: {}", inner.message().trim())
        } else {
            anyhow!("{origin}: key `{path}`: {}", inner.message().trim())
        }
    })?;
    cfg.validate().map_err(|e| anyhow!("{origin}: {e}"))?;
    Ok(cfg)
}

/// Load the configuration for `env`: `file` if given (it must describe the same model), else the
/// embedded default; then apply `overrides` (`dotted.key=value`, value in TOML syntax).
pub fn load(env: EnvKind, file: Option<&Path>, overrides: &[String]) -> Result<Config> {
    let (text, origin) = match file {
        Some(p) => (
            std::fs::read_to_string(p).with_context(|| format!("cannot read config file {}", p.display()))?,
            p.display().to_string(),
        ),
        None => (default_text(env).to_string(), format!("(built-in configs/{}.toml)", env.name())),
    };
    let mut value: toml::Value =
        text.parse::<toml::Value>().map_err(|e| anyhow!("{origin}: not valid TOML: {}", e.message()))?;
    for ov in overrides {
        apply_override(&mut value, ov).with_context(|| format!("{origin}: override `{ov}`"))?;
    }
    let cfg = from_value(value, &origin)?;
    if cfg.env() != env {
        return Err(anyhow!(
            "{origin}: key `env`: the file describes `{}` but --env is `{}`",
            cfg.env().name(),
            env.name()
        ));
    }
    Ok(cfg)
}

/// Set `a.b.c = v` in a TOML tree; the key must already exist (no silent typos).
pub fn apply_override(root: &mut toml::Value, assignment: &str) -> Result<()> {
    let (key, raw) = assignment.split_once('=').ok_or_else(|| anyhow!("expected KEY=VALUE"))?;
    let key = key.trim();
    let parsed: toml::Value = format!("v = {}", raw.trim())
        .parse::<toml::Table>()
        .map(|mut t| t.remove("v").expect("just inserted"))
        .or_else(|_| Ok::<_, anyhow::Error>(toml::Value::String(raw.trim().to_string())))?;
    let mut node = root;
    let parts: Vec<&str> = key.split('.').collect();
    for (i, part) in parts.iter().enumerate() {
        let table =
            node.as_table_mut().ok_or_else(|| anyhow!("key `{key}`: `{}` is not a table", parts[..i].join(".")))?;
        let known: Vec<String> = table.keys().cloned().collect();
        let Some(child) = table.get_mut(*part) else {
            return Err(anyhow!("key `{key}` does not exist (known at this level: {})", known.join(", ")));
        };
        if i + 1 == parts.len() {
            *child = parsed;
            return Ok(());
        }
        node = child;
    }
    unreachable!("split yields at least one part")
}

/// Canonical TOML text of a resolved configuration (what a run directory's `config.toml` holds).
pub fn to_text(cfg: &Config) -> String {
    toml::to_string(cfg).expect("a Config always serialises")
}

// Property tests of the loader and `Config::validate` on perturbed default configs.
#[cfg(test)]
#[path = "config_props.rs"]
mod props;
