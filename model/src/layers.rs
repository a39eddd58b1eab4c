//! TD-MPC2's building blocks over named [`Var`]s: a linear layer, a LayerNorm with a backward
//! pass (candle's fused `LayerNorm` has none: gradients would silently stop there), Mish, SimNorm,
//! and the `NormedLinear` = Linear → (dropout) → LayerNorm → activation stack. LayerNorm, Mish and
//! SimNorm run as the fused kernels of [`crate::fused`].

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, RngCore, SeedableRng};
use rand_distr::{Distribution, Normal};

use crate::{fused, Result};

/// What follows a [`NormedLinear`]'s LayerNorm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// `x · tanh(softplus(x))` (TD-MPC2's hidden activation).
    Mish,
    /// `max(0, x)` for x ≥ 0, `eˣ − 1` below (TD-MPC's hidden activation).
    Elu,
    /// Softmax over groups of this many values (TD-MPC2's latent normalisation).
    SimNorm(usize),
}

impl Activation {
    /// Applies the activation to `x` (last dimension = features).
    pub fn apply(self, x: &Tensor) -> Result<Tensor> {
        Ok(match self {
            Activation::Mish => fused::mish(x)?,
            Activation::Elu => x.elu(1.0)?,
            Activation::SimNorm(group) => fused::simnorm(x, group)?,
        })
    }
}

/// Whether a forward pass differentiates the parameters (see [`Net::forward_constant`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Params {
    /// Gradients reach the parameters.
    Trained,
    /// The parameters enter as constants.
    Constant,
}

impl Params {
    pub(crate) fn of(self, var: &Var) -> Tensor {
        match self {
            Params::Trained => var.as_tensor().clone(),
            // A detached view shares the storage: no copy.
            Params::Constant => var.as_tensor().detach(),
        }
    }
}

/// `x·Wᵀ + b`.
#[derive(Debug)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: Var,
    /// `[out]`.
    pub bias: Var,
}

impl Linear {
    /// TD-MPC2's initialisation: weights from a normal of std 0.02 truncated at ±2 std (here by
    /// redrawing), biases zero; `zero` makes the weights zero too (its reward and Q heads).
    pub fn new(
        fan_in: usize,
        fan_out: usize,
        zero: bool,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Result<Self> {
        let normal = Normal::new(0.0f32, 0.02).expect("a valid standard deviation");
        let weights: Vec<f32> = (0..fan_in * fan_out)
            .map(|_| {
                if zero {
                    return 0.0;
                }
                loop {
                    let w = normal.sample(rng);
                    if w.abs() <= 0.04 {
                        break w;
                    }
                }
            })
            .collect();
        Ok(Self {
            weight: Var::from_tensor(&Tensor::from_vec(weights, (fan_out, fan_in), device)?)?,
            bias: Var::zeros(fan_out, DType::F32, device)?,
        })
    }

    /// Forward pass over any leading dimensions, folded into one first: one matrix product
    /// instead of a broadcast batch of them (whose backward pass would also have to sum the
    /// weight's gradient back over the broadcast).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, Params::Trained)
    }

    fn forward_with(&self, x: &Tensor, params: Params) -> Result<Tensor> {
        let dims = x.dims();
        let (fan_in, rows) = (dims[dims.len() - 1], x.elem_count() / dims[dims.len() - 1]);
        let y = fused::linear(
            &x.reshape((rows, fan_in))?,
            &params.of(&self.weight),
            &params.of(&self.bias),
        )?;
        let mut out = dims.to_vec();
        *out.last_mut().expect("an input with a feature dimension") = y.dims()[1];
        Ok(y.reshape(out)?)
    }
}

/// LayerNorm over the last dimension with a learned scale and shift, from differentiable ops.
#[derive(Debug)]
pub struct LayerNorm {
    /// Scale, initialised to 1.
    pub gamma: Var,
    /// Shift, initialised to 0.
    pub beta: Var,
}

impl LayerNorm {
    /// Scale 1, shift 0, over `features` values.
    pub fn new(features: usize, device: &Device) -> Result<Self> {
        Ok(Self {
            gamma: Var::ones(features, DType::F32, device)?,
            beta: Var::zeros(features, DType::F32, device)?,
        })
    }

    /// `(x − mean) / sqrt(var + ε) · γ + β` over the last dimension (ε = PyTorch's 1e-5).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, Params::Trained)
    }

    fn forward_with(&self, x: &Tensor, params: Params) -> Result<Tensor> {
        Ok(fused::layer_norm(
            x,
            &params.of(&self.gamma),
            &params.of(&self.beta),
        )?)
    }
}

/// Linear → dropout (training only) → LayerNorm (optional) → activation (optional): TD-MPC2's
/// `NormedLinear` with both, a plain output layer with neither, TD-MPC's hidden layer with the
/// activation only.
#[derive(Debug)]
pub struct Block {
    /// The linear map.
    pub linear: Linear,
    /// The normalisation.
    pub norm: Option<LayerNorm>,
    /// The activation after it.
    pub activation: Option<Activation>,
    /// Dropout probability during training (0: none).
    pub dropout: f32,
}

impl Block {
    /// Forward pass; with `dropout` (training) the block's dropout draws its mask from that
    /// generator, so that a seeded run is reproducible (candle's own dropout is not seedable).
    pub fn forward(&self, x: &Tensor, dropout: Option<&mut rand::rngs::StdRng>) -> Result<Tensor> {
        self.forward_with(x, dropout, Params::Trained)
    }

    fn forward_with(
        &self,
        x: &Tensor,
        dropout: Option<&mut rand::rngs::StdRng>,
        params: Params,
    ) -> Result<Tensor> {
        let mut h = self.linear.forward_with(x, params)?;
        if let (Some(rng), true) = (dropout, self.dropout > 0.0) {
            let keep = 1.0 - self.dropout;
            // The mask's bits come from a fast generator seeded by the caller's, so the run stays
            // reproducible from its seed; a ChaCha draw per element cost ~8 % of an update.
            let mut bits = rand::rngs::SmallRng::seed_from_u64(rng.random());
            let threshold = (f64::from(keep) * f64::from(u32::MAX)) as u32;
            let mask: Vec<f32> = (0..h.elem_count())
                .map(|_| {
                    if bits.next_u32() < threshold {
                        1.0 / keep
                    } else {
                        0.0
                    }
                })
                .collect();
            let mask = Tensor::from_vec(mask, h.dims(), h.device())?;
            h = (h * mask)?;
        }
        if let Some(norm) = &self.norm {
            h = norm.forward_with(&h, params)?;
        }
        match self.activation {
            Some(a) => a.apply(&h),
            None => Ok(h),
        }
    }
}

/// How a [`Net`]'s hidden layers and its output layer are built.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NetStyle {
    /// LayerNorm on hidden layers (TD-MPC2) or not (TD-MPC).
    pub hidden_norm: bool,
    /// Activation of the hidden layers.
    pub hidden: Activation,
    /// `Some(a)`: the output layer is LayerNorm → `a` (SimNorm for TD-MPC2's latents); `None`:
    /// a plain linear output.
    pub output: Option<Activation>,
    /// Zero-initialised output weights (TD-MPC2's reward and Q heads start at 0).
    pub zero_output: bool,
    /// Dropout on the first layer.
    pub dropout: f32,
}

/// A stack of [`Block`]s with named parameters.
#[derive(Debug)]
pub struct Net {
    blocks: Vec<Block>,
    name: String,
}

impl Net {
    /// Widths `sizes[0] → … → sizes[n]` in `style`, initialised from `rng`.
    pub fn new(
        name: &str,
        sizes: &[usize],
        style: NetStyle,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Result<Self> {
        let last = sizes.len() - 2;
        let blocks = sizes
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let output = i == last;
                let norm = if output {
                    style.output.is_some()
                } else {
                    style.hidden_norm
                };
                Ok(Block {
                    linear: Linear::new(w[0], w[1], output && style.zero_output, rng, device)?,
                    norm: norm.then(|| LayerNorm::new(w[1], device)).transpose()?,
                    activation: if output {
                        style.output
                    } else {
                        Some(style.hidden)
                    },
                    dropout: if i == 0 { style.dropout } else { 0.0 },
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            blocks,
            name: name.to_owned(),
        })
    }

    /// Forward pass over any leading dimensions; `dropout` (training) supplies the dropout masks.
    pub fn forward(
        &self,
        x: &Tensor,
        mut dropout: Option<&mut rand::rngs::StdRng>,
    ) -> Result<Tensor> {
        let mut h = x.clone();
        for block in &self.blocks {
            h = block.forward_with(&h, dropout.as_deref_mut(), Params::Trained)?;
        }
        Ok(h)
    }

    /// Forward pass with the parameters as constants: gradients reach the input only (a
    /// policy's loss through the Qs, whose parameter gradients it would discard; TD-MPC2
    /// detaches them the same way). No dropout: it is an evaluation.
    pub fn forward_constant(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for block in &self.blocks {
            h = block.forward_with(&h, None, Params::Constant)?;
        }
        Ok(h)
    }

    /// The parameters with their names (`<net>.<layer>.weight|bias|ln_gamma|ln_beta`), in layout
    /// order.
    pub fn named_vars(&self) -> Vec<(String, &Var)> {
        let mut out = Vec::new();
        for (i, b) in self.blocks.iter().enumerate() {
            out.push((format!("{}.{i}.weight", self.name), &b.linear.weight));
            out.push((format!("{}.{i}.bias", self.name), &b.linear.bias));
            if let Some(n) = &b.norm {
                out.push((format!("{}.{i}.ln_gamma", self.name), &n.gamma));
                out.push((format!("{}.{i}.ln_beta", self.name), &n.beta));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_parameters_give_the_same_values_and_input_gradients_and_no_others() {
        let d = Device::Cpu;
        let style = NetStyle {
            hidden_norm: true,
            hidden: Activation::Mish,
            output: None,
            zero_output: false,
            dropout: 0.0,
        };
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let net = Net::new("q", &[5, 16, 16, 3], style, &mut rng, &d).unwrap();
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (7, 5), &d).unwrap()).unwrap();
        let weights = Tensor::randn(0f32, 1.0, (7, 3), &d).unwrap();
        let run = |y: Tensor| {
            let grads = (&y * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            (y, grads)
        };
        let (y_trained, g_trained) = run(net.forward(x.as_tensor(), None).unwrap());
        let (y_const, g_const) = run(net.forward_constant(x.as_tensor()).unwrap());
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.into_iter().map(f32::to_bits).collect()
        };
        assert_eq!(bits(&y_trained), bits(&y_const));
        let input_grad = |g: &candle_core::backprop::GradStore| bits(g.get(x.as_tensor()).unwrap());
        assert_eq!(input_grad(&g_trained), input_grad(&g_const));
        for (name, var) in net.named_vars() {
            assert!(g_trained.get(var.as_tensor()).is_some(), "{name} trained");
            assert!(g_const.get(var.as_tensor()).is_none(), "{name} constant");
        }
    }
}
