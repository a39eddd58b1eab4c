//! The supervisor of a run: starts the processes its config names, shows progress, restarts a
//! crashed process with backoff, stops everything cleanly, and keeps the run directory
//! (resolved config, per-process logs, metrics.csv, curves.png, checkpoints).

pub mod cash_summary;
pub mod metrics;
pub mod plot;
pub mod progress;
pub mod run_dir;
pub mod stats;
pub mod study;
pub mod supervisor;
pub mod tensorboard;
