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

    /// Forward pass of a `[batch, in]` input.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h
                .matmul(&w.as_tensor().t()?)?
                .broadcast_add(b.as_tensor())?;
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
}
