//! Times both Kendall tau algorithms over K, to find where Knight's merge algorithm overtakes the
//! quadratic walk (`kendall::QUADRATIC_UP_TO`). Not a benchmark against a reference: a tool to
//! set one constant.
use cash::kendall::{pairs_merge, pairs_quadratic, MergeScratch};
use std::time::Instant;
fn main() {
    let mut s = MergeScratch::default();
    for k in [8usize, 16, 24, 32, 48, 64, 96, 128, 256] {
        let a: Vec<f64> = (0..k).map(|i| ((i * 7919) % 1009) as f64).collect();
        let b: Vec<f64> = (0..k).map(|i| ((i * 104729) % 1013) as f64).collect();
        let reps = 2_000_000 / k;
        let t = Instant::now();
        let mut acc = 0;
        for _ in 0..reps {
            acc += pairs_quadratic(std::hint::black_box(&a), &b).discordant;
        }
        let q = t.elapsed().as_secs_f64() / reps as f64;
        let t = Instant::now();
        for _ in 0..reps {
            acc += pairs_merge(std::hint::black_box(&a), &b, &mut s).discordant;
        }
        let m = t.elapsed().as_secs_f64() / reps as f64;
        println!(
            "K={k:4} quadratic {:8.0} ns merge {:8.0} ns ({acc})",
            q * 1e9,
            m * 1e9
        );
    }
}
