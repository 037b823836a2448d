//! pireward's one integration-test binary (`autotests = false`): every test module is listed here.

// Shared fixtures: the built-in configurations parsed from `configs/*.toml`.
mod common;
// The canonical config text and its hash, and the documented bounds of every key.
mod config;
// The discrete dynamics against independent calculations (matrix exponential, hand-written Euler).
mod env;
// The PI1/PI2 accumulators on hand-made error sequences.
mod reward;
// The rival method IASA: integrator and anti-windup by hand, the penalty fade, the observation.
mod iasa;
// The metrics on a hand-made trajectory; the fluctuation metrics on the optimal baselines.
mod metrics;
// The optimal-control baseline against docs/spec.md §6, and the lane Jacobians against finite differences.
mod optimal;
// insta snapshots of every model × reward variant on the smoke configs, and the baseline rows.
mod snapshots;
// The optional stabilisers: schedules, TD3's smoothing noise and policy delay.
mod stabilisers;
// The network's tiled kernels bit for bit against naive loops, and its gradients against finite differences.
mod nn;
// Adam against a numpy transcription of PyTorch's formula, and gradient-norm clipping.
mod adam;
// DDPG's critic and actor gradients against finite differences of the losses, and run determinism.
mod ddpg;
// The replay ring against a plain list of transitions.
mod replay;
// The vectorisable tanh against libm's, bit for bit, on every branch boundary and random arguments.
mod vtanh;
