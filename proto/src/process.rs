//! What every process of a run shares at start: its command line, its log, its thread count.

use std::path::{Path, PathBuf};

use crate::{RunConfig, RunScope};

/// The command line of every process the supervisor starts.
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    /// The run's resolved config (runs/<run-id>/config.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// The run id, which names the run's iceoryx2 namespace.
    #[arg(long)]
    pub run_id: String,
    /// The run directory (checkpoints and logs live under it).
    #[arg(long)]
    pub run_dir: PathBuf,
    /// JSON-lines log file; without it the log goes to stderr as text.
    #[arg(long)]
    pub log: Option<PathBuf>,
}

impl ProcessArgs {
    /// Loads the config and the scope this process runs in.
    pub fn load(&self) -> Result<(RunConfig, RunScope), String> {
        let config = RunConfig::load(&self.config).map_err(|e| e.to_string())?;
        let scope = RunScope::new(&self.run_id)?;
        Ok((config, scope))
    }
}

/// Routes `tracing` to `log` as JSON lines (or to stderr as text) and quiets iceoryx2's own
/// logger to errors. Returns an error naming the file when it cannot be opened.
pub fn init_tracing(log: Option<&Path>) -> Result<(), String> {
    use tracing_subscriber::EnvFilter;
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let filter = EnvFilter::try_from_env("CASH_LOG").unwrap_or_else(|_| EnvFilter::new("info"));
    match log {
        Some(path) => {
            let file = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .map_err(|e| format!("{}: cannot open log: {e}", path.display()))?;
            tracing_subscriber::fmt()
                .json()
                .with_env_filter(filter)
                .with_writer(std::sync::Mutex::new(file))
                .init();
        }
        None => tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .init(),
    }
    Ok(())
}

/// Opens the CSV file `path` to append rows (a restarted process continues it), writing
/// `header` first when the file is new. The error names the file.
pub fn append_csv(path: &Path, header: &str) -> Result<std::io::BufWriter<std::fs::File>, String> {
    use std::io::Write;
    let new = !path.exists();
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| format!("{}: cannot open: {e}", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    if new {
        writeln!(w, "{header}").map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(w)
}

/// The file in a run's directory that says its learning is over: the learner writes it (atomically,
/// with its final counts) once every env step of the run is taken and every update it is due is
/// made. An actor started again that waits for the learner's first publication reads it, since a
/// learner that has finished publishes nothing more (see the actor's `await_first_publication`).
pub const LEARNING_FINISHED: &str = "learning-finished.json";

/// Replaces `path` by `bytes` so that a crash at any point leaves either the old file or the new
/// one, never a mix: a temporary file beside it, fsync, rename, fsync of the directory.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp)?;
    std::io::Write::write_all(&mut f, bytes)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)?;
    if let Some(dir) = path.parent() {
        std::fs::File::open(dir)?.sync_all()?;
    }
    Ok(())
}

/// Splits `total` into `parts` shares that differ by at most one; share `index` of them.
pub fn share(total: u64, parts: usize, index: usize) -> u64 {
    let parts = parts as u64;
    let index = index as u64;
    total / parts + u64::from(index < total % parts)
}

/// Keeps freed memory in the process instead of returning it to the kernel.
///
/// Why: every tensor op allocates its output, and the planner's and learner's are megabytes
/// (8 576 × 256 floats per layer of a 16-environment plan). glibc serves such sizes with `mmap`
/// and unmaps them on free, or trims the heap top, so every op paid fresh page faults: a fifth of
/// the planner's time went to the kernel (perf). Fixed thresholds make freed blocks reusable.
pub fn retain_freed_memory() {
    const MMAP_ABOVE: libc::c_int = 256 << 20;
    const TRIM_ABOVE: libc::c_int = 1 << 30;
    // SAFETY: mallopt only sets allocator parameters; it is called before the process allocates
    // tensors and races with no other allocator call that could observe a half-set state
    // (glibc takes its own lock).
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_ABOVE);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_ABOVE);
    }
}

/// Captures SIGTERM and SIGINT as stop requests from here on; true if one came already.
///
/// Why this runs first: iceoryx2 installs its signal capture when a process first asks about
/// signals (its first node or wait set). Until then a SIGTERM kills with the default action,
/// so a process the supervisor stopped while it was still starting (opening the replay, the
/// store, the HTTP listener) died by the signal instead of stopping cleanly. Captured here, a
/// stop that arrives during start-up is taken by the first wait on the wait set.
pub fn capture_stop_signals() -> bool {
    crate::services::stop_requested()
}

/// `main` of a process binary that takes only the common [`ProcessArgs`]: parses them (with
/// `about` as the help text), then runs `body` under [`process_main`].
pub fn run_binary<E: std::fmt::Display>(
    name: &'static str,
    about: &'static str,
    body: impl FnOnce(&ProcessArgs) -> Result<(), E>,
) -> std::process::ExitCode {
    use clap::{Args, FromArgMatches};
    // The about text goes on after the arguments: `augment_args` sets ProcessArgs' own.
    let command = ProcessArgs::augment_args(clap::Command::new(name))
        .about(about)
        .version(env!("CARGO_PKG_VERSION"));
    let args = match ProcessArgs::from_arg_matches(&command.get_matches()) {
        Ok(args) => args,
        Err(e) => e.exit(),
    };
    process_main(name, &args, || body(&args))
}

/// The body of every process's `main`: starts logging to `args.log`, runs `body`, reports its
/// error (with its causes) to the log and to stderr, prefixed with the process name, and, if
/// this process was the last of its run (a lone cache-server stopped by SIGTERM), removes the
/// run's iceoryx2 files.
pub fn process_main<E: std::fmt::Display>(
    name: &str,
    args: &ProcessArgs,
    body: impl FnOnce() -> Result<(), E>,
) -> std::process::ExitCode {
    if capture_stop_signals() {
        return std::process::ExitCode::SUCCESS;
    }
    retain_freed_memory();
    if let Err(e) = init_tracing(args.log.as_deref()) {
        eprintln!("{name}: {e}");
        return std::process::ExitCode::FAILURE;
    }
    let outcome = body();
    if let Ok(scope) = RunScope::new(&args.run_id) {
        match crate::services::remove_run_files_if_last(&scope) {
            Ok(0) => {}
            Ok(removed) => tracing::info!(
                removed,
                "last process of the run: its iceoryx2 files removed"
            ),
            Err(e) => tracing::warn!(error = %e, "iceoryx2 files of the run not removed"),
        }
    }
    match outcome {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = format!("{e:#}"), "{name} failed");
            eprintln!("{name}: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn shares_add_up() {
        for total in [0, 1, 7, 20_000] {
            let sum: u64 = (0..3).map(|i| super::share(total, 3, i)).sum();
            assert_eq!(sum, total);
        }
    }
}
