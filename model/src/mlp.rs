//! A multi-layer perceptron with ReLU between layers, built from named [`Var`]s.

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};

use crate::Result;

/// Linear layers `x·Wᵀ + b` with ReLU between them (none after the last).
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<(Var, Var)>,
    names: Vec<String>,
}

impl Mlp {
    /// Widths `sizes[0] → … → sizes[n]`, initialised as PyTorch's `nn.Linear` does
    /// (uniform in ±1/√fan_in for weights and biases) from a generator seeded with `seed`.
    pub fn new(name: &str, sizes: &[usize], seed: u64, device: &Device) -> Result<Self> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut layers = Vec::new();
        let mut names = Vec::new();
        for (i, pair) in sizes.windows(2).enumerate() {
            let (fan_in, fan_out) = (pair[0], pair[1]);
            let bound = 1.0 / (fan_in as f32).sqrt();
            let mut uniform = |n: usize| -> Vec<f32> {
                (0..n).map(|_| rng.random_range(-bound..bound)).collect()
            };
            let w = Tensor::from_vec(uniform(fan_in * fan_out), (fan_out, fan_in), device)?;
            let b = Tensor::from_vec(uniform(fan_out), fan_out, device)?;
            layers.push((Var::from_tensor(&w)?, Var::from_tensor(&b)?));
            names.push(format!("{name}.l{i}.weight"));
            names.push(format!("{name}.l{i}.bias"));
        }
        Ok(Self { layers, names })
    }

    /// Forward pass of a `[batch, in]` input; each layer is one OpenBLAS product fused with its
    /// bias ([`crate::fused::linear`], with its own backward pass).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = crate::fused::linear(&h, w.as_tensor(), b.as_tensor())?;
            if i < last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// The parameters in layout order (layer by layer, weight then bias).
    pub fn vars(&self) -> Vec<&Var> {
        self.layers.iter().flat_map(|(w, b)| [w, b]).collect()
    }

    /// The parameters with their names, in layout order.
    pub fn named_vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.names.iter().map(String::as_str).zip(self.vars())
    }

    /// The network's values as plain slices, for forward passes without autograd.
    pub fn frozen(&self) -> Result<FrozenMlp> {
        let layers = self
            .layers
            .iter()
            .map(|(w, b)| FrozenLinear::of(w, b))
            .collect::<Result<Vec<_>>>()?;
        Ok(FrozenMlp { layers })
    }
}

/// A linear layer's values as plain slices: `x·Wᵀ + b` as one OpenBLAS product into a buffer
/// that starts as the bias, for inference on many rows.
#[derive(Debug, Clone)]
pub struct FrozenLinear {
    /// `[out, in]`.
    weight: Vec<f32>,
    /// `[out]`.
    bias: Vec<f32>,
    fan_in: usize,
}

impl FrozenLinear {
    /// A copy of the layer with weight `[out, in]` and bias `[out]`.
    pub fn of(weight: &Var, bias: &Var) -> Result<Self> {
        let values = |v: &Var| v.as_tensor().flatten_all()?.to_vec1::<f32>();
        Ok(Self {
            weight: values(weight)?,
            bias: values(bias)?,
            fan_in: weight.dims()[1],
        })
    }

    /// `y ← x·Wᵀ + b` for the rows of `x` (`[rows · in]`); `y` is overwritten.
    pub fn apply(&self, x: &[f32], y: &mut Vec<f32>) {
        let rows = x.len() / self.fan_in;
        y.clear();
        for _ in 0..rows {
            y.extend_from_slice(&self.bias);
        }
        crate::blas::sgemm(
            crate::blas::Op::Plain,
            crate::blas::Op::Transposed,
            (rows, self.bias.len(), self.fan_in),
            x,
            &self.weight,
            1.0,
            y,
        );
    }
}

/// A copy of an [`Mlp`]'s values for inference on many rows (the planner's terminal values and
/// actor sequences): each layer is one OpenBLAS product with its bias and ReLU applied in place,
/// where as candle ops every ReLU would allocate and walk a fresh tensor.
#[derive(Debug, Clone)]
pub struct FrozenMlp {
    layers: Vec<FrozenLinear>,
}

impl FrozenMlp {
    /// The outputs `[rows · out]` for `x` (`[rows · in]` row-major).
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut h = x.to_vec();
        let mut y = Vec::new();
        for (i, layer) in self.layers.iter().enumerate() {
            layer.apply(&h, &mut y);
            if i + 1 < self.layers.len() {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            std::mem::swap(&mut h, &mut y);
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_frozen_copy_computes_what_the_network_does() {
        let d = Device::Cpu;
        let net = Mlp::new("n", &[5, 16, 16, 3], 1, &d).unwrap();
        let x = Tensor::randn(0f32, 1.0, (9, 5), &d).unwrap();
        let want = net
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let flat = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let got = net.frozen().unwrap().forward(&flat);
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-5 * w.abs().max(1.0), "{g} vs {w}");
        }
    }
}
