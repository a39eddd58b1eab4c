//! Soft Actor-Critic (Haarnoja et al., 2018), read top to bottom: twin Q with Polyak targets,
//! a tanh-Gaussian policy trained by the reparameterisation trick, and an automatically tuned
//! temperature α. Every hyperparameter is a field of `[sac]` in the run config.

use cash_model::adam::Adam;
use cash_model::checkpoint::Checkpoint;
use cash_model::flat;
use cash_model::sac::{Policy, SacShape, TwinQ};
use cash_model::{scalar, standard_normal, Device, Tensor, Var};
use cash_proto::config::SacConfig;
use rand::rngs::StdRng;

use crate::replay::Batch;

/// Means of the losses of one update.
#[derive(Debug, Clone, Copy, Default)]
pub struct UpdateStats {
    /// Sum of both Q losses.
    pub q_loss: f32,
    /// Policy loss `E[α·log π − min Q]`.
    pub policy_loss: f32,
    /// Temperature α after the update.
    pub alpha: f32,
    /// Policy entropy estimate `−E[log π]`.
    pub entropy: f32,
}

/// The learning state of SAC.
pub struct Sac {
    /// The policy (published to the actors).
    pub policy: Policy,
    q: TwinQ,
    log_alpha: Var,
    policy_opt: Adam,
    q_opt: Adam,
    alpha_opt: Adam,
    target_entropy: f64,
    gamma: f64,
    tau: f64,
    act_dim: usize,
}

impl Sac {
    /// Fresh networks and optimisers for `shape`, initialised from `seed`.
    pub fn new(shape: &SacShape, config: &SacConfig, seed: u64) -> cash_model::Result<Self> {
        let d = &Device::Cpu;
        let policy = Policy::new(shape, seed, d)?;
        let q = TwinQ::new(shape, seed, d)?;
        let log_alpha = Var::from_tensor(&Tensor::new(&[config.init_alpha.ln() as f32], d)?)?;
        let policy_opt = Adam::new(
            policy.vars().into_iter().cloned().collect(),
            config.policy_lr,
        )?;
        let q_opt = Adam::new(q.vars(), config.q_lr)?;
        let alpha_opt = Adam::new(vec![log_alpha.clone()], config.alpha_lr)?;
        Ok(Self {
            policy,
            q,
            log_alpha,
            policy_opt,
            q_opt,
            alpha_opt,
            target_entropy: config.target_entropy.unwrap_or(-(shape.act_dim as f64)),
            gamma: config.gamma,
            tau: config.tau,
            act_dim: shape.act_dim,
        })
    }

    /// One gradient update on `batch`.
    pub fn update(&mut self, batch: &Batch, rng: &mut StdRng) -> cash_model::Result<UpdateStats> {
        let n = batch.obs.dims()[0];
        let alpha = scalar(&self.log_alpha.as_tensor().exp()?.sum_all()?)? as f64;

        // 1. Critic: y = r + γ·(1 − terminated)·(min Q̄(s′, a′) − α·log π(a′|s′)), a′ ~ π(·|s′).
        let (next_action, next_log_prob) = self
            .policy
            .sample(&batch.next_obs, &standard_normal(rng, &[n, self.act_dim])?)?;
        let next_value =
            (self.q.target_min(&batch.next_obs, &next_action)? - (next_log_prob * alpha)?)?;
        let target = (&batch.reward + (batch.not_done.mul(&next_value)? * self.gamma)?)?.detach();
        let (q1, q2) = self.q.online(&batch.obs, &batch.action)?;
        let q_loss = ((q1 - &target)?.sqr()?.mean_all()? + (q2 - &target)?.sqr()?.mean_all()?)?;
        self.q_opt.step(&q_loss.backward()?)?;

        // 2. Actor: minimise α·log π(a|s) − min Q(s, a) with a = tanh(μ + σε) (reparameterised).
        //    The Q gradients this produces are discarded: only the policy's optimiser steps.
        let (action, log_prob) = self
            .policy
            .sample(&batch.obs, &standard_normal(rng, &[n, self.act_dim])?)?;
        let (q1, q2) = self.q.online(&batch.obs, &action)?;
        let policy_loss = ((&log_prob * alpha)? - q1.minimum(&q2)?)?.mean_all()?;
        self.policy_opt.step(&policy_loss.backward()?)?;

        // 3. Temperature: minimise −log α·(log π + target entropy), pushing the entropy to target.
        let log_prob = log_prob.detach();
        let alpha_loss = (self
            .log_alpha
            .as_tensor()
            .broadcast_mul(&log_prob.affine(1.0, self.target_entropy)?)?
            * -1.0)?
            .mean_all()?;
        self.alpha_opt.step(&alpha_loss.backward()?)?;

        // 4. Targets: Q̄ ← (1 − τ)·Q̄ + τ·Q.
        self.q.polyak(self.tau)?;

        Ok(UpdateStats {
            q_loss: scalar(&q_loss)?,
            policy_loss: scalar(&policy_loss)?,
            alpha: scalar(&self.log_alpha.as_tensor().exp()?.sum_all()?)?,
            entropy: -scalar(&log_prob.mean_all()?)?,
        })
    }

    /// The first online Q network (LOOP's planner takes its terminal value from it).
    pub fn q1(&self) -> &cash_model::mlp::Mlp {
        &self.q.online[0]
    }

    /// Appends the policy's flat parameters to `out`.
    pub fn export_policy(&self, out: &mut Vec<f32>) -> cash_model::Result<()> {
        flat::export(self.policy.vars(), out)
    }

    /// Every tensor of the learning state (networks, temperature, optimiser moments).
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self
            .policy
            .named_vars()
            .chain(self.q.named_vars())
            .map(|(n, v)| (n.to_owned(), v.as_tensor().clone()))
            .collect();
        out.push(("log_alpha".into(), self.log_alpha.as_tensor().clone()));
        out.extend(self.policy_opt.state("adam.policy"));
        out.extend(self.q_opt.state("adam.q"));
        out.extend(self.alpha_opt.state("adam.alpha"));
        out
    }

    /// Optimiser step counts, stored beside the tensors.
    pub fn optimizer_steps(&self) -> [u64; 3] {
        [
            self.policy_opt.steps(),
            self.q_opt.steps(),
            self.alpha_opt.steps(),
        ]
    }

    /// Restores the learning state from a checkpoint written from [`Sac::state_tensors`].
    pub fn restore(
        &mut self,
        checkpoint: &Checkpoint,
        optimizer_steps: [u64; 3],
    ) -> cash_model::Result<()> {
        let get = |name: &str| checkpoint.tensors.get(name).cloned();
        let named: Vec<(String, Var)> = self
            .policy
            .named_vars()
            .chain(self.q.named_vars())
            .map(|(n, v)| (n.to_owned(), v.clone()))
            .chain([("log_alpha".to_owned(), self.log_alpha.clone())])
            .collect();
        checkpoint.restore_vars(&named)?;
        self.policy_opt
            .load_state("adam.policy", &get, optimizer_steps[0])?;
        self.q_opt.load_state("adam.q", &get, optimizer_steps[1])?;
        self.alpha_opt
            .load_state("adam.alpha", &get, optimizer_steps[2])?;
        Ok(())
    }
}
