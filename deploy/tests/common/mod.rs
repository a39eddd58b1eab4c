//! What the whole-run tests share.

use std::path::Path;
use std::process::Command;

/// Runs the supervisor binary on `config` as run `run_id` to its end and returns its stdout and
/// stderr; fails the test with both if the run did not succeed.
pub(crate) fn run_to_end(config: &Path, run_id: &str) -> (String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_cash-supervisor"))
        .args(["run", "--config"])
        .arg(config)
        .args(["--run-id", run_id])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{stdout}{stderr}");
    (stdout, stderr)
}
