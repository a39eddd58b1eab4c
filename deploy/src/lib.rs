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

/// Writes `text` and a newline to stdout for the commands that print a table. A reader that has
/// gone (`| head`) ends the output quietly: `println!` would panic on the broken pipe.
pub fn print_stdout(text: &str) -> std::io::Result<()> {
    use std::io::Write;
    match writeln!(std::io::stdout().lock(), "{text}") {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        written => written,
    }
}
