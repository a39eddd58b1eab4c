//! Runs a PyTorch reference script on one thread and reads the numbers it prints:
//! `scripts/bench_tdmpc_reference.py` for `bench learner`, `bench planner` and `bench cache`,
//! `scripts/bench_arc_reference.py` for `bench arc` (the benches that include this file).

use std::process::Command;

/// The TD-MPC reference's figure for `args`, or NaN (with the reason on stderr) when it cannot
/// run.
#[allow(dead_code)] // not every bench that includes this file reads a single figure
pub(crate) fn pytorch_reference(args: &[&str]) -> f64 {
    pytorch_reference_values(args, 1)[0]
}

/// The TD-MPC reference's `n` figures for `args` (NaN each when it cannot run).
#[allow(dead_code)] // not every bench that includes this file runs the TD-MPC reference
pub(crate) fn pytorch_reference_values(args: &[&str], n: usize) -> Vec<f64> {
    script_values("bench_tdmpc_reference.py", args, n)
}

/// The `n` figures `scripts/<script>` prints for `args` (NaN each when it cannot run).
pub(crate) fn script_values(script: &str, args: &[&str], n: usize) -> Vec<f64> {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let out = Command::new(format!("{root}/.venv/bin/python"))
        .arg(format!("{root}/scripts/{script}"))
        .args(args)
        .env("OMP_NUM_THREADS", "1")
        .output();
    match out {
        Ok(o) if o.status.success() => {
            let text = String::from_utf8_lossy(&o.stdout);
            let values: Vec<f64> = text
                .split_whitespace()
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect();
            if values.len() == n {
                values
            } else {
                eprintln!("reference printed {text:?}, expected {n} numbers");
                vec![f64::NAN; n]
            }
        }
        Ok(o) => {
            eprintln!("reference failed: {}", String::from_utf8_lossy(&o.stderr));
            vec![f64::NAN; n]
        }
        Err(e) => {
            eprintln!("reference did not start: {e}");
            vec![f64::NAN; n]
        }
    }
}

/// The reference's modes (`scripts/bench_tdmpc_reference.py`'s last argument) and the suffix
/// each one's BENCH line carries: eager PyTorch, then every network through `torch.compile`.
#[allow(dead_code)] // not every bench that includes this file compares against both modes
pub(crate) const MODES: [(&str, &str); 2] = [("eager", ""), ("compiled", "_compiled")];

/// The TD-MPC reference's figure for `args` followed by each mode of [`MODES`], in their order.
#[allow(dead_code)] // not every bench that includes this file compares against both modes
pub(crate) fn pytorch_reference_modes(args: &[&str]) -> [f64; 2] {
    MODES.map(|(mode, _)| pytorch_reference(&[args, &[mode]].concat()))
}

/// One `BENCH <name><suffix>` line per mode of [`MODES`], ours against that mode's best figure,
/// the figures with `digits` decimals.
#[allow(dead_code)] // not every bench that includes this file compares against both modes
pub(crate) fn print_vs_modes(name: &str, ours: f64, refs: [f64; 2], unit: &str, digits: usize) {
    for ((_, suffix), reference) in MODES.iter().zip(refs) {
        println!(
            "BENCH {name}{suffix} ours={ours:.digits$} ref={reference:.digits$} ratio={:.3} unit={unit}",
            ours / reference
        );
    }
}
