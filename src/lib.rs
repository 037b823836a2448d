//! pireward's core: the two vehicle models, the four reward variants, metrics, the optimal-control
//! baseline and a deterministic DDPG learner. Pure computation: no files, clocks, processes or
//! global random state (see ARCHITECTURE.md for the invariants).

#![deny(unsafe_code)]
#![warn(missing_docs)]

pub mod adam;
pub mod config;
pub mod ddpg;
pub mod env;
pub mod error;
pub mod iasa;
pub mod metrics;
pub mod nn;
pub mod optimal;
pub mod popart;
pub mod replay;
pub mod reward;
pub mod rng;
pub mod train;
pub mod vtanh;

pub use config::{Config, EnvKind, Vehicle};
pub use env::{Env, State};
pub use error::{Error, Result};
pub use metrics::{rollout, rollout_actions, Metrics, Trajectory};
pub use reward::{Reward, RewardKind};
