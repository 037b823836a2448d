//! Reading configuration text: the embedded defaults (`configs/*.toml`, `configs/smoke/*.toml`),
//! `--config FILE`, and dotted `KEY=VALUE` overrides. Every refusal names the file, the key and
//! what is allowed. The command line's resolver (`cli::resolve`) is the one caller that combines
//! these with the flags.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use pireward::{Config, EnvKind};

pub const ACC_DEFAULT: &str = include_str!("../../configs/acc.toml");
pub const LANE_DEFAULT: &str = include_str!("../../configs/lane.toml");
pub const SMOKE_ACC: &str = include_str!("../../configs/smoke/acc.toml");
pub const SMOKE_LANE: &str = include_str!("../../configs/smoke/lane.toml");

/// The embedded default configuration text of a model.
pub fn default_text(env: EnvKind) -> &'static str {
    match env {
        EnvKind::Acc => ACC_DEFAULT,
        EnvKind::Lane => LANE_DEFAULT,
    }
}

/// Where a configuration's text comes from.
#[derive(Clone, Debug)]
pub enum Source {
    /// The built-in `configs/<env>.toml`.
    Default(EnvKind),
    /// The built-in `configs/smoke/<env>.toml` (the snapshot suite and `verify`).
    Smoke(EnvKind),
    /// A file named on the command line.
    File(PathBuf),
}

impl Source {
    /// `--config FILE` if given, else the built-in default of `env`.
    pub fn file_or_default(env: EnvKind, file: Option<&Path>) -> Source {
        file.map_or(Source::Default(env), |p| Source::File(p.to_path_buf()))
    }

    /// The text and the name that messages give it.
    fn text(&self) -> Result<(String, String)> {
        Ok(match self {
            Source::Default(env) => (default_text(*env).to_string(), format!("(built-in configs/{}.toml)", env.name())),
            Source::Smoke(env) => (
                match env {
                    EnvKind::Acc => SMOKE_ACC,
                    EnvKind::Lane => SMOKE_LANE,
                }
                .to_string(),
                format!("(built-in configs/smoke/{}.toml)", env.name()),
            ),
            Source::File(p) => (
                std::fs::read_to_string(p).with_context(|| format!("cannot read config file {}", p.display()))?,
                p.display().to_string(),
            ),
        })
    }
}

/// Parse and validate configuration text; `origin` names the file in messages.
pub fn parse(text: &str, origin: &str) -> Result<Config> {
    from_value(parse_toml(text, origin)?, origin)
}

fn parse_toml(text: &str, origin: &str) -> Result<toml::Value> {
    text.parse::<toml::Value>().map_err(|e| {
        let at = e.span().map_or(String::new(), |s| {
            let (line, column) = line_column(text, s.start);
            format!(" line {line}, column {column}:")
        });
        let message: Vec<&str> = e.message().lines().map(str::trim).filter(|l| !l.is_empty()).collect();
        anyhow!("{origin}:{at} not valid TOML: {}", message.join("; "))
    })
}

/// The 1-based line and column (in characters) of byte `offset` of `text`.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = text.get(..offset).unwrap_or(text);
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    (before.matches('\n').count() + 1, before[line_start..].chars().count() + 1)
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

/// Load the configuration for `env` from `source`, then apply `overrides` (`dotted.key=value`,
/// value in TOML syntax). The result must describe `env`.
pub fn load(env: EnvKind, source: &Source, overrides: &[String]) -> Result<Config> {
    let (text, origin) = source.text()?;
    let mut value = parse_toml(&text, &origin)?;
    if !overrides.is_empty() && !matches!(source, Source::Default(_)) {
        // A run directory's config.toml leaves out sections at their defaults ([pi], [critic],
        // [iasa]); `--set` may still name their keys, known from the built-in config.
        let (dtext, dorigin) = Source::Default(env).text()?;
        let defaults = parse_toml(&dtext, &dorigin)?;
        for ov in overrides {
            add_known_tables(&mut value, &defaults, ov);
        }
    }
    let base = value.clone();
    for ov in overrides {
        apply_override(&mut value, ov).with_context(|| format!("{origin}: override `{ov}`"))?;
    }
    let cfg = from_value(value, &origin).map_err(|e| blame_override(base, overrides, &origin).unwrap_or(e))?;
    if cfg.env() != env {
        return Err(anyhow!(
            "{origin}: key `env`: the file describes `{}` but --env is `{}`",
            cfg.env().name(),
            env.name()
        ));
    }
    Ok(cfg)
}

/// When the configuration with every `--set` applied is refused: if the file alone is accepted,
/// the error of the first `--set` after which it is refused, labelled with that `--set`, so that
/// `--set ddpg.actor_lr=abc` is not reported as a fault of the file. `None` when the file alone
/// is refused, or when only the overrides together are (their error is then the file's, with
/// every override applied).
fn blame_override(mut value: toml::Value, overrides: &[String], origin: &str) -> Option<anyhow::Error> {
    from_value(value.clone(), origin).ok()?;
    for ov in overrides {
        apply_override(&mut value, ov).ok()?;
        if let Err(e) = from_value(value.clone(), &format!("{origin} with --set `{ov}`")) {
            return Some(e);
        }
    }
    None
}

/// Read a run directory's `config.toml` (what `train` wrote there).
pub fn read_run_config(dir: &Path) -> Result<Config> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {} (is {} a run directory?)", path.display(), dir.display()))?;
    parse(&text, &path.display().to_string())
}

/// Before `--set a.b.c=v` on a file that omits the table `a.b` (a section at its defaults):
/// insert the tables on the way as empty ones and the key with the built-in default's value,
/// but only when `defaults` knows the whole key, so a typo is still refused by
/// [`apply_override`]. Tables the file has are left untouched.
fn add_known_tables(root: &mut toml::Value, defaults: &toml::Value, assignment: &str) {
    let Some((key, _)) = assignment.split_once('=') else { return };
    let parts: Vec<&str> = key.trim().split('.').collect();
    let mut d = defaults;
    for part in &parts {
        match d.get(part) {
            Some(next) => d = next,
            None => return,
        }
    }
    let mut node = root;
    let mut d = defaults;
    for (i, part) in parts.iter().enumerate() {
        let Some(table) = node.as_table_mut() else { return };
        d = &d[*part];
        if !table.contains_key(*part) {
            let fresh = if i + 1 == parts.len() { d.clone() } else { toml::Value::Table(toml::Table::new()) };
            table.insert((*part).to_string(), fresh);
        }
        node = table.get_mut(*part).expect("just ensured");
    }
}

/// Set `a.b.c = v` in a TOML tree; the key must already exist (no silent typos).
pub fn apply_override(root: &mut toml::Value, assignment: &str) -> Result<()> {
    let (key, raw) = assignment.split_once('=').ok_or_else(|| anyhow!("expected KEY=VALUE"))?;
    let key = key.trim();
    // A value that is not TOML (`--set ddpg.learner=td3`) is taken as a bare string.
    let parsed = format!("v = {}", raw.trim())
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.trim().to_string()));
    let mut node = root;
    let parts: Vec<&str> = key.split('.').collect();
    let last = parts.len() - 1;
    for (i, part) in parts.iter().enumerate() {
        let table =
            node.as_table_mut().ok_or_else(|| anyhow!("key `{key}`: `{}` is not a table", parts[..i].join(".")))?;
        let known: Vec<String> = table.keys().cloned().collect();
        let Some(child) = table.get_mut(*part) else {
            return Err(anyhow!("key `{key}` does not exist (known at this level: {})", known.join(", ")));
        };
        if i == last {
            *child = parsed;
            return Ok(());
        }
        node = child;
    }
    Err(anyhow!("key `{key}`: empty key"))
}

/// Canonical TOML text of a resolved configuration (what a run directory's `config.toml` holds).
pub fn to_text(cfg: &Config) -> String {
    toml::to_string(cfg).expect("a Config always serialises")
}

// Property tests of the loader and `Config::validate` on perturbed default configs.
#[cfg(test)]
#[path = "config_props.rs"]
mod props;

#[cfg(test)]
mod tests {
    use super::*;

    /// A `--set` whose value the configuration refuses is named in the error, with the key and
    /// what is allowed; a file that is itself refused is still reported as the file's fault.
    #[test]
    fn a_refused_set_is_named_as_the_culprit() {
        let acc = Source::Default(EnvKind::Acc);
        let sets = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let e = load(EnvKind::Acc, &acc, &sets(&["ddpg.batch_size=64", "ddpg.actor_lr=abc"])).unwrap_err().to_string();
        assert!(
            e.starts_with(
                "(built-in configs/acc.toml) with --set `ddpg.actor_lr=abc`: key `ddpg.actor_lr`: invalid type"
            ),
            "{e}"
        );
        let e = load(EnvKind::Acc, &acc, &sets(&["ddpg.actor_lr=-1"])).unwrap_err().to_string();
        assert!(e.contains("with --set `ddpg.actor_lr=-1`") && e.contains("ddpg.actor_lr"), "{e}");
        // Accepted overrides leave the message alone; so does a file refused on its own.
        assert!(load(EnvKind::Acc, &acc, &sets(&["ddpg.actor_lr=3e-4"])).is_ok());
        let dir = std::env::temp_dir().join(format!("pireward-cfg-blame-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let bad = dir.join("bad.toml");
        let text = default_text(EnvKind::Acc).replacen("dt_s = 0.1", "dt_s = -0.1", 1);
        std::fs::write(&bad, text).unwrap();
        let e = load(EnvKind::Acc, &Source::File(bad.clone()), &sets(&["ddpg.actor_lr=3e-4"])).unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("{}: ", bad.display())) && !e.contains("--set") && e.contains("model.dt_s"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A file that is not TOML is refused with the line and column of the fault, its message on
    /// one line; the column counts characters, not bytes.
    #[test]
    fn a_toml_syntax_error_names_its_line_and_column() {
        let e = parse("env = \"acc\"\n# é\n[ddpg\nactor_lr = 1\n", "my.toml").unwrap_err().to_string();
        assert!(e.starts_with("my.toml: line 3, column 6: not valid TOML: "), "{e}");
        assert!(!e.contains('\n'), "{e}");
        assert_eq!(line_column("ab\ncé\nd", 0), (1, 1));
        assert_eq!(line_column("ab\ncé\nd", 3), (2, 1));
        assert_eq!(line_column("ab\ncé\nd", 6), (2, 3));
        assert_eq!(line_column("ab\ncé\nd", 7), (3, 1));
    }

    /// A run directory's config.toml omits sections at their defaults; `--set` on it still
    /// reaches their keys, and a key the built-in config does not know is still refused.
    #[test]
    fn set_reaches_sections_a_run_config_leaves_out() {
        let dir = std::env::temp_dir().join(format!("pireward-cfg-known-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cfg = load(EnvKind::Acc, &Source::Default(EnvKind::Acc), &[]).unwrap();
        let text = to_text(&cfg);
        assert!(!text.contains("[iasa]"), "the section is left out at its defaults:\n{text}");
        let path = dir.join("config.toml");
        std::fs::write(&path, &text).unwrap();
        let file = Source::File(path.clone());
        let got = load(EnvKind::Acc, &file, &["iasa.past_errors=3".into()]);
        let got = got.unwrap();
        assert_eq!(got.iasa.past_errors, 3);
        let err = load(EnvKind::Acc, &file, &["iasa.no_such_key=3".into()]).unwrap_err();
        assert!(format!("{err:#}").contains("`iasa.no_such_key` does not exist"), "{err:#}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
