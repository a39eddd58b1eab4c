//! TD-MPC's task-oriented latent world model: encoder h(s) → z, latent dynamics d(z, a) → z',
//! reward R(z, a), an ensemble of Q(z, a) with moving-average target copies, and a tanh-Gaussian
//! policy π(z). Two formulations (`tdmpc.formulation`):
//! - **TD-MPC2** (default): LayerNorm + Mish hidden layers, SimNorm latents, reward and Q as
//!   two-hot symlog regressions over `bins`, dropout on the Qs' first layer, zero-initialised heads;
//! - **TD-MPC**: ELU hidden layers without normalisation, unnormalised latents, scalar reward and Q
//!   heads trained by squared error (`bins = 1`).
//!
//! In episodic mode (`tdmpc.episodic`, TD-MPC2's `episodic`) a termination head T(z') gives the
//! logit that the episode ends at latent z'; as in TD-MPC2 it is an MLP on the latent alone (two
//! hidden layers of `mlp_dim`), not zero-initialised.

use candle_core::{Device, Tensor, Var, D};
use rand::SeedableRng;

use cash_proto::config::{TdmpcConfig, TdmpcFormulation};

use crate::flat::FlatLayout;
use crate::layers::{Activation, Net, NetStyle};
use crate::tanh_gaussian;
use crate::twohot::TwoHot;
use crate::Result;

/// Shapes of the world model: an environment's dimensions and the run's `[tdmpc]` section.
#[derive(Debug, Clone, PartialEq)]
pub struct TdmpcShape {
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub act_dim: usize,
    /// Widths, formulation, bins, log-std bounds (the training fields are not read here).
    pub config: TdmpcConfig,
}

/// What π(z) gives.
#[derive(Debug)]
pub struct PolicyOutput {
    /// tanh of the Gaussian's mean (the deterministic action).
    pub mean: Tensor,
    /// tanh of a sample.
    pub action: Tensor,
    /// log π(action | z), with the tanh correction, `[..., 1]`.
    pub log_prob: Tensor,
}

/// The world model.
#[derive(Debug)]
pub struct WorldModel {
    /// Its shapes.
    pub shape: TdmpcShape,
    encoder: Net,
    dynamics: Net,
    reward: Net,
    policy: Net,
    qs: Vec<Net>,
    target_qs: Vec<Net>,
    termination: Option<Net>,
}

impl WorldModel {
    /// A freshly initialised model; the target Qs start equal to the Qs.
    pub fn new(shape: &TdmpcShape, seed: u64, device: &Device) -> Result<Self> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let (obs_dim, act_dim, s) = (shape.obs_dim, shape.act_dim, &shape.config);
        let v2 = s.formulation == TdmpcFormulation::TdMpc2;
        let hidden = NetStyle {
            hidden_norm: v2,
            hidden: if v2 {
                Activation::Mish
            } else {
                Activation::Elu
            },
            output: None,
            zero_output: false,
            dropout: 0.0,
        };
        let latent = NetStyle {
            output: v2.then_some(Activation::SimNorm(s.simnorm_dim)),
            ..hidden
        };
        let head = NetStyle {
            zero_output: v2,
            ..hidden
        };
        let q_style = NetStyle {
            dropout: if v2 { s.dropout as f32 } else { 0.0 },
            ..head
        };
        let za = s.latent_dim + act_dim;
        let mut enc_sizes = vec![obs_dim];
        enc_sizes.extend(std::iter::repeat_n(s.enc_dim, s.enc_layers.max(2) - 1));
        enc_sizes.push(s.latent_dim);
        let two = |input: usize, output: usize| [input, s.mlp_dim, s.mlp_dim, output];
        let out = if v2 { s.bins } else { 1 };
        let mut net =
            |name: &str, sizes: &[usize], style| Net::new(name, sizes, style, &mut rng, device);
        let encoder = net("encoder", &enc_sizes, latent)?;
        let dynamics = net("dynamics", &two(za, s.latent_dim), latent)?;
        let reward = net("reward", &two(za, out), head)?;
        let policy = net("policy", &two(s.latent_dim, 2 * act_dim), hidden)?;
        let qs = (0..s.num_q)
            .map(|i| net(&format!("q{i}"), &two(za, out), q_style))
            .collect::<Result<Vec<_>>>()?;
        let target_qs = (0..s.num_q)
            .map(|i| net(&format!("target_q{i}"), &two(za, out), q_style))
            .collect::<Result<Vec<_>>>()?;
        // Drawn last, so that the other networks start the same with and without it.
        let termination = match s.episodic {
            Some(true) => Some(net("termination", &two(s.latent_dim, 1), hidden)?),
            _ => None,
        };
        let model = Self {
            shape: shape.clone(),
            encoder,
            dynamics,
            reward,
            policy,
            qs,
            target_qs,
            termination,
        };
        model.update_targets(1.0)?;
        Ok(model)
    }

    /// The reward/Q regression.
    pub fn two_hot(&self) -> TwoHot {
        let c = &self.shape.config;
        TwoHot {
            bins: if c.formulation == TdmpcFormulation::TdMpc2 {
                c.bins
            } else {
                1
            },
            vmin: c.vmin,
            vmax: c.vmax,
        }
    }

    /// z = h(s).
    pub fn encode(&self, obs: &Tensor) -> Result<Tensor> {
        self.encoder.forward(obs, None)
    }

    /// z' = d(z, a).
    pub fn next(&self, z: &Tensor, a: &Tensor) -> Result<Tensor> {
        self.dynamics
            .forward(&Tensor::cat(&[z, a], D::Minus1)?, None)
    }

    /// Reward logits R(z, a) (`[..., bins]`; decode with [`WorldModel::two_hot`]).
    pub fn reward_logits(&self, z: &Tensor, a: &Tensor) -> Result<Tensor> {
        self.reward.forward(&Tensor::cat(&[z, a], D::Minus1)?, None)
    }

    /// Whether the model has a termination head (episodic mode).
    pub fn episodic(&self) -> bool {
        self.termination.is_some()
    }

    /// The termination logit T(z) `[..., 1]` (the episode ends at z when it is > 0, i.e. the
    /// probability > ½); `None` outside episodic mode.
    pub fn termination_logit(&self, z: &Tensor) -> Result<Option<Tensor>> {
        self.termination
            .as_ref()
            .map(|net| net.forward(z, None))
            .transpose()
    }

    /// Logits of every Q (or every target Q) at (z, a); `dropout` (training) supplies the
    /// dropout masks.
    pub fn q_logits(
        &self,
        z: &Tensor,
        a: &Tensor,
        target: bool,
        mut dropout: Option<&mut rand::rngs::StdRng>,
    ) -> Result<Vec<Tensor>> {
        let za = Tensor::cat(&[z, a], D::Minus1)?;
        let nets = if target { &self.target_qs } else { &self.qs };
        nets.iter()
            .map(|q| q.forward(&za, dropout.as_deref_mut()))
            .collect()
    }

    /// The values of Qs `which` (or of those target Qs) at (z, a), decoded: only those two
    /// networks run (targets and the planner's terminal value use two of the ensemble).
    pub fn q_values(
        &self,
        z: &Tensor,
        a: &Tensor,
        target: bool,
        which: [usize; 2],
    ) -> Result<[Tensor; 2]> {
        let za = Tensor::cat(&[z, a], D::Minus1)?;
        let nets = if target { &self.target_qs } else { &self.qs };
        let h = self.two_hot();
        Ok([
            h.decode(&nets[which[0]].forward(&za, None)?)?,
            h.decode(&nets[which[1]].forward(&za, None)?)?,
        ])
    }

    /// Two online Qs' decoded values at (z, a) with their parameters as constants: the gradient
    /// reaches z and a only (the policy's loss, which would discard the Qs' own gradients).
    pub fn q_values_constant(
        &self,
        z: &Tensor,
        a: &Tensor,
        which: [usize; 2],
    ) -> Result<[Tensor; 2]> {
        let za = Tensor::cat(&[z, a], D::Minus1)?;
        let h = self.two_hot();
        Ok([
            h.decode(&self.qs[which[0]].forward_constant(&za)?)?,
            h.decode(&self.qs[which[1]].forward_constant(&za)?)?,
        ])
    }

    /// The mean of every Q's decoded value at (z, a), `[n, 1]`: the ensemble's estimate of the
    /// action value (what the cache ranks by and CASH bootstraps with).
    pub fn q_mean(&self, z: &Tensor, a: &Tensor) -> Result<Tensor> {
        let h = self.two_hot();
        let logits = self.q_logits(z, a, false, None)?;
        let n = logits.len() as f64;
        let mut sum = h.decode(&logits[0])?;
        for l in &logits[1..] {
            sum = (sum + h.decode(l)?)?;
        }
        Ok((sum / n)?)
    }

    /// π's squashed mean at z, the deterministic action (no noise drawn).
    pub fn pi_mean(&self, z: &Tensor) -> Result<Tensor> {
        let a = self.shape.act_dim;
        Ok(self
            .policy
            .forward(z, None)?
            .narrow(D::Minus1, 0, a)?
            .tanh()?)
    }

    /// π(z): the squashed mean, a squashed sample (noise from `noise`, standard normal of the
    /// action's shape) and its log-probability.
    pub fn pi(&self, z: &Tensor, noise: &Tensor) -> Result<PolicyOutput> {
        let a = self.shape.act_dim;
        let out = self.policy.forward(z, None)?;
        let mean = out.narrow(D::Minus1, 0, a)?;
        let raw = out.narrow(D::Minus1, a, a)?;
        let (lo, hi) = (self.shape.config.log_std_min, self.shape.config.log_std_max);
        // TD-MPC2's bounded log-std: lo + (hi − lo)·(tanh(raw) + 1)/2.
        let log_std = ((raw.tanh()? + 1.0)? * (0.5 * (hi - lo)))?.affine(1.0, lo)?;
        let (action, log_prob) = tanh_gaussian::sample(&mean, &log_std, noise)?;
        Ok(PolicyOutput {
            mean: mean.tanh()?,
            action,
            log_prob,
        })
    }

    /// target ← (1 − τ)·target + τ·Q for every Q.
    pub fn update_targets(&self, tau: f64) -> Result<()> {
        for (target, online) in self.target_qs.iter().zip(&self.qs) {
            for ((_, t), (_, o)) in target.named_vars().iter().zip(online.named_vars()) {
                let mixed = ((t.as_tensor() * (1.0 - tau))? + (o.as_tensor() * tau)?)?;
                t.set(&mixed)?;
            }
        }
        Ok(())
    }

    /// Every trained parameter with its name, in layout order: encoder, dynamics, reward, policy,
    /// Qs, then the termination head in episodic mode (the target Qs are not trained).
    pub fn named_vars(&self) -> Vec<(String, &Var)> {
        let mut v = Vec::new();
        for net in [&self.encoder, &self.dynamics, &self.reward, &self.policy] {
            v.extend(net.named_vars());
        }
        for q in self.qs.iter().chain(&self.termination) {
            v.extend(q.named_vars());
        }
        v
    }

    /// The encoder's parameters (TD-MPC2 trains them at a scaled learning rate).
    pub fn encoder_vars(&self) -> Vec<Var> {
        vars_of([&self.encoder])
    }

    /// The dynamics', reward's, Qs' and termination head's parameters (trained at the full
    /// learning rate), in [`WorldModel::named_vars`] order.
    pub fn dynamics_reward_q_vars(&self) -> Vec<Var> {
        vars_of(
            [&self.dynamics, &self.reward]
                .into_iter()
                .chain(&self.qs)
                .chain(&self.termination),
        )
    }

    /// The policy's parameters (trained by their own optimiser on the policy loss).
    pub fn policy_vars(&self) -> Vec<Var> {
        vars_of([&self.policy])
    }

    /// Everything the planner, actors and cache-server load, with names: the trained parameters
    /// and the target Qs (the planner's terminal value).
    pub fn named_published_vars(&self) -> Vec<(String, &Var)> {
        let mut v = self.named_vars();
        v.extend(self.target_qs.iter().flat_map(Net::named_vars));
        v
    }

    /// The flat layout of [`WorldModel::named_published_vars`].
    pub fn layout(&self) -> FlatLayout {
        let all = self.named_published_vars();
        FlatLayout::of(all.iter().map(|(n, v)| (n.as_str(), *v)))
    }

    /// Takes the published parameters from a learner checkpoint (the set the learner would
    /// publish from it), refusing a missing tensor or one of another shape by name.
    pub fn load_published(&self, checkpoint: &crate::checkpoint::Checkpoint) -> Result<()> {
        let layout = self.layout();
        crate::flat::import(&layout, self.layout_vars(), &checkpoint.flat(&layout)?)
    }

    /// The variables of [`WorldModel::layout`], in its order.
    pub fn layout_vars(&self) -> Vec<&Var> {
        self.named_published_vars()
            .into_iter()
            .map(|(_, v)| v)
            .collect()
    }
}

fn vars_of<'a>(nets: impl IntoIterator<Item = &'a Net>) -> Vec<Var> {
    nets.into_iter()
        .flat_map(Net::named_vars)
        .map(|(_, v)| v.clone())
        .collect()
}
