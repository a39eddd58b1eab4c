//! TD-MPC's task-oriented latent world model: encoder h(s) → z, latent dynamics d(z, a) → z',
//! reward R(z, a), an ensemble of Q(z, a) with moving-average target copies, and a tanh-Gaussian
//! policy π(z). Two formulations (`tdmpc.formulation`):
//! - **TD-MPC2** (default): LayerNorm + Mish hidden layers, SimNorm latents, reward and Q as
//!   two-hot symlog regressions over `bins`, dropout on the Qs' first layer, zero-initialised heads;
//! - **TD-MPC**: ELU hidden layers without normalisation, unnormalised latents, scalar reward and Q
//!   heads trained by squared error (`bins = 1`).
//!
//! With `tdmpc.critic = "batch_renorm"` the Qs are CrossQ's instead (ours on this latent): scalar
//! Batch-Renormalized MLPs without target copies ([`RenormMlp`]); readers (the planner, the cache)
//! evaluate them in inference mode through the same [`WorldModel::q_values`] and
//! [`WorldModel::q_mean`].
//!
//! In episodic mode (`tdmpc.episodic`, TD-MPC2's `episodic`) a termination head T(z') gives the
//! logit that the episode ends at latent z'; as in TD-MPC2 it is an MLP on the latent alone (two
//! hidden layers of `mlp_dim`), not zero-initialised.

use candle_core::{Device, Tensor, Var, D};
use rand::SeedableRng;

use cash_proto::config::{TdmpcConfig, TdmpcCritic, TdmpcFormulation};

use crate::batch_renorm::{RenormMlp, RenormSettings};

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

/// The Qs of the model (`tdmpc.critic`).
#[derive(Debug)]
enum Critic {
    /// TD-MPC2's ensemble and its Polyak-averaged target copies.
    Ensemble { qs: Vec<Net>, targets: Vec<Net> },
    /// CrossQ's renormalised Qs (scalar outputs), which are their own targets.
    Renorm(Vec<RenormMlp>),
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
    critic: Critic,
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
        let critic = match s.critic {
            TdmpcCritic::Ensemble => Critic::Ensemble {
                qs: (0..s.num_q)
                    .map(|i| net(&format!("q{i}"), &two(za, out), q_style))
                    .collect::<Result<Vec<_>>>()?,
                targets: (0..s.num_q)
                    .map(|i| net(&format!("target_q{i}"), &two(za, out), q_style))
                    .collect::<Result<Vec<_>>>()?,
            },
            TdmpcCritic::BatchRenorm => {
                let settings = RenormSettings {
                    momentum: s.renorm_momentum,
                    eps: s.renorm_eps,
                    warmup: s.renorm_warmup,
                };
                let sizes = [za, s.critic_dim, s.critic_dim, 1];
                let qs = (0..s.num_q)
                    .map(|i| {
                        // Seeded apart from the other networks' draws, which stay as the
                        // ensemble's would be.
                        let q_seed = seed ^ (0x5eed_c0de << 8) ^ i as u64;
                        RenormMlp::new(&format!("q{i}"), &sizes, settings, q_seed, device)
                    })
                    .collect::<Result<Vec<_>>>()?;
                Critic::Renorm(qs)
            }
        };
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
            critic,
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

    /// The ensemble's Qs and target Qs; an error naming the critic for a renormalised one.
    fn ensemble(&self) -> Result<(&[Net], &[Net])> {
        match &self.critic {
            Critic::Ensemble { qs, targets } => Ok((qs, targets)),
            Critic::Renorm(_) => Err(crate::ModelError::Layout(
                "a batch_renorm critic has no ensemble logits or targets (tdmpc.critic)".into(),
            )),
        }
    }

    /// Whether the Qs are CrossQ's renormalised ones (`tdmpc.critic = "batch_renorm"`).
    pub fn renorm_critic(&self) -> bool {
        matches!(self.critic, Critic::Renorm(_))
    }

    /// Logits of every Q (or every target Q) of the ensemble at (z, a); `dropout` (training)
    /// supplies the dropout masks. Refused for a renormalised critic, which has no logits.
    pub fn q_logits(
        &self,
        z: &Tensor,
        a: &Tensor,
        target: bool,
        mut dropout: Option<&mut rand::rngs::StdRng>,
    ) -> Result<Vec<Tensor>> {
        let za = Tensor::cat(&[z, a], D::Minus1)?;
        let (qs, targets) = self.ensemble()?;
        let nets = if target { targets } else { qs };
        nets.iter()
            .map(|q| q.forward(&za, dropout.as_deref_mut()))
            .collect()
    }

    /// The values of Qs `which` (or of those target Qs) at (z, a), decoded: only those two
    /// networks run (targets and the planner's terminal value use two of the ensemble). A
    /// renormalised critic answers in inference mode, and for `target` too: it is its own target.
    pub fn q_values(
        &self,
        z: &Tensor,
        a: &Tensor,
        target: bool,
        which: [usize; 2],
    ) -> Result<[Tensor; 2]> {
        let za = Tensor::cat(&[z, a], D::Minus1)?;
        match &self.critic {
            Critic::Ensemble { qs, targets } => {
                let nets = if target { targets } else { qs };
                let h = self.two_hot();
                Ok([
                    h.decode(&nets[which[0]].forward(&za, None)?)?,
                    h.decode(&nets[which[1]].forward(&za, None)?)?,
                ])
            }
            Critic::Renorm(qs) => Ok([
                renorm_eval(&qs[which[0]], &za)?,
                renorm_eval(&qs[which[1]], &za)?,
            ]),
        }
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
        match &self.critic {
            Critic::Ensemble { qs, .. } => {
                let h = self.two_hot();
                Ok([
                    h.decode(&qs[which[0]].forward_constant(&za)?)?,
                    h.decode(&qs[which[1]].forward_constant(&za)?)?,
                ])
            }
            Critic::Renorm(qs) => {
                let eval = |q: &RenormMlp| on_rows(&za, |x| q.forward_eval_constant(x));
                Ok([eval(&qs[which[0]])?, eval(&qs[which[1]])?])
            }
        }
    }

    /// The mean of every Q's decoded value at (z, a), `[n, 1]`: the ensemble's estimate of the
    /// action value (what CASH bootstraps with, and what the cache ranks by by default).
    pub fn q_mean(&self, z: &Tensor, a: &Tensor) -> Result<Tensor> {
        self.q_lower(z, a, 0.0)
    }

    /// The ensemble's mean less `pessimism` times the members' standard deviation at (z, a),
    /// `[n, 1]` (population deviation over the Qs). Where the members disagree, at actions
    /// unlike those they were trained on, the value is lowered: what `cache.q_pessimism` ranks
    /// by. `pessimism` = 0 is [`Self::q_mean`], exactly.
    pub fn q_lower(&self, z: &Tensor, a: &Tensor, pessimism: f64) -> Result<Tensor> {
        let values = match &self.critic {
            Critic::Ensemble { .. } => {
                let h = self.two_hot();
                self.q_logits(z, a, false, None)?
                    .iter()
                    .map(|l| h.decode(l))
                    .collect::<Result<Vec<_>>>()?
            }
            Critic::Renorm(qs) => {
                let za = Tensor::cat(&[z, a], D::Minus1)?;
                qs.iter()
                    .map(|q| renorm_eval(q, &za))
                    .collect::<Result<Vec<_>>>()?
            }
        };
        let n = values.len() as f64;
        let mut sum = values[0].clone();
        for v in &values[1..] {
            sum = (sum + v)?;
        }
        let mean = (sum / n)?;
        if pessimism == 0.0 {
            return Ok(mean);
        }
        let mut squares = (&values[0] - &mean)?.sqr()?;
        for v in &values[1..] {
            squares = (squares + (v - &mean)?.sqr()?)?;
        }
        let std = (squares / n)?.sqrt()?;
        Ok((mean - (std * pessimism)?)?)
    }

    /// The renormalised critic's training-mode pass (CrossQ's): every Q over the rows of
    /// (z, a) stacked on those of (z′, a′) (both `[T, …]` alike but for T), so that both share
    /// the batch statistics. Gives each Q's values at (z, a), shaped as `z` with one feature, and
    /// the smaller of Qs `which` at (z′, a′), detached (the TD target's bootstrap). `step` is the
    /// critic's update count.
    pub fn renorm_joint(
        &self,
        current: (&Tensor, &Tensor),
        next: (&Tensor, &Tensor),
        step: u64,
        which: [usize; 2],
    ) -> Result<(Vec<Tensor>, Tensor)> {
        let Critic::Renorm(qs) = &self.critic else {
            return Err(crate::ModelError::Layout(
                "the joint pass needs tdmpc.critic = \"batch_renorm\"".into(),
            ));
        };
        let za = |(z, a): (&Tensor, &Tensor)| Tensor::cat(&[z, a], D::Minus1);
        let x = Tensor::cat(&[za(current)?, za((next.0, &next.1.detach()))?], 0)?;
        let n = current.0.dim(0)?;
        let mut online = Vec::with_capacity(qs.len());
        let mut bootstrap = Vec::with_capacity(qs.len());
        for q in qs {
            let out = on_rows(&x, |rows| q.forward_train(rows, step))?;
            online.push(out.narrow(0, 0, n)?);
            bootstrap.push(out.narrow(0, n, next.0.dim(0)?)?);
        }
        let next_min = bootstrap[which[0]].minimum(&bootstrap[which[1]])?.detach();
        Ok((online, next_min))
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

    /// target ← (1 − τ)·target + τ·Q for every Q of the ensemble (a renormalised critic has no
    /// targets: nothing to do).
    pub fn update_targets(&self, tau: f64) -> Result<()> {
        let Critic::Ensemble { qs, targets } = &self.critic else {
            return Ok(());
        };
        for (target, online) in targets.iter().zip(qs) {
            for ((_, t), (_, o)) in target.named_vars().iter().zip(online.named_vars()) {
                let mixed = ((t.as_tensor() * (1.0 - tau))? + (o.as_tensor() * tau)?)?;
                t.set(&mixed)?;
            }
        }
        Ok(())
    }

    /// The critic's tensors with their names: `trained` its parameters, otherwise what readers
    /// load besides them (the ensemble's target Qs, the renormalised Qs' running statistics).
    fn critic_vars(&self, trained: bool) -> Vec<(String, &Var)> {
        match &self.critic {
            Critic::Ensemble { qs, targets } => {
                let nets = if trained { qs } else { targets };
                nets.iter().flat_map(Net::named_vars).collect()
            }
            Critic::Renorm(qs) => qs
                .iter()
                .flat_map(RenormMlp::named_vars)
                .filter(|(name, _)| name.contains(".running_") != trained)
                .map(|(name, v)| (name.to_owned(), v))
                .collect(),
        }
    }

    /// Every trained parameter with its name, in layout order: encoder, dynamics, reward, policy,
    /// Qs, then the termination head in episodic mode (the target Qs and a renormalised critic's
    /// running statistics are not trained).
    pub fn named_vars(&self) -> Vec<(String, &Var)> {
        let mut v = Vec::new();
        for net in [&self.encoder, &self.dynamics, &self.reward, &self.policy] {
            v.extend(net.named_vars());
        }
        v.extend(self.critic_vars(true));
        if let Some(head) = &self.termination {
            v.extend(head.named_vars());
        }
        v
    }

    /// The encoder's parameters (TD-MPC2 trains them at a scaled learning rate).
    pub fn encoder_vars(&self) -> Vec<Var> {
        vars_of([&self.encoder])
    }

    /// The dynamics', reward's, the ensemble's Qs' and termination head's parameters (trained at
    /// the full learning rate), in [`WorldModel::named_vars`] order; a renormalised critic's are
    /// [`WorldModel::renorm_critic_vars`].
    pub fn dynamics_reward_q_vars(&self) -> Vec<Var> {
        let qs = match &self.critic {
            Critic::Ensemble { qs, .. } => qs.as_slice(),
            Critic::Renorm(_) => &[],
        };
        vars_of(
            [&self.dynamics, &self.reward]
                .into_iter()
                .chain(qs)
                .chain(&self.termination),
        )
    }

    /// A renormalised critic's trained parameters (its own optimiser steps them); empty for
    /// the ensemble.
    pub fn renorm_critic_vars(&self) -> Vec<Var> {
        match &self.critic {
            Critic::Ensemble { .. } => Vec::new(),
            Critic::Renorm(qs) => qs.iter().flat_map(RenormMlp::vars).collect(),
        }
    }

    /// The policy's parameters (trained by their own optimiser on the policy loss).
    pub fn policy_vars(&self) -> Vec<Var> {
        vars_of([&self.policy])
    }

    /// Everything the planner, actors and cache-server load, with names: the trained parameters
    /// and the target Qs (the planner's terminal value), or a renormalised critic's running
    /// statistics (its inference mode).
    pub fn named_published_vars(&self) -> Vec<(String, &Var)> {
        let mut v = self.named_vars();
        v.extend(self.critic_vars(false));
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

/// A renormalised Q in inference mode over rows of any leading shape.
fn renorm_eval(q: &RenormMlp, za: &Tensor) -> Result<Tensor> {
    on_rows(za, |x| q.forward_eval(x))
}

/// `f` on `x` flattened to rows `[n, features]`, its `[n, 1]` answer shaped back as `x`'s
/// leading axes with one feature (Batch Renormalization's layers take rows).
fn on_rows(x: &Tensor, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    let features = x.dim(D::Minus1)?;
    let mut shape = x.dims().to_vec();
    *shape.last_mut().expect("a feature axis") = 1;
    Ok(f(&x.reshape(((), features))?)?.reshape(shape.as_slice())?)
}

fn vars_of<'a>(nets: impl IntoIterator<Item = &'a Net>) -> Vec<Var> {
    nets.into_iter()
        .flat_map(Net::named_vars)
        .map(|(_, v)| v.clone())
        .collect()
}
