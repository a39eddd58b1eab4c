//! Runs `scripts/bench_tdmpc_reference.py` (the PyTorch side of `bench learner` and `bench
//! planner`, which includes this file) on one thread and reads the one number it prints.

use std::process::Command;

/// The reference's figure for `args`, or NaN (with the reason on stderr) when it cannot run.
pub(crate) fn pytorch_reference(args: &[&str]) -> f64 {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let out = Command::new(format!("{root}/.venv/bin/python"))
        .arg(format!("{root}/scripts/bench_tdmpc_reference.py"))
        .args(args)
        .env("OMP_NUM_THREADS", "1")
        .output();
    match out {
        Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout)
            .trim()
            .parse()
            .unwrap_or(f64::NAN),
        Ok(o) => {
            eprintln!("reference failed: {}", String::from_utf8_lossy(&o.stderr));
            f64::NAN
        }
        Err(e) => {
            eprintln!("reference did not start: {e}");
            f64::NAN
        }
    }
}
