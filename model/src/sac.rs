//! The networks of Soft Actor-Critic: a tanh-Gaussian policy and twin Q functions with target
//! copies, over actions normalised to [-1, 1] (the actor rescales to the environment's bounds).

use candle_core::{Device, Tensor, Var};

use crate::batch_renorm::{RenormMlp, RenormSettings};
use crate::flat::FlatLayout;
use crate::mlp::{FrozenMlp, Mlp};
use crate::tanh_gaussian;
use crate::Result;

/// Shapes of the SAC networks.
#[derive(Debug, Clone, PartialEq)]
pub struct SacShape {
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub act_dim: usize,
    /// Hidden widths of the policy.
    pub hidden: Vec<usize>,
    /// Hidden widths of each Q network.
    pub critic_hidden: Vec<usize>,
    /// Lower bound of the policy's log standard deviation.
    pub log_std_min: f64,
    /// Upper bound of the policy's log standard deviation.
    pub log_std_max: f64,
}

impl SacShape {
    /// The shape a run config's `[sac]` section gives for an environment's dimensions.
    pub fn from_config(
        obs_dim: usize,
        act_dim: usize,
        config: &cash_proto::config::SacConfig,
    ) -> Self {
        Self {
            obs_dim,
            act_dim,
            hidden: config.hidden.clone(),
            critic_hidden: config.critic_widths().to_vec(),
            log_std_min: config.log_std_min,
            log_std_max: config.log_std_max,
        }
    }
}

fn widths(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
    let mut w = vec![input];
    w.extend_from_slice(hidden);
    w.push(output);
    w
}

/// One Q network `Q(s, a)` of `shape` named `name` (`q1`, `q2`, their targets): the input is
/// the observation and the action side by side.
pub fn q_network(name: &str, shape: &SacShape, seed: u64, device: &Device) -> Result<Mlp> {
    Mlp::new(name, &q_widths(shape), seed, device)
}

fn q_widths(shape: &SacShape) -> Vec<usize> {
    widths(shape.obs_dim + shape.act_dim, &shape.critic_hidden, 1)
}

/// The tanh-Gaussian policy π(a|s): an MLP giving the mean and a bounded log standard deviation
/// of a Gaussian whose samples are squashed by tanh.
#[derive(Debug)]
pub struct Policy {
    net: Mlp,
    act_dim: usize,
    log_std_min: f64,
    log_std_max: f64,
}

impl Policy {
    /// A freshly initialised policy.
    pub fn new(shape: &SacShape, seed: u64, device: &Device) -> Result<Self> {
        Ok(Self {
            net: Mlp::new(
                "policy",
                &widths(shape.obs_dim, &shape.hidden, 2 * shape.act_dim),
                seed,
                device,
            )?,
            act_dim: shape.act_dim,
            log_std_min: shape.log_std_min,
            log_std_max: shape.log_std_max,
        })
    }

    /// Mean and log standard deviation for a `[batch, obs]` input.
    fn mean_log_std(&self, obs: &Tensor) -> Result<(Tensor, Tensor)> {
        let out = self.net.forward(obs)?;
        let mean = out.narrow(1, 0, self.act_dim)?;
        let raw = out.narrow(1, self.act_dim, self.act_dim)?.tanh()?;
        // Squash into [min, max] smoothly (as CleanRL and SpinningUp do) rather than clamping,
        // so the bound never blocks the gradient.
        let half = 0.5 * (self.log_std_max - self.log_std_min);
        let log_std = raw.affine(half, self.log_std_min + half)?;
        Ok((mean, log_std))
    }

    /// Reparameterised sample `tanh(μ + σ·ε)` and its log-probability (`[batch, 1]`), given
    /// standard-normal noise `eps` of shape `[batch, act]`.
    pub fn sample(&self, obs: &Tensor, eps: &Tensor) -> Result<(Tensor, Tensor)> {
        let (mean, log_std) = self.mean_log_std(obs)?;
        tanh_gaussian::sample(&mean, &log_std, eps)
    }

    /// The deterministic action `tanh(μ)`.
    pub fn mean_action(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(self.mean_log_std(obs)?.0.tanh()?)
    }

    /// Parameters in layout order.
    pub fn vars(&self) -> Vec<&Var> {
        self.net.vars()
    }

    /// The policy's values as plain slices, for its mean action on many rows without autograd.
    pub fn frozen(&self) -> Result<FrozenPolicy> {
        Ok(FrozenPolicy {
            net: self.net.frozen()?,
            act_dim: self.act_dim,
        })
    }

    /// The flat layout of the policy (what the learner publishes).
    pub fn layout(&self) -> FlatLayout {
        FlatLayout::of(self.net.named_vars())
    }

    /// Named parameters, for checkpoints.
    pub fn named_vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.net.named_vars()
    }
}

/// A copy of a [`Policy`]'s values for inference (see [`FrozenMlp`]).
#[derive(Debug, Clone)]
pub struct FrozenPolicy {
    net: FrozenMlp,
    act_dim: usize,
}

impl FrozenPolicy {
    /// Action length.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// The deterministic action `tanh(μ)` `[rows · act]` for the rows of `obs` `[rows · obs]`.
    pub fn mean_action(&self, obs: &[f32]) -> Vec<f32> {
        let out = self.net.forward(obs);
        out.chunks_exact(2 * self.act_dim)
            .flat_map(|row| row[..self.act_dim].iter().map(|m| m.tanh()))
            .collect()
    }
}

/// Twin Q functions Q₁, Q₂ with their Polyak-averaged targets.
#[derive(Debug)]
pub struct TwinQ {
    /// The online networks.
    pub online: [Mlp; 2],
    /// The target networks.
    pub target: [Mlp; 2],
}

impl TwinQ {
    /// Freshly initialised networks; the targets start as copies.
    pub fn new(shape: &SacShape, seed: u64, device: &Device) -> Result<Self> {
        let q1 = q_network("q1", shape, seed.wrapping_add(1), device)?;
        let q2 = q_network("q2", shape, seed.wrapping_add(2), device)?;
        let t1 = q_network("q1_target", shape, seed.wrapping_add(1), device)?;
        let t2 = q_network("q2_target", shape, seed.wrapping_add(2), device)?;
        Ok(Self {
            online: [q1, q2],
            target: [t1, t2],
        })
    }

    /// `Q(s, a)` of one network for `[batch, obs]` and `[batch, act]`.
    pub fn value(q: &Mlp, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        q.forward(&Self::input(obs, action)?)
    }

    /// The critics' input: observation and action side by side.
    pub fn input(obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        Ok(Tensor::cat(&[obs, action], 1)?)
    }

    /// Both online values `[batch, 1]`.
    pub fn online(&self, obs: &Tensor, action: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = Self::input(obs, action)?;
        Ok((self.online[0].forward(&x)?, self.online[1].forward(&x)?))
    }

    /// The smaller target value `[batch, 1]`.
    pub fn target_min(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        let x = Self::input(obs, action)?;
        Ok(self.target[0]
            .forward(&x)?
            .minimum(&self.target[1].forward(&x)?)?)
    }

    /// Online parameters of both networks.
    pub fn vars(&self) -> Vec<Var> {
        self.online.iter().flat_map(|m| m.vars()).cloned().collect()
    }

    /// `target ← (1 − τ)·target + τ·online`.
    pub fn polyak(&self, tau: f64) -> Result<()> {
        for (online, target) in self.online.iter().zip(&self.target) {
            for (o, t) in online.vars().into_iter().zip(target.vars()) {
                t.set(&((t.as_tensor() * (1.0 - tau))? + (o.as_tensor() * tau)?)?)?;
            }
        }
        Ok(())
    }

    /// Named parameters (online and target), for checkpoints.
    pub fn named_vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.online
            .iter()
            .chain(&self.target)
            .flat_map(Mlp::named_vars)
    }
}

/// CrossQ's twin critics: Batch-Renormalized MLPs and no target copies. A target is the
/// critics' own value of (s′, a′), taken in the same training-mode pass as (s, a) so that both
/// halves share the batch statistics (CrossQ's point: s′ with the policy's a′ is another
/// distribution than the replay's (s, a), and normalising them apart breaks the bootstrap).
#[derive(Debug)]
pub struct RenormTwinQ {
    /// The two critics.
    pub nets: [RenormMlp; 2],
    /// Q₁ in inference mode as a plain MLP named as [`q_network`]'s (see [`RenormTwinQ::q1`]).
    q1_folded: Mlp,
}

impl RenormTwinQ {
    /// Fresh critics (the linear layers initialised as [`TwinQ`]'s).
    pub fn new(
        shape: &SacShape,
        settings: RenormSettings,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let w = q_widths(shape);
        let q1 = RenormMlp::new("q1", &w, settings, seed.wrapping_add(1), device)?;
        let q2 = RenormMlp::new("q2", &w, settings, seed.wrapping_add(2), device)?;
        let q1_folded = q_network("q1", shape, 0, device)?;
        Ok(Self {
            nets: [q1, q2],
            q1_folded,
        })
    }

    /// One training-mode pass of each critic over `(s, a)` stacked on `(s′, a′)`: the online
    /// values `[batch, 1]` of both, and the smaller of their values of `(s′, a′)`, detached.
    pub fn joint(
        &self,
        current: (&Tensor, &Tensor),
        next: (&Tensor, &Tensor),
        step: u64,
    ) -> Result<((Tensor, Tensor), Tensor)> {
        let n = current.0.dims()[0];
        let x = Tensor::cat(
            &[
                &TwinQ::input(current.0, current.1)?,
                &TwinQ::input(next.0, &next.1.detach())?,
            ],
            0,
        )?;
        let q1 = self.nets[0].forward_train(&x, step)?;
        let q2 = self.nets[1].forward_train(&x, step)?;
        let next_min = q1.narrow(0, n, n)?.minimum(&q2.narrow(0, n, n)?)?.detach();
        Ok(((q1.narrow(0, 0, n)?, q2.narrow(0, 0, n)?), next_min))
    }

    /// Both values `[batch, 1]` in inference mode (the policy's loss reads them so).
    pub fn eval(&self, obs: &Tensor, action: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = TwinQ::input(obs, action)?;
        Ok((
            self.nets[0].forward_eval(&x)?,
            self.nets[1].forward_eval(&x)?,
        ))
    }

    /// Q₁ in inference mode, folded into a plain MLP (LOOP's planner reads its terminal value
    /// from it as from SAC's Q₁).
    pub fn q1(&self) -> Result<&Mlp> {
        self.nets[0].fold_into(&self.q1_folded)?;
        Ok(&self.q1_folded)
    }

    /// The plain MLP Q₁ is folded into, for its names and shapes.
    pub fn q1_layout(&self) -> &Mlp {
        &self.q1_folded
    }

    /// Trainable parameters of both critics.
    pub fn vars(&self) -> Vec<Var> {
        self.nets.iter().flat_map(RenormMlp::vars).collect()
    }

    /// Every tensor of both critics with its name, running statistics included.
    pub fn named_vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.nets.iter().flat_map(RenormMlp::named_vars)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape() -> SacShape {
        SacShape {
            obs_dim: 3,
            act_dim: 2,
            hidden: vec![16, 16],
            critic_hidden: vec![16, 16],
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }

    #[test]
    fn every_parameter_receives_a_gradient() {
        let d = Device::Cpu;
        let policy = Policy::new(&shape(), 0, &d).unwrap();
        let q = TwinQ::new(&shape(), 0, &d).unwrap();
        let obs = Tensor::randn(0f32, 1.0, (8, 3), &d).unwrap();
        let eps = Tensor::randn(0f32, 1.0, (8, 2), &d).unwrap();
        let (a, logp) = policy.sample(&obs, &eps).unwrap();
        let (q1, q2) = q.online(&obs, &a).unwrap();
        let loss = (q1 + q2 + logp).unwrap().mean_all().unwrap();
        let grads = loss.backward().unwrap();
        for v in policy.vars().into_iter().chain(&q.vars()) {
            let g = grads
                .get(v.as_tensor())
                .expect("gradient reaches every parameter");
            assert!(
                g.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 0.0
            );
        }
    }

    #[test]
    fn the_frozen_policy_acts_as_the_policy_does() {
        let d = Device::Cpu;
        let policy = Policy::new(&shape(), 5, &d).unwrap();
        let obs = Tensor::randn(0f32, 1.0, (6, 3), &d).unwrap();
        let want = policy.mean_action(&obs).unwrap().flatten_all().unwrap();
        let want = want.to_vec1::<f32>().unwrap();
        let flat = obs.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let got = policy.frozen().unwrap().mean_action(&flat);
        assert_eq!(got.len(), 12);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-5, "{g} vs {w}");
        }
    }

    #[test]
    fn log_prob_matches_the_closed_form_for_one_dimension() {
        let d = Device::Cpu;
        let s = SacShape {
            act_dim: 1,
            ..shape()
        };
        let policy = Policy::new(&s, 3, &d).unwrap();
        let obs = Tensor::new(&[[0.1f32, -0.2, 0.3]], &d).unwrap();
        let eps = Tensor::new(&[[0.7f32]], &d).unwrap();
        let (a, logp) = policy.sample(&obs, &eps).unwrap();
        let (mean, log_std) = policy.mean_log_std(&obs).unwrap();
        let (m, ls) = (
            mean.to_vec2::<f32>().unwrap()[0][0] as f64,
            log_std.to_vec2::<f32>().unwrap()[0][0] as f64,
        );
        let u = m + ls.exp() * 0.7;
        let expected =
            -0.5 * 0.49 - ls - tanh_gaussian::HALF_LN_2PI - (1.0 - u.tanh().powi(2) + 1e-6).ln();
        assert!((a.to_vec2::<f32>().unwrap()[0][0] as f64 - u.tanh()).abs() < 1e-6);
        assert!((logp.to_vec2::<f32>().unwrap()[0][0] as f64 - expected).abs() < 1e-4);
    }
}
