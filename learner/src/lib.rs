//! The learner: receives whole-task trajectories, trains BIMRL (PPO + ELBO +
//! value prediction + memory losses) and broadcasts versioned weights.
//!
//! # Layout
//! - [`config`]: `TrainConfig` (TOML, documented fields, per-variant presets).
//! - [`batch`], [`buffer`]: tasks → padded tensors; the VAE task buffer.
//! - [`losses`]: GAE, PPO, ELBO, value prediction, memory losses (pure functions).
//! - [`exploration`]: RND bonuses of the BeBold and HyperX baselines.
//! - [`optim`]: Adam with groups and checkpointable state; schedules.
//! - [`update`]: `Learner::update`, the one update used in-process and distributed.
//! - [`trainer`], [`eval`], [`plot`]: the in-process trainer, held-out evaluation,
//!   learning-curve PNGs.
//! - [`recorder`]: a run dir's CSVs, evaluations, checkpoints and final evaluation.
//! - [`study`], [`report`]: grids of runs as child processes; their figures and page.
//! - [`service`], [`auth`], [`metrics`]: the gRPC service, token check, Prometheus.
//! - [`distributed`], [`checkpoint`]: the networked learner (service +
//!   trainer thread + signals) and its atomic full-state checkpoints.
//! - [`cli`]: the command line.

pub mod auth;
pub mod batch;
pub mod buffer;
pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod csv_table;
pub mod distributed;
pub mod eval;
pub mod exploration;
pub mod ledger;
pub mod losses;
pub mod metrics;
pub mod optim;
pub mod plot;
pub mod profile;
pub mod raster;
pub mod recorder;
pub mod report;
pub mod service;
pub mod study;
pub mod tensorboard;
pub mod trainer;
pub mod update;
pub mod video;

pub use cli::{run, Args};
