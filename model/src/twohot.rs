//! TD-MPC2's discrete regression: a scalar is squashed by symlog and spread over the two nearest of
//! `bins` evenly spaced points in [vmin, vmax] ("two-hot"); a prediction is the softmax of the logits
//! over those points, un-squashed by symexp. With `bins = 1` the head is a plain scalar (TD-MPC's
//! MSE formulation).

use candle_core::Tensor;

use crate::{fused, Result};

/// Bins of a two-hot regression head.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwoHot {
    /// Number of bins (1: scalar regression).
    pub bins: usize,
    /// Lowest bin, in symlog space.
    pub vmin: f64,
    /// Highest bin, in symlog space.
    pub vmax: f64,
}

/// `sign(x)·ln(1 + |x|)`.
pub fn symlog(x: &Tensor) -> Result<Tensor> {
    Ok((x.sign()? * (x.abs()? + 1.0)?.log()?)?)
}

/// `sign(x)·(e^|x| − 1)`, the inverse of [`symlog`].
pub fn symexp(x: &Tensor) -> Result<Tensor> {
    Ok((x.sign()? * (x.abs()?.exp()? - 1.0)?)?)
}

impl TwoHot {
    /// The bins as the fused kernels take them (`bins ≥ 2`).
    fn fused_bins(&self) -> fused::Bins {
        fused::Bins {
            count: self.bins,
            vmin: self.vmin as f32,
            vmax: self.vmax as f32,
        }
    }

    /// `[..., bins]` logits → `[..., 1]` scalar predictions: symexp of the softmax-weighted bin
    /// value.
    pub fn decode(&self, logits: &Tensor) -> Result<Tensor> {
        if self.bins == 1 {
            return Ok(logits.clone());
        }
        symexp(&fused::two_hot_expectation(logits, self.fused_bins())?)
    }

    /// Per-element loss `[..., 1]` of logits against scalar targets: cross-entropy with the
    /// two-hot encoding of symlog(target), or the squared error when `bins = 1`.
    pub fn loss(&self, logits: &Tensor, target: &Tensor) -> Result<Tensor> {
        if self.bins == 1 {
            return Ok((logits - target)?.sqr()?);
        }
        Ok(fused::two_hot_cross_entropy(
            &logits.contiguous()?,
            &target.contiguous()?,
            self.fused_bins(),
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Logits `ln(two_hot(x) + 1e-12)`, the two-hot encoding written out independently of the
    /// kernels: symlog, clamp, then the two bins around the position.
    fn log_two_hot(h: &TwoHot, xs: &[f32]) -> Tensor {
        let size = (h.vmax - h.vmin) / (h.bins - 1) as f64;
        let mut out = vec![0.0f64; xs.len() * h.bins];
        for (row, &x) in out.chunks_exact_mut(h.bins).zip(xs) {
            let x = f64::from(x);
            let s = (x.signum() * (1.0 + x.abs()).ln()).clamp(h.vmin, h.vmax);
            let pos = (s - h.vmin) / size;
            let low = pos.floor() as usize;
            row[low] = 1.0 - (pos - low as f64);
            if low + 1 < h.bins {
                row[low + 1] = pos - low as f64;
            }
        }
        let logits: Vec<f32> = out.iter().map(|p| (p + 1e-12).ln() as f32).collect();
        Tensor::from_vec(logits, (xs.len(), h.bins), &Device::Cpu).unwrap()
    }

    #[test]
    fn logits_of_a_two_hot_encoding_decode_to_the_value() {
        let h = TwoHot {
            bins: 101,
            vmin: -10.0,
            vmax: 10.0,
        };
        let xs = [0.0f32, 1.5, -7.25, 300.0];
        let decoded: Vec<f32> = h
            .decode(&log_two_hot(&h, &xs))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (d, want) in decoded.iter().zip(xs) {
            assert!(
                (d - want).abs() < 1e-3 * want.abs().max(1.0),
                "{d} vs {want}"
            );
        }
    }

    #[test]
    fn the_loss_is_smallest_at_the_target() {
        let h = TwoHot {
            bins: 11,
            vmin: -2.0,
            vmax: 2.0,
        };
        let target = Tensor::new(&[[0.7f32]], &Device::Cpu).unwrap();
        let l = |at: f32| -> f32 {
            h.loss(&log_two_hot(&h, &[at]), &target)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()[0]
        };
        assert!(
            l(0.7) < l(0.5) && l(0.5) < l(-0.7),
            "{} {} {}",
            l(0.7),
            l(0.5),
            l(-0.7)
        );
    }
}
