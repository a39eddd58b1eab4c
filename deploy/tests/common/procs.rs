//! What the whole-run tests read of a run's processes: its process table, its logs, the
//! learner's final counts, and whether a pid is still alive.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `cash-supervisor run --config CONFIG --run-id RUN_ID`, its output piped, ready to spawn; the
/// process binaries it starts must be built beside it.
pub(crate) fn supervisor_command(config: &Path, run_id: &str) -> Command {
    for sibling in ["cash-actor", "cash-learner"] {
        process_binary(sibling);
    }
    let mut command = Command::new(env!("CARGO_BIN_EXE_cash-supervisor"));
    command
        .args(["run", "--config"])
        .arg(config)
        .args(["--run-id", run_id])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    command
}

/// The process binary `name`, built next to the supervisor.
pub(crate) fn process_binary(name: &str) -> PathBuf {
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_cash-supervisor")).with_file_name(name);
    assert!(
        bin.is_file(),
        "{} not built: run `cargo build --release --workspace --bins` first (deploy/cash test does)",
        bin.display()
    );
    bin
}

/// Waits until `f` holds, failing the test after `secs` seconds with `what`.
pub(crate) fn wait_for(secs: u64, what: &str, mut f: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while !f() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The pid of `process` in the run's process table, if listed.
pub(crate) fn pid_of(dir: &Path, process: &str) -> Option<u32> {
    let text = std::fs::read_to_string(dir.join("processes.json")).ok()?;
    let table: serde_json::Value = serde_json::from_str(&text).ok()?;
    table.get(process)?.as_u64().map(|p| p as u32)
}

/// Sends `sig` to `pid`.
pub(crate) fn kill(pid: u32, sig: i32) {
    // SAFETY: kill(2) has no memory effects.
    unsafe {
        libc::kill(pid as i32, sig);
    }
}

/// Whether `pid` is gone (or a zombie waiting for a reaper that is not its parent).
pub(crate) fn gone(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit(')')
            .next()
            .is_some_and(|rest| rest.trim_start().starts_with('Z')),
    }
}

/// Waits until every process in `pids` is gone, failing the test after `secs` seconds with the
/// command line of each one still alive (which process ignored its stop).
pub(crate) fn wait_until_gone(secs: u64, pids: &[u32]) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let alive: Vec<String> = pids
            .iter()
            .filter(|&&p| !gone(p))
            .map(|&p| {
                let cmdline = std::fs::read(format!("/proc/{p}/cmdline")).unwrap_or_default();
                format!(
                    "{p}: {}",
                    String::from_utf8_lossy(&cmdline).replace('\0', " ")
                )
            })
            .collect();
        if alive.is_empty() {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "still alive {secs} s after the supervisor died: {alive:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Every pid in the run's process table.
pub(crate) fn all_pids(dir: &Path) -> Vec<u32> {
    let text = std::fs::read_to_string(dir.join("processes.json")).unwrap();
    let table: serde_json::Value = serde_json::from_str(&text).unwrap();
    table
        .as_object()
        .unwrap()
        .values()
        .filter_map(|v| v.as_u64().map(|p| p as u32))
        .collect()
}

/// The JSON-lines log of `process` so far (empty if none yet).
pub(crate) fn log_of(dir: &Path, process: &str) -> String {
    std::fs::read_to_string(dir.join("logs").join(format!("{process}.jsonl"))).unwrap_or_default()
}

/// The fields of every line of `process`'s log that says `message`, in the log's order.
pub(crate) fn log_fields(dir: &Path, process: &str, message: &str) -> Vec<serde_json::Value> {
    log_of(dir, process)
        .lines()
        .filter(|l| l.contains(message))
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["fields"].clone())
        .collect()
}

/// The numeric fields of the learner's last "learner finished" line.
pub(crate) fn learner_summary(dir: &Path) -> serde_json::Value {
    log_fields(dir, "learner", "learner finished")
        .pop()
        .unwrap_or_else(|| panic!("no learner summary in {}", log_of(dir, "learner")))
}
