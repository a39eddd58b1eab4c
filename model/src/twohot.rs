//! TD-MPC2's discrete regression: a scalar is squashed by symlog and spread over the two nearest of
//! `bins` evenly spaced points in [vmin, vmax] ("two-hot"); a prediction is the softmax of the logits
//! over those points, un-squashed by symexp. With `bins = 1` the head is a plain scalar (TD-MPC's
//! MSE formulation).

use candle_core::{Tensor, D};

use crate::Result;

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
    fn bin_size(&self) -> f64 {
        (self.vmax - self.vmin) / (self.bins - 1) as f64
    }

    /// `[..., 1]` scalars → `[..., bins]` two-hot targets (or the scalars themselves when `bins = 1`).
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        if self.bins == 1 {
            return Ok(x.clone());
        }
        let dims = x.dims().to_vec();
        let n = x.elem_count();
        let x = symlog(&x.reshape((n, 1))?)?.clamp(self.vmin, self.vmax)?;
        let position = ((x - self.vmin)? / self.bin_size())?;
        let low = position.floor()?.clamp(0.0, (self.bins - 1) as f64)?;
        let upper_weight = (&position - &low)?;
        let lower_weight = (1.0 - &upper_weight)?;
        let index = Tensor::arange(0u32, self.bins as u32, position.device())?
            .to_dtype(position.dtype())?
            .reshape((1, self.bins))?;
        let at_low = index.broadcast_eq(&low)?.to_dtype(position.dtype())?;
        let at_high = index
            .broadcast_eq(&(&low + 1.0)?)?
            .to_dtype(position.dtype())?;
        let out = (at_low.broadcast_mul(&lower_weight)? + at_high.broadcast_mul(&upper_weight)?)?;
        let mut out_dims = dims[..dims.len() - 1].to_vec();
        out_dims.push(self.bins);
        Ok(out.reshape(out_dims)?)
    }

    /// `[..., bins]` logits → `[..., 1]` scalar predictions.
    pub fn decode(&self, logits: &Tensor) -> Result<Tensor> {
        if self.bins == 1 {
            return Ok(logits.clone());
        }
        let p = candle_nn::ops::softmax(logits, D::Minus1)?;
        let values = Tensor::arange(0u32, self.bins as u32, logits.device())?
            .to_dtype(logits.dtype())?
            .affine(self.bin_size(), self.vmin)?;
        let expected = p.broadcast_mul(&values)?.sum_keepdim(D::Minus1)?;
        symexp(&expected)
    }

    /// Per-element loss `[..., 1]` of logits against scalar targets: cross-entropy with the
    /// two-hot target, or the squared error when `bins = 1`.
    pub fn loss(&self, logits: &Tensor, target: &Tensor) -> Result<Tensor> {
        if self.bins == 1 {
            return Ok((logits - target)?.sqr()?);
        }
        let log_p = candle_nn::ops::log_softmax(logits, D::Minus1)?;
        Ok((self.encode(target)? * log_p)?
            .sum_keepdim(D::Minus1)?
            .neg()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn encode_then_decode_of_sharp_logits_returns_the_value() {
        let h = TwoHot {
            bins: 101,
            vmin: -10.0,
            vmax: 10.0,
        };
        let x = Tensor::new(&[[0.0f32], [1.5], [-7.25], [300.0]], &Device::Cpu).unwrap();
        let target = h.encode(&x).unwrap();
        let sums: Vec<f32> = target.sum(1).unwrap().to_vec1().unwrap();
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5), "{sums:?}");
        // Logits that put the two-hot mass exactly (log of the target) decode to the value.
        let decoded: Vec<f32> = h
            .decode(&(target + 1e-12).unwrap().log().unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (d, want) in decoded.iter().zip([0.0f32, 1.5, -7.25, 300.0]) {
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
        let right = h.encode(&target).unwrap().affine(5.0, 0.0).unwrap();
        let wrong = h
            .encode(&Tensor::new(&[[-0.7f32]], &Device::Cpu).unwrap())
            .unwrap()
            .affine(5.0, 0.0)
            .unwrap();
        let l = |logits: &Tensor| -> f32 {
            h.loss(logits, &target)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()[0]
        };
        assert!(l(&right) < l(&wrong));
    }
}
