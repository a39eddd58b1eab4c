//! Batch Renormalization (Ioffe, 2017) and the critic CrossQ builds from it (Bhatt et al.,
//! ICLR 2024): a normalisation before every linear layer, the input's included.
//!
//! In training mode a layer normalises by the batch's own mean and standard deviation and moves
//! its running statistics toward them; in inference mode it normalises by the running ones.
//! After `warmup` training steps the batch statistics are corrected toward the running ones by
//! r = clip(σ_B / σ, 1/r_max, r_max) and d = clip((μ_B − μ) / σ, −d_max, d_max) (both without
//! gradient), which is what makes it *re*normalisation; before, r = 1 and d = 0 (plain batch
//! normalisation). Constants as CrossQ's implementations: r_max 3, d_max 5, ε 0.001.

use candle_core::{Device, Tensor, Var};

use crate::layers::Params;
use crate::mlp::Mlp;
use crate::Result;

/// Upper bound of the renormalisation's scale correction r.
const R_MAX: f64 = 3.0;
/// Bound of the renormalisation's shift correction d.
const D_MAX: f64 = 5.0;

/// The settings shared by every layer of a network.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenormSettings {
    /// Rate at which the running statistics follow the batch's (CrossQ: 0.01).
    pub momentum: f64,
    /// Added to the variance before its square root (CrossQ: 0.001).
    pub eps: f64,
    /// Training steps of plain batch normalisation before the corrections start (CrossQ: 100k).
    pub warmup: u64,
}

impl RenormSettings {
    /// The `[sac]` section's `renorm_*` fields.
    pub fn from_config(sac: &cash_proto::config::SacConfig) -> Self {
        Self {
            momentum: sac.renorm_momentum,
            eps: sac.renorm_eps,
            warmup: sac.renorm_warmup,
        }
    }
}

/// One Batch Renormalization layer over `[batch, features]` inputs.
#[derive(Debug)]
pub struct BatchRenorm {
    scale: Var,
    shift: Var,
    /// Running statistics: state, not parameters (no optimiser steps them), kept as [`Var`]s so
    /// that checkpoints store them by name beside the parameters.
    running_mean: Var,
    running_var: Var,
    settings: RenormSettings,
}

impl BatchRenorm {
    /// Scale 1, shift 0, running mean 0 and variance 1.
    pub fn new(features: usize, settings: RenormSettings, device: &Device) -> Result<Self> {
        let ones = || Tensor::ones(features, candle_core::DType::F32, device);
        let zeros = || Tensor::zeros(features, candle_core::DType::F32, device);
        Ok(Self {
            scale: Var::from_tensor(&ones()?)?,
            shift: Var::from_tensor(&zeros()?)?,
            running_mean: Var::from_tensor(&zeros()?)?,
            running_var: Var::from_tensor(&ones()?)?,
            settings,
        })
    }

    /// Training mode: normalises `x` by its batch statistics (renormalised once `step`, the
    /// number of training steps before this one, reaches the warm-up) and moves the running
    /// statistics toward them.
    pub fn forward_train(&self, x: &Tensor, step: u64) -> Result<Tensor> {
        let n = x.dims()[0];
        let (mean, var) = crate::fused::column_moments(x)?;
        let device = x.device();
        let (mut scale, mut shift) = (
            self.scale.as_tensor().clone(),
            self.shift.as_tensor().clone(),
        );
        if step >= self.settings.warmup {
            // x̂·r + d, then γ and β: the same as x̂ under the scale γ·r and the shift β + γ·d
            // (r and d carry no gradient).
            let running_mean = self.running_mean.as_tensor().to_vec1::<f32>()?;
            let running_var = self.running_var.as_tensor().to_vec1::<f32>()?;
            let eps = self.settings.eps as f32;
            let (mut r, mut d) = (
                Vec::with_capacity(mean.len()),
                Vec::with_capacity(mean.len()),
            );
            for i in 0..mean.len() {
                let running_std = (running_var[i] + eps).sqrt();
                let std = (var[i] + eps).sqrt();
                r.push((std / running_std).clamp(1.0 / R_MAX as f32, R_MAX as f32));
                d.push(
                    ((mean[i] - running_mean[i]) / running_std).clamp(-D_MAX as f32, D_MAX as f32),
                );
            }
            let (r, d) = (Tensor::new(r, device)?, Tensor::new(d, device)?);
            shift = (shift + (&scale * d)?)?;
            scale = (scale * r)?;
        }
        let y = crate::fused::batch_norm(x, &scale, &shift, self.settings.eps)?;
        // The running variance is the unbiased one, as PyTorch's and CrossQ's layers keep it.
        let unbias = n as f32 / (n.max(2) - 1) as f32;
        let unbiased: Vec<f32> = var.iter().map(|v| v * unbias).collect();
        let m = self.settings.momentum;
        let follow = |running: &Var, batch: Vec<f32>| -> Result<()> {
            let batch = Tensor::new(batch, device)?;
            running.set(&((running.as_tensor() * (1.0 - m))? + (batch * m)?)?)?;
            Ok(())
        };
        follow(&self.running_mean, mean)?;
        follow(&self.running_var, unbiased)?;
        Ok(y)
    }

    /// Inference mode: normalises by the running statistics, as the per-feature map of
    /// [`BatchRenorm::inference_affine`] (the one the folded MLP holds too).
    pub fn forward_eval(&self, x: &Tensor) -> Result<Tensor> {
        self.eval_with(x, Params::Trained)
    }

    /// [`BatchRenorm::forward_eval`] with the map's parameters and statistics entering as
    /// `params` says.
    fn eval_with(&self, x: &Tensor, params: Params) -> Result<Tensor> {
        let (a, c) = self.inference_affine()?;
        let (a, c) = match params {
            Params::Trained => (a, c),
            Params::Constant => (a.detach(), c.detach()),
        };
        Ok(x.broadcast_mul(&a.unsqueeze(0)?)?
            .broadcast_add(&c.unsqueeze(0)?)?)
    }

    /// The inference-mode layer as a per-feature affine map `x·a + c`: `(a, c)`, with
    /// a = γ / sqrt(σ² + ε) and c = β − μ·a from the running statistics.
    pub fn inference_affine(&self) -> Result<(Tensor, Tensor)> {
        let running_std = self
            .running_var
            .as_tensor()
            .affine(1.0, self.settings.eps)?
            .sqrt()?;
        let a = self.scale.as_tensor().div(&running_std)?;
        let c = (self.shift.as_tensor() - (self.running_mean.as_tensor() * &a)?)?;
        Ok((a, c))
    }
}

/// An MLP with a [`BatchRenorm`] before each linear layer and ReLU between them: CrossQ's
/// critic. Its linear layers are named as [`Mlp`]'s, and [`RenormMlp::fold_into`] writes the
/// inference-mode network into a plain [`Mlp`] of the same widths (each normalisation folded
/// into the linear layer after it), for readers that evaluate it without batch statistics.
#[derive(Debug)]
pub struct RenormMlp {
    norms: Vec<BatchRenorm>,
    linear: Mlp,
    norm_names: Vec<String>,
}

impl RenormMlp {
    /// Widths `sizes[0] → … → sizes[n]`; the linear layers as [`Mlp::new`] initialises them.
    pub fn new(
        name: &str,
        sizes: &[usize],
        settings: RenormSettings,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let linear = Mlp::new(name, sizes, seed, device)?;
        let mut norms = Vec::new();
        let mut norm_names = Vec::new();
        for (i, &features) in sizes[..sizes.len() - 1].iter().enumerate() {
            norms.push(BatchRenorm::new(features, settings, device)?);
            for part in ["scale", "shift", "running_mean", "running_var"] {
                norm_names.push(format!("{name}.bn{i}.{part}"));
            }
        }
        Ok(Self {
            norms,
            linear,
            norm_names,
        })
    }

    /// Training-mode forward pass (see [`BatchRenorm::forward_train`]).
    pub fn forward_train(&self, x: &Tensor, step: u64) -> Result<Tensor> {
        self.forward_with(x, Params::Trained, |norm, h| norm.forward_train(h, step))
    }

    /// Inference-mode forward pass.
    pub fn forward_eval(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, Params::Trained, BatchRenorm::forward_eval)
    }

    /// Inference-mode forward pass with every parameter and statistic as a constant: the
    /// gradient reaches `x` only (a policy's loss, which would discard the critic's own).
    pub fn forward_eval_constant(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, Params::Constant, |norm, h| {
            norm.eval_with(h, Params::Constant)
        })
    }

    /// The layers in turn, each linear layer's parameters entering as `params` says.
    fn forward_with(
        &self,
        x: &Tensor,
        params: Params,
        norm: impl Fn(&BatchRenorm, &Tensor) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let layers = self.linear.vars();
        let last = self.norms.len() - 1;
        let mut h = x.clone();
        for (i, (bn, wb)) in self.norms.iter().zip(layers.chunks_exact(2)).enumerate() {
            h = norm(bn, &h)?;
            h = crate::fused::linear(&h, &params.of(wb[0]), &params.of(wb[1]))?;
            if i < last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// The trainable parameters: linear layers, then each normalisation's scale and shift.
    pub fn vars(&self) -> Vec<Var> {
        let mut out: Vec<Var> = self.linear.vars().into_iter().cloned().collect();
        for bn in &self.norms {
            out.push(bn.scale.clone());
            out.push(bn.shift.clone());
        }
        out
    }

    /// Every tensor with its name (parameters and running statistics), for checkpoints.
    pub fn named_vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        let norms = self
            .norms
            .iter()
            .flat_map(|bn| [&bn.scale, &bn.shift, &bn.running_mean, &bn.running_var]);
        self.linear
            .named_vars()
            .chain(self.norm_names.iter().map(String::as_str).zip(norms))
    }

    /// Sets `mlp` (the same widths) to this network in inference mode: a normalisation
    /// `x·a + c` before the layer `W·x + b` is the layer `(W·diag a)·x + (W·c + b)`.
    pub fn fold_into(&self, mlp: &Mlp) -> Result<()> {
        let ours = self.linear.vars();
        let theirs = mlp.vars();
        for ((bn, wb), out) in self
            .norms
            .iter()
            .zip(ours.chunks_exact(2))
            .zip(theirs.chunks_exact(2))
        {
            let (a, c) = bn.inference_affine()?;
            let (w, b) = (wb[0].as_tensor(), wb[1].as_tensor());
            out[0].set(&w.broadcast_mul(&a.unsqueeze(0)?)?)?;
            let wc = w.matmul(&c.unsqueeze(1)?)?.squeeze(1)?;
            out[1].set(&(b + wc)?)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(warmup: u64) -> RenormSettings {
        RenormSettings {
            momentum: 0.01,
            eps: 1e-3,
            warmup,
        }
    }

    fn rows(t: &Tensor) -> Vec<Vec<f32>> {
        t.to_vec2::<f32>().unwrap()
    }

    #[test]
    fn training_mode_normalises_by_the_batch_and_moves_the_running_statistics() {
        let d = Device::Cpu;
        let bn = BatchRenorm::new(2, settings(10), &d).unwrap();
        let x = Tensor::new(&[[1f32, 10.0], [3.0, 10.0], [5.0, 16.0]], &d).unwrap();
        let y = rows(&bn.forward_train(&x, 0).unwrap());
        // Column 0: mean 3, biased variance 8/3.
        let s = (8.0f32 / 3.0 + 1e-3).sqrt();
        for (row, want) in y.iter().zip([-2.0 / s, 0.0, 2.0 / s]) {
            assert!((row[0] - want).abs() < 1e-5, "{row:?}");
        }
        let mean = bn.running_mean.as_tensor().to_vec1::<f32>().unwrap();
        let var = bn.running_var.as_tensor().to_vec1::<f32>().unwrap();
        assert!((mean[0] - 0.03).abs() < 1e-6 && (mean[1] - 0.12).abs() < 1e-6);
        // Unbiased variance 4 and 12: 0.99·1 + 0.01·v.
        assert!((var[0] - 1.03).abs() < 1e-5 && (var[1] - 1.11).abs() < 1e-5);
    }

    #[test]
    fn after_the_warmup_the_batch_is_corrected_toward_the_running_statistics() {
        let d = Device::Cpu;
        let x = Tensor::new(&[[1f32], [3.0], [5.0]], &d).unwrap();
        let plain = BatchRenorm::new(1, settings(5), &d).unwrap();
        let renorm = BatchRenorm::new(1, settings(5), &d).unwrap();
        let before = rows(&plain.forward_train(&x, 4).unwrap());
        let after = rows(&renorm.forward_train(&x, 5).unwrap());
        // Running mean 0 and variance 1: r = clip(σ_B, 1/3, 3), d = clip(μ_B, −5, 5) = 3.
        let s = (8.0f32 / 3.0 + 1e-3).sqrt();
        let r = s / (1.0f32 + 1e-3).sqrt();
        let d0 = 3.0 / (1.0f32 + 1e-3).sqrt();
        for ((b, a), z) in before.iter().zip(&after).zip([-2.0 / s, 0.0, 2.0 / s]) {
            assert!((b[0] - z).abs() < 1e-5);
            assert!(
                (a[0] - (z * r + d0)).abs() < 1e-4,
                "{a:?} vs {}",
                z * r + d0
            );
        }
    }

    #[test]
    fn folding_gives_the_inference_mode_network_as_a_plain_mlp() {
        let d = Device::Cpu;
        let net = RenormMlp::new("q", &[3, 8, 8, 1], settings(0), 7, &d).unwrap();
        // Move the running statistics and the scales away from their start.
        for step in 0..20 {
            let x = Tensor::randn(1f32, 2.0, (16, 3), &d).unwrap();
            net.forward_train(&x, step).unwrap();
        }
        for bn in &net.norms {
            bn.scale
                .set(&bn.scale.as_tensor().affine(1.5, 0.1).unwrap())
                .unwrap();
        }
        let plain = Mlp::new("q", &[3, 8, 8, 1], 0, &d).unwrap();
        net.fold_into(&plain).unwrap();
        let x = Tensor::randn(0f32, 1.0, (5, 3), &d).unwrap();
        let want = rows(&net.forward_eval(&x).unwrap());
        let got = rows(&plain.forward(&x).unwrap());
        for (g, w) in got.iter().zip(&want) {
            assert!((g[0] - w[0]).abs() < 1e-4, "{g:?} vs {w:?}");
        }
    }

    #[test]
    fn every_parameter_of_the_renormed_mlp_receives_a_gradient() {
        let d = Device::Cpu;
        let net = RenormMlp::new("q", &[3, 8, 1], settings(0), 3, &d).unwrap();
        let x = Tensor::randn(0f32, 1.0, (12, 3), &d).unwrap();
        let loss = net
            .forward_train(&x, 0)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        for v in net.vars() {
            let g = grads
                .get(v.as_tensor())
                .expect("a gradient for every parameter");
            assert!(crate::scalar(&g.sqr().unwrap().sum_all().unwrap()).unwrap() > 0.0);
        }
        assert_eq!(net.named_vars().count(), 4 + 2 * 4);
    }
}
