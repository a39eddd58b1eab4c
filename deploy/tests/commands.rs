//! The supervisor's commands that read a run directory and print a table, run as a user runs
//! them, on a run committed with the CASH study.

use std::path::PathBuf;
use std::process::{Command, Stdio};

/// `cash-supervisor decisions` on a committed CASH run (return rule, the answer in the cache;
/// its store is not committed beside it, so the policies go by their ids).
fn decisions() -> Command {
    let run = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../docs/cash-study/walker-run/cash-wr-known-return-m20-s2");
    let mut command = Command::new(env!("CARGO_BIN_EXE_cash-supervisor"));
    command
        .arg("decisions")
        .arg(run)
        .args(["--phases", "20000,50000"]);
    command
}

#[test]
fn decisions_print_the_phase_table_of_a_run() {
    let out = decisions().output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}{stderr}");
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(
        lines[0],
        "| env steps | decisions | online | policy 1 | policy 3 | mean distance of the chosen |"
    );
    // The run's 1 125 decisions: 375 in the seed phase's end to 20k, 750 to 50k.
    assert!(lines[2].starts_with("| < 20k | 375 | "), "{stdout}");
    assert!(lines[3].starts_with("| 20k–50k | 750 | "), "{stdout}");
    // Chosen by return: no distances, so no chance level beside them.
    assert!(!stdout.contains("chance"), "{stdout}");
}

#[test]
fn a_reader_that_has_gone_ends_the_output_quietly() {
    let mut child = decisions()
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Closed before the command has read its log, as `| head` closes after its lines.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}
