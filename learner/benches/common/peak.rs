//! The `…_fraction_of_peak` line of the benches that hold a hot path against the core's limit
//! (`bench learner`, `bench planner`, `bench arc`, which include this file).

/// Prints the work of one `name` call (product FLOPs, from `cash_model::blas`), the GFLOP/s
/// achieved at `per_second` calls/s, and a BENCH line of that rate against `peak_gflops`, the
/// core's sgemm rate measured in the same run.
pub(crate) fn print_fraction_of_peak(
    name: &str,
    flops_per_call: f64,
    per_second: f64,
    peak_gflops: f64,
) {
    let achieved = flops_per_call * per_second / 1e9;
    eprintln!(
        "{name}: {:.3} GFLOP of products per call, {achieved:.1} GFLOP/s achieved, sgemm peak {peak_gflops:.1} GFLOP/s",
        flops_per_call / 1e9
    );
    println!(
        "BENCH {name}_fraction_of_peak ours={achieved:.2} ref={peak_gflops:.2} ratio={:.3} unit=GFLOP/s",
        achieved / peak_gflops
    );
}
