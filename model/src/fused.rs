//! Fused CPU kernels, each with its own backward pass, for the elementwise parts of TD-MPC's
//! networks: the linear layer (its products through OpenBLAS), Mish, LayerNorm, SimNorm, the two-hot cross-entropy and the two-hot
//! expectation; and CrossQ's batch normalisation (over the rows, per column).
//!
//! Why hand-written: candle composes each of these from 6–12 elementwise ops, every one a pass
//! over memory with its own allocation (and glibc's `tanhf` behind Mish), and its own fused
//! versions (candle_nn's `LayerNorm`, `softmax_last_dim`) have no backward pass. Profiling the
//! learner's update (perf, `deploy/cash bench learner`) put over three quarters of its time there
//! and a sixth in matrix products. Each kernel here is one pass forward and one backward, over
//! rows of the last dimension; `layers::tests` and this module's tests check values and gradients
//! against the composed definitions.

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Storage, Tensor,
};
use multiversion::multiversion;

use crate::blas::{self, Op};

type CResult<T> = candle_core::Result<T>;

/// The f32 values of a contiguous CPU layout.
fn values<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> CResult<&'a [f32]> {
    let CpuStorage::F32(v) = storage else {
        bail!("{op}: only f32 tensors are supported")
    };
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{op}: the input must be contiguous"),
    }
}

/// Runs `f` on the f32 values of `t` (made contiguous first if it is not).
fn with_values<R>(t: &Tensor, op: &str, f: impl FnOnce(&[f32]) -> CResult<R>) -> CResult<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        bail!("{op}: only CPU tensors are supported")
    };
    f(values(cpu, layout, op)?)
}

fn row_width(shape: &Shape) -> usize {
    shape.dims().last().copied().unwrap_or(1).max(1)
}

/// `eˣ` in a form the compiler vectorises (libm's `expf` is one call per element): Cephes'
/// range reduction `x = n·ln 2 + r` and a degree-7 polynomial for `eʳ`, within 2 ulp of `expf`
/// on the range that matters (tested); NaN stays NaN, the ends saturate to f32's range.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest by adding and removing 1.5·2²³ (no `floor` call, which on the baseline
    // x86-64 target is a libm function and stops vectorisation).
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.3, 88.3);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let er = p * r * r + r + 1.0;
    // 2ⁿ from the bits of `ROUND + n + 127`, whose low mantissa bits hold the integer n + 127
    // above ROUND's own: integer arithmetic only (`n as i32` saturates and maps NaN to 0, which
    // the compiler does lane by lane instead of vectorising).
    let biased = (n + (ROUND + 127.0))
        .to_bits()
        .wrapping_sub(ROUND.to_bits());
    f32::from_bits(biased << 23) * er
}

// The elementwise kernels below are compiled three times, for AVX-512, for AVX2 + FMA and for
// the baseline x86-64 target, and the widest the CPU has is chosen at run time (`multiversion`):
// the baseline vectorises loops such as [`exp`]'s 4 lanes wide, AVX2 8 and AVX-512 16 (a
// planner's prediction spent as long in its Swish as in its matrix products at 4 lanes). Every
// helper they call is `#[inline(always)]`, so that it is compiled with the kernel's features.
// No FMA contraction happens without fast-math, so each version computes the same bits.

/// `f(aᵢ, bᵢ)` for every i, into a new vector, as one loop in its caller's kernel. (A `collect`
/// stays a call compiled outside the kernel's features; a copy or a zeroed vector to overwrite
/// would be one more pass over memory.)
#[inline(always)]
fn map_into(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> Vec<f32> {
    let n = a.len().min(b.len());
    let mut y = Vec::with_capacity(n);
    for ((out, &a), &b) in y.spare_capacity_mut().iter_mut().zip(a).zip(b) {
        out.write(f(a, b));
    }
    // SAFETY: the loop above wrote the first n values (the capacity is n, and both inputs have
    // at least n values).
    unsafe { y.set_len(n) };
    y
}

/// Swish, `x·σ(x)`, in place.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
pub fn swish_in_place(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x /= 1.0 + exp(-*x));
}

/// `Σ f(vᵢ)` over 16 accumulators, so that the compiler vectorises it (a single running sum is a
/// sequential dependency it may not reorder).
#[inline(always)]
fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 16];
    let chunks = v.chunks_exact(16);
    let rest: f32 = chunks.remainder().iter().map(|&x| f(x)).sum();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += f(x);
        }
    }
    acc.iter().sum::<f32>() + rest
}

/// `Σ aᵢ·bᵢ` over 16 accumulators, as [`lane_sum`].
#[inline(always)]
fn lane_dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let rest: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + rest
}

/// `exp(x)`, the one transcendental of Mish and its derivative, and what follows from it:
/// `tanh(softplus(x)) = n / (n + 2)` with `n = eˣ(eˣ + 2)`. Above 20, Mish is x to f32 precision.
/// Branch-free, so that its callers' loops vectorise: at 20 both parts already round to 1.0 in
/// f32, so clamping there gives exactly the values above it.
#[inline(always)]
fn mish_parts(x: f32) -> (f32, f32) {
    let e = exp(x.min(20.0));
    let n = e * (e + 2.0);
    (n / (n + 2.0), e / (1.0 + e))
}

#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn mish_forward(x: &[f32]) -> Vec<f32> {
    map_into(x, x, |x, _| x * mish_parts(x).0)
}

/// d/dx x·tanh(sp(x)) = tanh(sp) + x·sech²(sp)·σ(x), times the output's gradient `g`.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn mish_backward(x: &[f32], g: &[f32]) -> Vec<f32> {
    map_into(x, g, |x, g| {
        let (t, sigmoid) = mish_parts(x);
        g * (t + x * (1.0 - t * t) * sigmoid)
    })
}

struct MishOp;

impl CustomOp1 for MishOp {
    fn name(&self) -> &'static str {
        "mish"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = values(storage, layout, "mish")?;
        let y = mish_forward(x);
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> CResult<Option<Tensor>> {
        let dx = with_values(arg, "mish", |x| {
            with_values(grad, "mish", |g| Ok(mish_backward(x, g)))
        })?;
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// Mish, `x · tanh(ln(1 + eˣ))`, fused.
pub fn mish(x: &Tensor) -> CResult<Tensor> {
    x.apply_op1(MishOp)
}

struct LinearOp;

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let (x, w, bias) = (
            values(xs, xl, "linear")?,
            values(ws, wl, "linear")?,
            values(bs, bl, "linear")?,
        );
        let (fan_out, fan_in) = match wl.dims() {
            [o, i] => (*o, *i),
            d => bail!("linear: a weight of shape {d:?}"),
        };
        if xl.dims().len() != 2 || xl.dims()[1] != fan_in || bias.len() != fan_out {
            bail!(
                "linear: input {:?}, weight [{fan_out}, {fan_in}], bias {}",
                xl.dims(),
                bias.len()
            );
        }
        let rows = xl.dims()[0];
        // y = b (every row), then y += x·Wᵀ.
        // (By copies of the row, not a cycled iterator, which is filled one value at a time.)
        let mut y: Vec<f32> = bias.repeat(rows);
        blas::sgemm(
            Op::Plain,
            Op::Transposed,
            (rows, fan_out, fan_in),
            x,
            w,
            1.0,
            &mut y,
        );
        Ok((CpuStorage::F32(y), Shape::from((rows, fan_out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, fan_in) = x.dims2()?;
        let fan_out = w.dims2()?.0;
        // Only what the graph needs: a layer evaluated with constant weights (a policy loss
        // through the Qs, as TD-MPC2 detaches them) skips dW and db, an input that is data
        // (observations) skips dx. Each skipped product is a third of the layer's backward work.
        let (need_x, need_w) = (x.track_op(), w.track_op() || bias.track_op());
        let (dx, dw, db) = with_values(x, "linear", |x| {
            with_values(w, "linear", |w| {
                with_values(grad, "linear", |g| {
                    // dx = g·W, dW = gᵀ·x, db = column sums of g (accumulated row by row).
                    let dx = need_x.then(|| {
                        let mut dx = vec![0.0f32; rows * fan_in];
                        let shape = (rows, fan_in, fan_out);
                        blas::sgemm(Op::Plain, Op::Plain, shape, g, w, 0.0, &mut dx);
                        dx
                    });
                    let dw_db = need_w.then(|| {
                        let mut dw = vec![0.0f32; fan_out * fan_in];
                        let shape = (fan_out, fan_in, rows);
                        blas::sgemm(Op::Transposed, Op::Plain, shape, g, x, 0.0, &mut dw);
                        let mut db = vec![0.0f32; fan_out];
                        for row in g.chunks_exact(fan_out) {
                            db.iter_mut().zip(row).for_each(|(d, g)| *d += g);
                        }
                        (dw, db)
                    });
                    let (dw, db) = dw_db.unzip();
                    Ok((dx, dw, db))
                })
            })
        })?;
        let device = x.device();
        let tensor = |v: Option<Vec<f32>>, like: &Tensor| {
            v.map(|v| Tensor::from_vec(v, like.shape(), device))
                .transpose()
        };
        Ok((tensor(dx, x)?, tensor(dw, w)?, tensor(db, bias)?))
    }
}

/// `x·Wᵀ + b` for `x` `[rows, in]`, `W` `[out, in]`, `b` `[out]`, its products through OpenBLAS
/// ([`crate::blas`]), fused with the bias.
pub fn linear(x: &Tensor, weight: &Tensor, bias: &Tensor) -> CResult<Tensor> {
    x.contiguous()?.apply_op3(weight, bias, LinearOp)
}

/// PyTorch's default LayerNorm epsilon.
pub const LN_EPS: f32 = 1e-5;

/// Mean and 1/std of one row.
#[inline(always)]
fn moments(row: &[f32]) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = lane_sum(row, |v| v) / n;
    let var = lane_sum(row, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + LN_EPS).sqrt())
}

struct LayerNormOp;

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "layer_norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = values(xs, xl, "layer_norm")?;
        let (gamma, beta) = (values(gs, gl, "layer_norm")?, values(bs, bl, "layer_norm")?);
        let width = row_width(xl.shape());
        if gamma.len() != width || beta.len() != width {
            bail!("layer_norm: scale and shift must have the row's {width} values");
        }
        let y = layer_norm_forward(x, gamma, beta, width);
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let width = row_width(x.shape());
        let (dx, dgamma, dbeta) = with_values(x, "layer_norm", |x| {
            with_values(gamma, "layer_norm", |gamma| {
                with_values(grad, "layer_norm", |grad| {
                    Ok(layer_norm_backward(x, gamma, grad, width))
                })
            })
        })?;
        let device = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), device)?),
            Some(Tensor::from_vec(dgamma, gamma.shape(), device)?),
            Some(Tensor::from_vec(dbeta, beta.shape(), device)?),
        ))
    }
}

/// LayerNorm of rows of `width` values with scale `gamma` and shift `beta`.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn layer_norm_forward(x: &[f32], gamma: &[f32], beta: &[f32], width: usize) -> Vec<f32> {
    assert!(
        gamma.len() == width && beta.len() == width,
        "checked by the caller"
    );
    let rows = x.len() / width;
    let mut y = Vec::with_capacity(rows * width);
    let out = y.spare_capacity_mut().chunks_exact_mut(width);
    for (out, row) in out.zip(x.chunks_exact(width)) {
        let (mean, rstd) = moments(row);
        for (o, (v, (g, b))) in out.iter_mut().zip(row.iter().zip(gamma.iter().zip(beta))) {
            o.write((v - mean) * rstd * g + b);
        }
    }
    // SAFETY: the loop wrote all `rows` rows of `width` values (`gamma` and `beta` have `width`
    // values, asserted above).
    unsafe { y.set_len(rows * width) };
    y
}

/// LayerNorm's gradients `(dx, dγ, dβ)` from its input rows `x` of `width` values, its scale and
/// the output's gradient. Every row's sums are lane sums over the products kept in two row
/// buffers, so that the loops vectorise (a running sum is a dependency the compiler keeps).
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn layer_norm_backward(
    x: &[f32],
    gamma: &[f32],
    grad: &[f32],
    width: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut dx = Vec::with_capacity(x.len());
    let (mut dgamma, mut dbeta) = (vec![0.0f32; width], vec![0.0f32; width]);
    let (mut gy, mut xhat) = (vec![0.0f32; width], vec![0.0f32; width]);
    for (row, g) in x.chunks_exact(width).zip(grad.chunks_exact(width)) {
        let (mean, rstd) = moments(row);
        for i in 0..width {
            xhat[i] = (row[i] - mean) * rstd;
            dgamma[i] += g[i] * xhat[i];
            dbeta[i] += g[i];
            gy[i] = g[i] * gamma[i];
        }
        let m1 = lane_sum(&gy, |v| v) / width as f32;
        let m2 = lane_dot(&gy, &xhat) / width as f32;
        dx.extend(
            gy.iter()
                .zip(&xhat)
                .map(|(gy, xhat)| rstd * (gy - m1 - xhat * m2)),
        );
    }
    (dx, dgamma, dbeta)
}

/// `(x − mean) / sqrt(var + ε) · γ + β` over the last dimension, fused.
pub fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor) -> CResult<Tensor> {
    x.apply_op3(gamma, beta, LayerNormOp)
}

/// Per-column mean and biased variance of a `[rows, columns]` tensor (no gradient): one pass
/// for the means, one for the variances, both along rows so that the columns vectorise.
pub fn column_moments(x: &Tensor) -> CResult<(Vec<f32>, Vec<f32>)> {
    let width = row_width(x.shape());
    with_values(x, "column_moments", |v| Ok(moments_by_column(v, width)))
}

fn moments_by_column(v: &[f32], width: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (v.len() / width).max(1) as f32;
    let mut mean = vec![0.0f32; width];
    for row in v.chunks_exact(width) {
        for (m, &x) in mean.iter_mut().zip(row) {
            *m += x;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n);
    let mut var = vec![0.0f32; width];
    for row in v.chunks_exact(width) {
        for ((s, &x), &m) in var.iter_mut().zip(row).zip(&mean) {
            *s += (x - m) * (x - m);
        }
    }
    var.iter_mut().for_each(|s| *s /= n);
    (mean, var)
}

struct BatchNormOp {
    eps: f32,
}

impl BatchNormOp {
    /// The batch's mean and 1/σ per column.
    fn stats(&self, x: &[f32], width: usize) -> (Vec<f32>, Vec<f32>) {
        let (mean, var) = moments_by_column(x, width);
        let rstd = var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        (mean, rstd)
    }
}

impl CustomOp3 for BatchNormOp {
    fn name(&self) -> &'static str {
        "batch_norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = values(xs, xl, "batch_norm")?;
        let (gamma, beta) = (values(gs, gl, "batch_norm")?, values(bs, bl, "batch_norm")?);
        let width = row_width(xl.shape());
        if gamma.len() != width || beta.len() != width {
            bail!("batch_norm: scale and shift must have the row's {width} values");
        }
        let (mean, rstd) = self.stats(x, width);
        // Per column, y = x·a + c with a = γ/σ and c = β − μ·a.
        let a: Vec<f32> = rstd.iter().zip(gamma).map(|(r, g)| r * g).collect();
        let c: Vec<f32> = beta
            .iter()
            .zip(&mean)
            .zip(&a)
            .map(|((b, m), a)| b - m * a)
            .collect();
        let mut y = Vec::with_capacity(x.len());
        for row in x.chunks_exact(width) {
            y.extend(row.iter().zip(&a).zip(&c).map(|((v, a), c)| v * a + c));
        }
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let width = row_width(x.shape());
        let (dx, dgamma, dbeta) = with_values(x, "batch_norm", |x| {
            with_values(gamma, "batch_norm", |gamma| {
                with_values(grad, "batch_norm", |grad| {
                    let (mean, rstd) = self.stats(x, width);
                    let n = (x.len() / width).max(1) as f32;
                    // Column sums of g and g·x̂ give dβ and dγ; dx = γ/σ·(g − mean g − x̂·mean(g·x̂)).
                    let (mut dgamma, mut dbeta) = (vec![0.0f32; width], vec![0.0f32; width]);
                    for (row, g) in x.chunks_exact(width).zip(grad.chunks_exact(width)) {
                        for i in 0..width {
                            let xhat = (row[i] - mean[i]) * rstd[i];
                            dgamma[i] += g[i] * xhat;
                            dbeta[i] += g[i];
                        }
                    }
                    let mut dx = Vec::with_capacity(x.len());
                    for (row, g) in x.chunks_exact(width).zip(grad.chunks_exact(width)) {
                        dx.extend((0..width).map(|i| {
                            let xhat = (row[i] - mean[i]) * rstd[i];
                            gamma[i] * rstd[i] * (g[i] - (dbeta[i] + xhat * dgamma[i]) / n)
                        }));
                    }
                    Ok((dx, dgamma, dbeta))
                })
            })
        })?;
        let device = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), device)?),
            Some(Tensor::from_vec(dgamma, gamma.shape(), device)?),
            Some(Tensor::from_vec(dbeta, beta.shape(), device)?),
        ))
    }
}

/// `(x − μ_B) / sqrt(σ²_B + ε) · γ + β` per column of a `[rows, columns]` input, μ_B and σ²_B
/// the batch's (biased) moments over the rows, fused with its backward pass (the gradient flows
/// through the moments, as batch normalisation's does).
pub fn batch_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> CResult<Tensor> {
    x.contiguous()?
        .apply_op3(gamma, beta, BatchNormOp { eps: eps as f32 })
}

/// The largest of `v` over 8 running maxima (NaN-ignoring `max` is a dependency the compiler
/// will not reorder by itself).
#[inline(always)]
fn lane_max(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 8];
    let chunks = v.chunks_exact(8);
    let rest = chunks
        .remainder()
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a = a.max(x);
        }
    }
    acc.iter().copied().fold(rest, f32::max)
}

/// Softmax of one group in place (max subtracted first), each pass a vectorisable loop.
#[inline(always)]
fn softmax_in_place(v: &mut [f32]) {
    let max = lane_max(v);
    v.iter_mut().for_each(|x| *x = exp(*x - max));
    let inv = 1.0 / lane_sum(v, |x| x);
    v.iter_mut().for_each(|x| *x *= inv);
}

/// Softmax within each group of `group` consecutive values, in place.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn softmax_groups(v: &mut [f32], group: usize) {
    for g in v.chunks_exact_mut(group) {
        softmax_in_place(g);
    }
}

struct SimNormOp(usize);

impl CustomOp1 for SimNormOp {
    fn name(&self) -> &'static str {
        "simnorm"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let mut y = values(storage, layout, "simnorm")?.to_vec();
        if self.0 == 0 || !y.len().is_multiple_of(self.0) {
            bail!(
                "simnorm: {} values do not split into groups of {}",
                y.len(),
                self.0
            );
        }
        softmax_groups(&mut y, self.0);
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> CResult<Option<Tensor>> {
        // Softmax's Jacobian-vector product: y ⊙ (g − Σ g·y) per group.
        let dx = with_values(res, "simnorm", |y| {
            with_values(grad, "simnorm", |g| {
                let mut dx = Vec::with_capacity(y.len());
                for (y, g) in y.chunks_exact(self.0).zip(g.chunks_exact(self.0)) {
                    let dot: f32 = y.iter().zip(g).map(|(y, g)| y * g).sum();
                    dx.extend(y.iter().zip(g).map(|(y, g)| y * (g - dot)));
                }
                Ok(dx)
            })
        })?;
        Ok(Some(Tensor::from_vec(dx, res.shape(), res.device())?))
    }
}

/// Softmax within consecutive groups of `group` features (TD-MPC2's SimNorm), fused.
pub fn simnorm(x: &Tensor, group: usize) -> CResult<Tensor> {
    x.apply_op1(SimNormOp(group))
}

/// Evenly spaced bins in symlog space (TD-MPC2's discrete regression).
#[derive(Debug, Clone, Copy)]
pub struct Bins {
    /// Number of bins (≥ 2).
    pub count: usize,
    /// Lowest bin.
    pub vmin: f32,
    /// Highest bin.
    pub vmax: f32,
}

impl Bins {
    fn size(&self) -> f32 {
        (self.vmax - self.vmin) / (self.count - 1) as f32
    }

    /// Every bin's value, lowest first.
    fn values(&self) -> Vec<f32> {
        (0..self.count).map(|i| self.value(i)).collect()
    }

    /// The value of bin `i`.
    #[inline]
    fn value(&self, i: usize) -> f32 {
        self.vmin + i as f32 * self.size()
    }

    /// The two-hot encoding of `target` as (lower bin, its weight, the upper bin's weight).
    #[inline]
    fn two_hot(&self, target: f32) -> (usize, f32, f32) {
        let s = (target.signum() * target.abs().ln_1p()).clamp(self.vmin, self.vmax);
        let position = (s - self.vmin) / self.size();
        let low = position.floor().clamp(0.0, (self.count - 1) as f32);
        let upper = position - low;
        (low as usize, 1.0 - upper, upper)
    }
}

/// −Σ two_hot·log_softmax = logsumexp − Σ two_hot·logit, for each row of logits and its target.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn two_hot_loss_rows(logits: &[f32], targets: &[f32], bins: Bins) -> Vec<f32> {
    let mut loss = Vec::with_capacity(targets.len());
    for (row, &t) in logits.chunks_exact(bins.count).zip(targets) {
        let max = lane_max(row);
        let lse = max + lane_sum(row, |l| exp(l - max)).ln();
        let (low, w_low, w_high) = bins.two_hot(t);
        let high = row.get(low + 1).copied().unwrap_or(0.0);
        loss.push(lse - w_low * row[low] - w_high * high);
    }
    loss
}

/// The loss's gradient, `g · (softmax − two_hot)`, over the logits `d` in place.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn two_hot_loss_backward_rows(d: &mut [f32], targets: &[f32], grad: &[f32], bins: Bins) {
    for ((row, &t), &g) in d.chunks_exact_mut(bins.count).zip(targets).zip(grad) {
        softmax_in_place(row);
        let (low, w_low, w_high) = bins.two_hot(t);
        row[low] -= w_low;
        if let Some(h) = row.get_mut(low + 1) {
            *h -= w_high;
        }
        row.iter_mut().for_each(|v| *v *= g);
    }
}

struct TwoHotCrossEntropyOp(Bins);

impl TwoHotCrossEntropyOp {
    fn check(&self, logits: usize, targets: usize) -> CResult<usize> {
        let bins = self.0.count;
        if bins < 2 || logits != targets * bins {
            bail!("two_hot_cross_entropy: {logits} logits for {targets} targets over {bins} bins");
        }
        Ok(targets)
    }
}

impl CustomOp2 for TwoHotCrossEntropyOp {
    fn name(&self) -> &'static str {
        "two_hot_cross_entropy"
    }

    fn cpu_fwd(
        &self,
        ls: &CpuStorage,
        ll: &Layout,
        ts: &CpuStorage,
        tl: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let (logits, targets) = (values(ls, ll, "two_hot")?, values(ts, tl, "two_hot")?);
        self.check(logits.len(), targets.len())?;
        let loss = two_hot_loss_rows(logits, targets, self.0);
        Ok((CpuStorage::F32(loss), tl.shape().clone()))
    }

    fn bwd(
        &self,
        logits: &Tensor,
        targets: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let dlogits = with_values(logits, "two_hot", |logits| {
            with_values(targets, "two_hot", |targets| {
                with_values(grad, "two_hot", |grad| {
                    let mut d = logits.to_vec();
                    two_hot_loss_backward_rows(&mut d, targets, grad, self.0);
                    Ok(d)
                })
            })
        })?;
        // The targets are TD targets and rewards: constants of the loss.
        Ok((
            Some(Tensor::from_vec(dlogits, logits.shape(), logits.device())?),
            None,
        ))
    }
}

/// Cross-entropy `[..., 1]` of `logits` `[..., bins]` against the two-hot encoding of the
/// scalar `targets` `[..., 1]` (no gradient flows to the targets), fused.
pub fn two_hot_cross_entropy(logits: &Tensor, targets: &Tensor, bins: Bins) -> CResult<Tensor> {
    logits.apply_op2(targets, TwoHotCrossEntropyOp(bins))
}

/// Each row's expected bin value under the softmax of its logits.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn expectation_rows(logits: &[f32], bins: Bins) -> Vec<f32> {
    let values = bins.values();
    let mut p = vec![0.0f32; bins.count];
    let mut out = Vec::with_capacity(logits.len() / bins.count);
    for row in logits.chunks_exact(bins.count) {
        p.copy_from_slice(row);
        softmax_in_place(&mut p);
        out.push(lane_dot(&p, &values));
    }
    out
}

/// ∂E/∂logit_i = p_i·(v_i − E), times the output's gradient, over the logits `d` in place.
#[multiversion(targets("x86_64+avx512f", "x86_64+avx2+fma"))]
fn expectation_backward_rows(d: &mut [f32], expected: &[f32], grad: &[f32], bins: Bins) {
    let values = bins.values();
    for ((row, &e), &g) in d.chunks_exact_mut(bins.count).zip(expected).zip(grad) {
        softmax_in_place(row);
        for (p, v) in row.iter_mut().zip(&values) {
            *p *= g * (v - e);
        }
    }
}

struct TwoHotExpectationOp(Bins);

impl CustomOp1 for TwoHotExpectationOp {
    fn name(&self) -> &'static str {
        "two_hot_expectation"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let logits = values(storage, layout, "two_hot_expectation")?;
        let bins = self.0.count;
        if bins < 2 || !logits.len().is_multiple_of(bins) {
            bail!(
                "two_hot_expectation: {} logits over {bins} bins",
                logits.len()
            );
        }
        let out = expectation_rows(logits, self.0);
        let mut dims = layout.dims().to_vec();
        *dims.last_mut().expect("logits have a bin dimension") = 1;
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> CResult<Option<Tensor>> {
        let d = with_values(arg, "two_hot_expectation", |logits| {
            with_values(res, "two_hot_expectation", |expected| {
                with_values(grad, "two_hot_expectation", |grad| {
                    let mut d = logits.to_vec();
                    expectation_backward_rows(&mut d, expected, grad, self.0);
                    Ok(d)
                })
            })
        })?;
        Ok(Some(Tensor::from_vec(d, arg.shape(), arg.device())?))
    }
}

/// The expected bin value `[..., 1]` (symlog space) under the softmax of `logits` `[..., bins]`,
/// fused.
pub fn two_hot_expectation(logits: &Tensor, bins: Bins) -> CResult<Tensor> {
    logits.apply_op1(TwoHotExpectationOp(bins))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    fn close(a: &Tensor, b: &Tensor, tol: f32) {
        let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!((x - y).abs() <= tol * (1.0 + y.abs()), "[{i}] {x} vs {y}");
        }
    }

    fn input(dims: &[usize], scale: f32) -> Var {
        let n: usize = dims.iter().product();
        // Deterministic values spread over negative and positive, some beyond Mish's cut-off.
        let v: Vec<f32> = (0..n)
            .map(|i| scale * ((i as f32 * 0.7311).sin() + 0.3 * (i as f32 * 0.13).cos()))
            .collect();
        Var::from_vec(v, dims, &Device::Cpu).unwrap()
    }

    /// Values and gradients (of Σ w·f(x) with fixed weights w) of a fused op against its
    /// composed definition.
    fn check(
        x: &Var,
        fused: impl Fn(&Tensor) -> Tensor,
        composed: impl Fn(&Tensor) -> Tensor,
        tol: f32,
    ) {
        let (yf, yc) = (fused(x.as_tensor()), composed(x.as_tensor()));
        close(&yf, &yc, tol);
        let w = input(yf.dims(), 1.0).as_tensor().sin().unwrap();
        let gf = (&yf * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gc = (&yc * &w).unwrap().sum_all().unwrap().backward().unwrap();
        close(
            gf.get(x.as_tensor()).unwrap(),
            gc.get(x.as_tensor()).unwrap(),
            tol,
        );
    }

    #[test]
    fn swish_matches_its_definition() {
        let mut v: Vec<f32> = (-3000..3000).map(|i| i as f32 * 0.03).collect();
        let want: Vec<f32> = v.iter().map(|&x| x / (1.0 + (-x).exp())).collect();
        swish_in_place(&mut v);
        for (g, w) in v.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-6 * w.abs().max(1.0), "{g} vs {w}");
        }
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm() {
        let ulp = |x: f32| f32::from_bits(x.to_bits() + 1) - x;
        for i in 0..200_000 {
            let x = -87.0 + 175.0 * i as f32 / 200_000.0;
            let (got, want) = (exp(x), x.exp());
            assert!(
                (got - want).abs() <= 2.0 * ulp(want),
                "exp({x}) = {got}, libm {want}"
            );
        }
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(exp(-1000.0), (-87.3f32).exp());
        assert!(exp(1000.0).is_finite());
    }

    #[test]
    fn mish_matches_its_definition() {
        let x = input(&[7, 33], 25.0);
        check(
            &x,
            |x| mish(x).unwrap(),
            |x| {
                let softplus = (x.relu().unwrap()
                    + (x.abs().unwrap().neg().unwrap().exp().unwrap() + 1.0)
                        .unwrap()
                        .log()
                        .unwrap())
                .unwrap();
                (x * softplus.tanh().unwrap()).unwrap()
            },
            1e-5,
        );
    }

    #[test]
    fn layer_norm_matches_its_definition_with_every_gradient() {
        let x = input(&[2, 5, 16], 3.0);
        let gamma = input(&[16], 1.0);
        let beta = input(&[16], 0.5);
        let composed = |x: &Tensor| {
            let mean = x.mean_keepdim(D::Minus1).unwrap();
            let c = x.broadcast_sub(&mean).unwrap();
            let var = c.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
            c.broadcast_div(&(var + f64::from(LN_EPS)).unwrap().sqrt().unwrap())
                .unwrap()
                .broadcast_mul(gamma.as_tensor())
                .unwrap()
                .broadcast_add(beta.as_tensor())
                .unwrap()
        };
        let fused = |x: &Tensor| layer_norm(x, gamma.as_tensor(), beta.as_tensor()).unwrap();
        check(&x, fused, composed, 1e-4);
        let w = input(&[2, 5, 16], 1.0).as_tensor().cos().unwrap();
        let gf = (fused(x.as_tensor()) * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gc = (composed(x.as_tensor()) * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for p in [&gamma, &beta] {
            close(
                gf.get(p.as_tensor()).unwrap(),
                gc.get(p.as_tensor()).unwrap(),
                1e-4,
            );
        }
    }

    #[test]
    fn batch_norm_matches_its_definition_with_every_gradient() {
        let x = input(&[24, 9], 3.0);
        let gamma = input(&[9], 1.0);
        let beta = input(&[9], 0.5);
        let eps = 1e-3;
        let composed = |x: &Tensor| {
            let mean = x.mean_keepdim(0).unwrap();
            let c = x.broadcast_sub(&mean).unwrap();
            let var = c.sqr().unwrap().mean_keepdim(0).unwrap();
            c.broadcast_div(&(var + eps).unwrap().sqrt().unwrap())
                .unwrap()
                .broadcast_mul(gamma.as_tensor())
                .unwrap()
                .broadcast_add(beta.as_tensor())
                .unwrap()
        };
        let fused = |x: &Tensor| batch_norm(x, gamma.as_tensor(), beta.as_tensor(), eps).unwrap();
        check(&x, fused, composed, 1e-4);
        let w = input(&[24, 9], 1.0).as_tensor().cos().unwrap();
        let grads = |y: Tensor| (y * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let (gf, gc) = (grads(fused(x.as_tensor())), grads(composed(x.as_tensor())));
        for p in [&gamma, &beta] {
            close(
                gf.get(p.as_tensor()).unwrap(),
                gc.get(p.as_tensor()).unwrap(),
                1e-4,
            );
        }
        let (mean, var) = column_moments(x.as_tensor()).unwrap();
        let want_mean = x.as_tensor().mean(0).unwrap();
        close(&Tensor::new(mean, &Device::Cpu).unwrap(), &want_mean, 1e-5);
        let want_var = x
            .as_tensor()
            .broadcast_sub(&x.as_tensor().mean_keepdim(0).unwrap())
            .unwrap()
            .sqr()
            .unwrap()
            .mean(0)
            .unwrap();
        close(&Tensor::new(var, &Device::Cpu).unwrap(), &want_var, 1e-5);
    }

    #[test]
    fn linear_matches_a_matmul_plus_bias_with_every_gradient() {
        let x = input(&[12, 10], 2.0);
        let w = input(&[7, 10], 0.5);
        let b = input(&[7], 1.0);
        let composed = |x: &Tensor| {
            x.matmul(&w.as_tensor().t().unwrap())
                .unwrap()
                .broadcast_add(b.as_tensor())
                .unwrap()
        };
        let fused = |x: &Tensor| linear(x, w.as_tensor(), b.as_tensor()).unwrap();
        check(&x, fused, composed, 1e-5);
        let weights = input(&[12, 7], 1.0).as_tensor().cos().unwrap();
        let sum = |y: Tensor| {
            (y * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap()
        };
        let (gf, gc) = (sum(fused(x.as_tensor())), sum(composed(x.as_tensor())));
        for p in [&w, &b] {
            close(
                gf.get(p.as_tensor()).unwrap(),
                gc.get(p.as_tensor()).unwrap(),
                1e-5,
            );
        }
        // A transposed (non-contiguous) input is made contiguous first.
        let xt = input(&[10, 12], 2.0);
        close(
            &linear(&xt.as_tensor().t().unwrap(), w.as_tensor(), b.as_tensor()).unwrap(),
            &composed(&xt.as_tensor().t().unwrap()),
            1e-5,
        );
    }

    #[test]
    fn simnorm_matches_a_grouped_softmax() {
        let x = input(&[3, 4, 24], 4.0);
        check(
            &x,
            |x| simnorm(x, 8).unwrap(),
            |x| {
                let g = x.reshape((3, 4, 3, 8)).unwrap();
                candle_nn::ops::softmax(&g, D::Minus1)
                    .unwrap()
                    .reshape((3, 4, 24))
                    .unwrap()
            },
            1e-5,
        );
    }

    const BINS: Bins = Bins {
        count: 11,
        vmin: -3.0,
        vmax: 3.0,
    };

    /// Two-hot targets by the composed definition (TD-MPC2's `two_hot`).
    fn composed_two_hot(targets: &[f32]) -> Tensor {
        let mut out = vec![0.0f32; targets.len() * BINS.count];
        for (row, &t) in out.chunks_exact_mut(BINS.count).zip(targets) {
            let s = (t.signum() * (t.abs() + 1.0).ln()).clamp(BINS.vmin, BINS.vmax);
            let pos = (s - BINS.vmin) / BINS.size();
            let low = pos.floor();
            row[low as usize] += 1.0 - (pos - low);
            if (low as usize) + 1 < BINS.count {
                row[low as usize + 1] += pos - low;
            }
        }
        Tensor::from_vec(out, (targets.len(), BINS.count), &Device::Cpu).unwrap()
    }

    #[test]
    fn two_hot_cross_entropy_matches_log_softmax_against_two_hot_targets() {
        let x = input(&[6, BINS.count], 2.0);
        // Inside the range, on a bin, and clamped at both ends.
        let t = [0.3f32, -2.0, 5.0, 100.0, -100.0, 0.0];
        let targets = Tensor::from_vec(t.to_vec(), (6, 1), &Device::Cpu).unwrap();
        check(
            &x,
            |x| two_hot_cross_entropy(x, &targets, BINS).unwrap(),
            |x| {
                let log_p = candle_nn::ops::log_softmax(x, D::Minus1).unwrap();
                (composed_two_hot(&t) * log_p)
                    .unwrap()
                    .sum_keepdim(D::Minus1)
                    .unwrap()
                    .neg()
                    .unwrap()
            },
            1e-5,
        );
    }

    #[test]
    fn two_hot_expectation_matches_the_softmax_mean() {
        let x = input(&[2, 3, BINS.count], 2.0);
        let values: Vec<f32> = (0..BINS.count).map(|i| BINS.value(i)).collect();
        let values = Tensor::from_vec(values, BINS.count, &Device::Cpu).unwrap();
        check(
            &x,
            |x| two_hot_expectation(x, BINS).unwrap(),
            |x| {
                candle_nn::ops::softmax(x, D::Minus1)
                    .unwrap()
                    .broadcast_mul(&values)
                    .unwrap()
                    .sum_keepdim(D::Minus1)
                    .unwrap()
            },
            1e-5,
        );
    }

    #[test]
    fn bad_shapes_are_errors() {
        let x = input(&[2, 5], 1.0);
        let t = Tensor::zeros((3, 1), candle_core::DType::F32, &Device::Cpu).unwrap();
        let err = two_hot_cross_entropy(x.as_tensor(), &t, BINS).unwrap_err();
        assert!(err.to_string().contains("10 logits for 3 targets"), "{err}");
        assert!(simnorm(x.as_tensor(), 3).is_err());
        let gamma = Tensor::ones(4, candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(layer_norm(x.as_tensor(), &gamma, &gamma).is_err());
    }
}
