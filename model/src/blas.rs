//! Single-precision matrix products through OpenBLAS (`scipy_cblas_sgemm` of the scipy-openblas32
//! wheel's library, linked by build.rs).
//!
//! Why not candle's own: candle's CPU matmul is the `gemm` crate, whose AVX-512 kernels need a
//! nightly compiler; on stable it runs its AVX2 kernels. Measured on this machine for the
//! networks' shapes (768–8576 rows × 134–262 → 101–256), single thread: 74–88 GFLOP/s with candle,
//! 106–135 GFLOP/s with OpenBLAS's AVX-512 kernels (the same library NumPy ships).

use std::os::raw::c_int;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Once;

const ROW_MAJOR: c_int = 101;
const NO_TRANS: c_int = 111;
const TRANS: c_int = 112;

unsafe extern "C" {
    fn scipy_cblas_sgemm(
        order: c_int,
        trans_a: c_int,
        trans_b: c_int,
        m: c_int,
        n: c_int,
        k: c_int,
        alpha: f32,
        a: *const f32,
        lda: c_int,
        b: *const f32,
        ldb: c_int,
        beta: f32,
        c: *mut f32,
        ldc: c_int,
    );
    fn scipy_openblas_set_num_threads(n: c_int);
}

static THREADS: Once = Once::new();

/// Floating-point operations of the products made so far (see [`product_flops`]).
static FLOPS: AtomicU64 = AtomicU64::new(0);

/// Floating-point operations of every product this process made so far, 2·m·n·k each: the
/// arithmetic the benches hold against the core's peak. Elementwise work (activations,
/// normalisations, losses) is O(rows·width) against a product's O(rows·width·fan-in) and is
/// not counted, so a fraction of peak computed from this is of the products' work.
pub fn product_flops() -> u64 {
    FLOPS.load(Ordering::Relaxed)
}

/// The single-precision product rate this core reaches, GFLOP/s: the best of `reps` products
/// of two `n × n` matrices through the same library and thread count as every product here.
pub fn measured_peak_gflops(n: usize, reps: usize) -> f64 {
    let a: Vec<f32> = (0..n * n)
        .map(|i| ((i % 97) as f32 - 48.0) / 97.0)
        .collect();
    let b: Vec<f32> = (0..n * n)
        .map(|i| ((i % 89) as f32 - 44.0) / 89.0)
        .collect();
    let mut c = vec![0.0f32; n * n];
    let flops = 2.0 * (n as f64).powi(3);
    let mut best = 0.0f64;
    for _ in 0..reps.max(1) {
        let start = std::time::Instant::now();
        sgemm(Op::Plain, Op::Plain, (n, n, n), &a, &b, 0.0, &mut c);
        best = best.max(flops / start.elapsed().as_secs_f64() / 1e9);
    }
    best
}

/// How a row-major operand enters the product.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Op {
    /// As stored.
    Plain,
    /// Transposed.
    Transposed,
}

/// `c ← op(a) · op(b) + beta · c` for row-major `op(a)` `[m, k]`, `op(b)` `[k, n]`, `c` `[m, n]`.
///
/// # Panics
/// When a slice is shorter than its shape says (a bug in the caller, never outside input).
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    op_a: Op,
    op_b: Op,
    (m, n, k): (usize, usize, usize),
    a: &[f32],
    b: &[f32],
    beta: f32,
    c: &mut [f32],
) {
    assert!(
        a.len() >= m * k && b.len() >= k * n && c.len() >= m * n,
        "sgemm: short operand"
    );
    if m == 0 || n == 0 {
        return;
    }
    FLOPS.fetch_add(2 * (m * n * k) as u64, Ordering::Relaxed);
    // Threads as candle counts them (RAYON_NUM_THREADS, which the supervisor sets per process).
    THREADS.call_once(|| {
        let threads = candle_core::utils::get_num_threads().max(1) as c_int;
        // SAFETY: sets a global of the library; no product is running before this call.
        unsafe { scipy_openblas_set_num_threads(threads) }
    });
    let (lda, trans_a) = match op_a {
        Op::Plain => (k, NO_TRANS),
        Op::Transposed => (m, TRANS),
    };
    let (ldb, trans_b) = match op_b {
        Op::Plain => (n, NO_TRANS),
        Op::Transposed => (k, TRANS),
    };
    let int = |x: usize| c_int::try_from(x).expect("matrix dimension fits a C int");
    // SAFETY: the slices hold at least the elements the shapes and leading dimensions address
    // (checked above), `c` does not alias `a` or `b` (a `&mut` borrow), and the library only reads
    // `a`, `b` and writes `c` within those bounds.
    unsafe {
        scipy_cblas_sgemm(
            ROW_MAJOR,
            trans_a,
            trans_b,
            int(m),
            int(n),
            int(k),
            1.0,
            a.as_ptr(),
            int(lda),
            b.as_ptr(),
            int(ldb),
            beta,
            c.as_mut_ptr(),
            int(n),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn products_count_their_work_and_the_peak_is_measured() {
        let before = product_flops();
        let mut c = vec![0.0f32; 6];
        sgemm(
            Op::Plain,
            Op::Plain,
            (2, 3, 4),
            &[1.0; 8],
            &[1.0; 12],
            0.0,
            &mut c,
        );
        // Other tests may multiply at the same time: at least this product's 2·2·3·4.
        assert!(product_flops() - before >= 48);
        assert_eq!(c, [4.0; 6]);
        assert!(measured_peak_gflops(64, 2) > 0.1);
    }

    #[test]
    fn products_in_every_orientation_match_the_definition() {
        let (m, n, k) = (5, 3, 4);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.71).cos()).collect();
        let transpose = |x: &[f32], rows: usize, cols: usize| -> Vec<f32> {
            (0..cols * rows)
                .map(|i| x[(i % rows) * cols + i / rows])
                .collect()
        };
        let want: Vec<f32> = (0..m * n)
            .map(|i| (0..k).map(|p| a[(i / n) * k + p] * b[p * n + i % n]).sum())
            .collect();
        let (at, bt) = (transpose(&a, m, k), transpose(&b, k, n));
        for (op_a, op_b, x, y) in [
            (Op::Plain, Op::Plain, &a, &b),
            (Op::Transposed, Op::Plain, &at, &b),
            (Op::Plain, Op::Transposed, &a, &bt),
            (Op::Transposed, Op::Transposed, &at, &bt),
        ] {
            // beta = 1 adds to what c holds.
            let mut c = vec![1.0f32; m * n];
            sgemm(op_a, op_b, (m, n, k), x, y, 1.0, &mut c);
            for (got, want) in c.iter().zip(&want) {
                assert!(
                    (got - 1.0 - want).abs() < 1e-5,
                    "{op_a:?} {op_b:?}: {got} vs {want}"
                );
            }
        }
    }
}
