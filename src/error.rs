//! The core's one error type: every fallible operation in `src/` returns [`Error`].

/// What went wrong in the core, with enough structure for the harness to name the cause.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is out of its allowed range.
    #[error("config key `{key}`: {message} (got {got})")]
    Config {
        /// The dotted key (`model.horizon`, `ddpg.hidden[0]`).
        key: String,
        /// What the value must be.
        message: String,
        /// The value found.
        got: String,
    },
    /// An action sequence handed to a replay is unusable.
    #[error("action {index} (line {line}): {message}")]
    Actions {
        /// 0-based index of the offending action.
        index: usize,
        /// 1-based line of it in an actions file.
        line: usize,
        /// What is wrong with it.
        message: String,
    },
    /// The interior-point solver did not return an optimal point.
    #[error("optimal baseline: {0}")]
    Solver(String),
    /// Training produced a non-finite number.
    #[error("training stopped in round {round}: {what} is not finite")]
    NonFinite {
        /// The round in which it happened.
        round: u64,
        /// Which quantity.
        what: String,
    },
    /// Two objects that must agree in shape do not.
    #[error("{op}: expected {expected}, got {got}")]
    Shape {
        /// The operation that checked.
        op: &'static str,
        /// The shape it needs.
        expected: String,
        /// The shape it got.
        got: String,
    },
    /// Whoever steps the environments failed (a worker process died, hung or misbehaved).
    #[error("{0}")]
    Stepper(String),
}

/// The core's result type.
pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn config_err(key: &str, message: impl Into<String>, got: impl std::fmt::Display) -> Error {
    Error::Config { key: key.to_string(), message: message.into(), got: got.to_string() }
}
