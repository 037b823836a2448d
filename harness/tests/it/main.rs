//! The harness's integration tests, in one test binary: each module runs the built `pireward`
//! binary (`CARGO_BIN_EXE_pireward`) on one subject; `common` holds the helpers they share.
//! Run one subject with `cargo test -p pireward-harness --test it train::`.

mod common;

mod budgets;
mod cli;
mod iasa;
mod mp;
mod pool;
mod reproduce;
mod shm;
mod slurm;
mod stabilisers;
mod sweep;
mod train;
mod verify;
mod warm_start;
