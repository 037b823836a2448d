//! The core's one error type: every fallible operation in `src/` returns [`Error`].

/// What went wrong in the core, with enough structure for the harness to name the cause.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is out of its allowed range.
    #[error("config key `{key}`: {message} (got {got})")]
    Config { key: String, message: String, got: String },
    /// An action sequence handed to a replay is unusable.
    #[error("action {index} (line {line}): {message}")]
    Actions { index: usize, line: usize, message: String },
    /// The interior-point solver did not return an optimal point.
    #[error("optimal baseline: {0}")]
    Solver(String),
    /// Training produced a non-finite number.
    #[error("training stopped in round {round}: {what} is not finite")]
    NonFinite { round: u64, what: String },
    /// Two objects that must agree in shape do not.
    #[error("{op}: expected {expected}, got {got}")]
    Shape { op: &'static str, expected: String, got: String },
    /// Whoever steps the environments failed (a worker process died, hung or misbehaved).
    #[error("{0}")]
    Stepper(String),
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn config_err(key: &str, message: impl Into<String>, got: impl std::fmt::Display) -> Error {
    Error::Config { key: key.to_string(), message: message.into(), got: got.to_string() }
}
