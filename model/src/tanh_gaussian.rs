//! The tanh-squashed Gaussian that SAC's and TD-MPC's policies sample actions from: one
//! reparameterised draw and its log-density, for both.

use candle_core::{Tensor, D};

use crate::Result;

/// ln √(2π), the Gaussian's normalising term per dimension.
pub const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// A draw `a = tanh(μ + σ·ε)` and `log π(a)` summed over the last dimension (`[..., 1]`), for
/// a mean and log standard deviation of one shape and standard-normal noise `ε` of that shape.
///
/// `log π(a) = Σ [−ε²/2 − log σ − ln √(2π) − ln(1 − a² + 10⁻⁶)]`: the Gaussian's density at
/// `μ + σ·ε` and the change of variables through tanh (SAC, appendix C). The 10⁻⁶ keeps the
/// logarithm finite where tanh rounds to ±1, added after `1 − a²` as TD-MPC2 does: `(1 + 10⁻⁶)
/// − a²` would round it to 9.5·10⁻⁷ in f32 (0.05 nats per saturated dimension; tested). TD-MPC2
/// also clamps `1 − a²` at 0; with `a` a tanh, `a² ≤ 1` in floating point already, so that
/// guard changes nothing.
pub fn sample(mean: &Tensor, log_std: &Tensor, noise: &Tensor) -> Result<(Tensor, Tensor)> {
    let action = (mean + (noise * log_std.exp()?)?)?.tanh()?;
    let gaussian = ((noise.sqr()? * -0.5)? - log_std)?.affine(1.0, -HALF_LN_2PI)?;
    let squash = (action.sqr()?.affine(-1.0, 1.0)? + 1e-6)?.log()?;
    let log_prob = (gaussian - squash)?.sum_keepdim(D::Minus1)?;
    Ok((action, log_prob))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn the_log_density_is_the_closed_form_over_the_last_dimension_and_finite_at_the_bounds() {
        // [2, 1, 2]: TD-MPC's [horizon, batch, act]; the second row saturates tanh.
        let (mean, log_std, noise) = (
            [0.3f32, -0.2, 20.0, -30.0],
            [-1.0f32, 0.5, 0.0, -2.0],
            [0.7f32, -1.1, 0.4, 2.0],
        );
        let t = |v: [f32; 4]| Tensor::from_vec(v.to_vec(), (2, 1, 2), &Device::Cpu).unwrap();
        let (action, log_prob) = sample(&t(mean), &t(log_std), &t(noise)).unwrap();
        assert_eq!(log_prob.dims(), [2, 1, 1]);
        let action = action.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let log_prob = log_prob.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (row, &got) in log_prob.iter().enumerate() {
            let mut expected = 0.0f64;
            for j in 2 * row..2 * row + 2 {
                let (m, ls, e) = (
                    f64::from(mean[j]),
                    f64::from(log_std[j]),
                    f64::from(noise[j]),
                );
                let a = (m + ls.exp() * e).tanh();
                assert!((f64::from(action[j]) - a).abs() < 1e-6);
                expected += -0.5 * e * e - ls - HALF_LN_2PI - (1.0 - a * a + 1e-6).ln();
            }
            assert!(got.is_finite());
            assert!(
                (f64::from(got) - expected).abs() < 1e-3 * expected.abs().max(1.0),
                "row {row}: {got} vs {expected}"
            );
        }
    }
}
