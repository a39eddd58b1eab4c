//! Soft Actor-Critic (Haarnoja et al., 2018), read top to bottom: twin Q with Polyak targets,
//! a tanh-Gaussian policy trained by the reparameterisation trick, and an automatically tuned
//! temperature α. With `sac.critic = "batch_renorm"` it is CrossQ (Bhatt et al., ICLR 2024):
//! Batch-Renormalized critics whose targets come from themselves, in one training-mode pass
//! over (s, a) and (s′, a′) together. Every hyperparameter is a field of `[sac]` in the run
//! config.
//!
//! Where we follow CrossQ and where we differ: its critics, their joint pass, no target
//! copies, the policy's loss on the critics in inference mode, β₁ and the policy delay (as
//! fields) as its implementations; its policy also has Batch Renormalization, ours does not
//! (the published policy stays a plain MLP that actors evaluate without batch statistics).

use cash_model::adam::Adam;
use cash_model::batch_renorm::RenormSettings;
use cash_model::checkpoint::Checkpoint;
use cash_model::flat;
use cash_model::sac::{Policy, RenormTwinQ, SacShape, TwinQ};
use cash_model::{scalar, standard_normal, Device, Tensor, Var};
use cash_proto::config::{SacConfig, SacCritic};
use cash_proto::TRAIN_VALUES;
use rand::rngs::StdRng;

use crate::replay::Batch;

/// Means of the losses of one update.
#[derive(Debug, Clone, Copy, Default)]
pub struct UpdateStats {
    /// Sum of both Q losses.
    pub q_loss: f32,
    /// Policy loss `E[α·log π − min Q]`; NaN when the update did not step the policy.
    pub policy_loss: f32,
    /// Temperature α after the update.
    pub alpha: f32,
    /// Policy entropy estimate `−E[log π]`; NaN when the update did not step the policy.
    pub entropy: f32,
}

impl UpdateStats {
    /// The values of a train record, in the order of `Algorithm::Sac.train_columns()`.
    pub fn values(&self) -> [f32; TRAIN_VALUES] {
        [
            self.q_loss,
            self.policy_loss,
            self.alpha,
            self.entropy,
            f32::NAN,
        ]
    }
}

/// The critics of SAC (`sac.critic`).
enum Critics {
    /// Twin Q with Polyak-averaged targets.
    Target(TwinQ),
    /// CrossQ's: renormalised, their own targets.
    Renorm(RenormTwinQ),
}

impl Critics {
    fn vars(&self) -> Vec<Var> {
        match self {
            Critics::Target(q) => q.vars(),
            Critics::Renorm(q) => q.vars(),
        }
    }

    fn named_vars(&self) -> Vec<(&str, &Var)> {
        match self {
            Critics::Target(q) => q.named_vars().collect(),
            Critics::Renorm(q) => q.named_vars().collect(),
        }
    }
}

/// The learning state of SAC.
pub struct Sac {
    /// The policy (published to the actors).
    pub policy: Policy,
    critics: Critics,
    log_alpha: Var,
    policy_opt: Adam,
    q_opt: Adam,
    alpha_opt: Adam,
    target_entropy: f64,
    gamma: f64,
    tau: f64,
    policy_delay: u64,
    act_dim: usize,
}

impl Sac {
    /// Fresh networks and optimisers for `shape`, initialised from `seed`.
    pub fn new(shape: &SacShape, config: &SacConfig, seed: u64) -> cash_model::Result<Self> {
        let d = &Device::Cpu;
        let policy = Policy::new(shape, seed, d)?;
        let critics = match config.critic {
            SacCritic::TargetNetwork => Critics::Target(TwinQ::new(shape, seed, d)?),
            SacCritic::BatchRenorm => {
                let settings = RenormSettings::from_config(config);
                Critics::Renorm(RenormTwinQ::new(shape, settings, seed, d)?)
            }
        };
        let log_alpha = Var::from_tensor(&Tensor::new(&[config.init_alpha.ln() as f32], d)?)?;
        let adam = |vars: Vec<Var>, lr: f64| -> cash_model::Result<Adam> {
            Ok(Adam::new(vars, lr)?.with_beta1(config.adam_beta1))
        };
        let policy_opt = adam(
            policy.vars().into_iter().cloned().collect(),
            config.policy_lr,
        )?;
        let q_opt = adam(critics.vars(), config.q_lr)?;
        let alpha_opt = adam(vec![log_alpha.clone()], config.alpha_lr)?;
        Ok(Self {
            policy,
            critics,
            log_alpha,
            policy_opt,
            q_opt,
            alpha_opt,
            target_entropy: config.target_entropy.unwrap_or(-(shape.act_dim as f64)),
            gamma: config.gamma,
            tau: config.tau,
            policy_delay: config.policy_delay,
            act_dim: shape.act_dim,
        })
    }

    /// One gradient update on `batch`.
    pub fn update(&mut self, batch: &Batch, rng: &mut StdRng) -> cash_model::Result<UpdateStats> {
        let n = batch.obs.dims()[0];
        let alpha = scalar(&self.log_alpha.as_tensor().exp()?.sum_all()?)? as f64;

        // 1. Critic: y = r + γ·(1 − terminated)·(min Q̄(s′, a′) − α·log π(a′|s′)), a′ ~ π(·|s′),
        //    Q̄ the target copies (SAC) or the critics themselves, detached (CrossQ).
        //    The critics' step count before this update is the renormalisation's clock.
        let step = self.q_opt.steps();
        let (next_action, next_log_prob) = self
            .policy
            .sample(&batch.next_obs, &standard_normal(rng, &[n, self.act_dim])?)?;
        let ((q1, q2), next_min) = match &self.critics {
            Critics::Target(q) => (
                q.online(&batch.obs, &batch.action)?,
                q.target_min(&batch.next_obs, &next_action)?,
            ),
            Critics::Renorm(q) => q.joint(
                (&batch.obs, &batch.action),
                (&batch.next_obs, &next_action),
                step,
            )?,
        };
        let next_value = (next_min - (next_log_prob * alpha)?)?;
        let target = (&batch.reward + (batch.not_done.mul(&next_value)? * self.gamma)?)?.detach();
        let q_loss = ((q1 - &target)?.sqr()?.mean_all()? + (q2 - &target)?.sqr()?.mean_all()?)?;
        self.q_opt.step(&q_loss.backward()?)?;

        // 2. Actor, every `policy_delay` critic updates: minimise α·log π(a|s) − min Q(s, a)
        //    with a = tanh(μ + σε) (reparameterised), the renormalised critics in inference
        //    mode. The Q gradients this produces are discarded: only the policy's optimiser steps.
        let (policy_loss, entropy) = if (step + 1).is_multiple_of(self.policy_delay) {
            self.update_policy(batch, rng, alpha)?
        } else {
            (f32::NAN, f32::NAN)
        };

        // 3. Targets: Q̄ ← (1 − τ)·Q̄ + τ·Q (CrossQ has none).
        if let Critics::Target(q) = &self.critics {
            q.polyak(self.tau)?;
        }

        Ok(UpdateStats {
            q_loss: scalar(&q_loss)?,
            policy_loss,
            alpha: scalar(&self.log_alpha.as_tensor().exp()?.sum_all()?)?,
            entropy,
        })
    }

    /// The policy's and the temperature's steps; their loss and the entropy estimate.
    fn update_policy(
        &mut self,
        batch: &Batch,
        rng: &mut StdRng,
        alpha: f64,
    ) -> cash_model::Result<(f32, f32)> {
        let n = batch.obs.dims()[0];
        let (action, log_prob) = self
            .policy
            .sample(&batch.obs, &standard_normal(rng, &[n, self.act_dim])?)?;
        let (q1, q2) = match &self.critics {
            Critics::Target(q) => q.online(&batch.obs, &action)?,
            Critics::Renorm(q) => q.eval(&batch.obs, &action)?,
        };
        let policy_loss = ((&log_prob * alpha)? - q1.minimum(&q2)?)?.mean_all()?;
        self.policy_opt.step(&policy_loss.backward()?)?;

        // Temperature: minimise −log α·(log π + target entropy), pushing the entropy to target.
        let log_prob = log_prob.detach();
        let alpha_loss = (self
            .log_alpha
            .as_tensor()
            .broadcast_mul(&log_prob.affine(1.0, self.target_entropy)?)?
            * -1.0)?
            .mean_all()?;
        self.alpha_opt.step(&alpha_loss.backward()?)?;
        Ok((scalar(&policy_loss)?, -scalar(&log_prob.mean_all()?)?))
    }

    /// The first online Q network as a plain MLP (LOOP's planner takes its terminal value
    /// from it); renormalised critics give theirs in inference mode, folded.
    pub fn q1(&self) -> cash_model::Result<&cash_model::mlp::Mlp> {
        match &self.critics {
            Critics::Target(q) => Ok(&q.online[0]),
            Critics::Renorm(q) => q.q1(),
        }
    }

    /// Q₁'s network for its names and shapes only (a renormalised critic's values are folded
    /// into it by [`Sac::q1`]).
    pub fn q1_layout(&self) -> &cash_model::mlp::Mlp {
        match &self.critics {
            Critics::Target(q) => &q.online[0],
            Critics::Renorm(q) => q.q1_layout(),
        }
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
            .chain(self.critics.named_vars())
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
            .chain(self.critics.named_vars())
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn config(critic: SacCritic) -> SacConfig {
        SacConfig {
            hidden: vec![32, 32],
            critic,
            critic_hidden: Some(vec![64, 64]),
            policy_lr: 1e-3,
            q_lr: 1e-3,
            init_alpha: 0.05,
            policy_delay: if critic == SacCritic::BatchRenorm {
                3
            } else {
                1
            },
            adam_beta1: if critic == SacCritic::BatchRenorm {
                0.5
            } else {
                0.9
            },
            // The corrections start within the test, so that both regimes run.
            renorm_warmup: 50,
            ..SacConfig::default()
        }
    }

    fn shape(config: &SacConfig) -> SacShape {
        SacShape::from_config(2, 1, config)
    }

    /// A one-step task: the episode ends after every action, whose reward is −(a − s₀)²; the
    /// best action is the first observation, the second is noise.
    fn bandit(rng: &mut StdRng, n: usize) -> Batch {
        let d = &Device::Cpu;
        let obs: Vec<f32> = (0..2 * n).map(|_| rng.random_range(-0.8..0.8)).collect();
        let action: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let reward: Vec<f32> = (0..n).map(|i| -(action[i] - obs[2 * i]).powi(2)).collect();
        Batch {
            obs: Tensor::from_vec(obs.clone(), (n, 2), d).unwrap(),
            action: Tensor::from_vec(action, (n, 1), d).unwrap(),
            reward: Tensor::from_vec(reward, (n, 1), d).unwrap(),
            next_obs: Tensor::from_vec(obs, (n, 2), d).unwrap(),
            not_done: Tensor::zeros((n, 1), cash_model::DType::F32, d).unwrap(),
        }
    }

    #[test]
    fn both_critics_learn_the_best_action_of_a_bandit() {
        for critic in [SacCritic::TargetNetwork, SacCritic::BatchRenorm] {
            let config = config(critic);
            let mut sac = Sac::new(&shape(&config), &config, 3).unwrap();
            let mut rng = StdRng::seed_from_u64(4);
            for _ in 0..600 {
                let batch = bandit(&mut rng, 64);
                sac.update(&batch, &mut rng).unwrap();
            }
            let probe = bandit(&mut rng, 256);
            let mean = sac.policy.mean_action(&probe.obs).unwrap();
            let best = probe.obs.narrow(1, 0, 1).unwrap();
            let err = scalar(&(mean - best).unwrap().sqr().unwrap().mean_all().unwrap()).unwrap();
            // Acting at random errs by 0.2 on average (E(u − s₀)², u uniform in [−1, 1]).
            assert!(err < 0.02, "{critic:?}: mean squared error {err}");
        }
    }

    #[test]
    fn a_renormalised_critic_restores_exactly_with_its_running_statistics() {
        let config = config(SacCritic::BatchRenorm);
        let new = || Sac::new(&shape(&config), &config, 8).unwrap();
        let mut a = new();
        let mut rng = StdRng::seed_from_u64(1);
        // 55 updates: the renormalisation's corrections are on (warm-up 50) and the policy
        // delay leaves the last policy step two critic steps behind.
        for _ in 0..55 {
            let batch = bandit(&mut rng, 32);
            a.update(&batch, &mut rng).unwrap();
        }
        let state = a.state_tensors();
        assert!(
            state.iter().any(|(n, _)| n == "q2.bn1.running_var"),
            "the running statistics are part of the state"
        );
        assert!(!state.iter().any(|(n, _)| n.contains("target")));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("learner.safetensors");
        cash_model::checkpoint::save(&path, &state, &serde_json::json!({})).unwrap();
        let checkpoint = cash_model::checkpoint::load(&path).unwrap();
        let mut b = new();
        b.restore(&checkpoint, a.optimizer_steps()).unwrap();
        let (mut ra, mut rb) = (StdRng::seed_from_u64(9), StdRng::seed_from_u64(9));
        for _ in 0..4 {
            let batch = bandit(&mut StdRng::seed_from_u64(2), 32);
            let (sa, sb) = (
                a.update(&batch, &mut ra).unwrap(),
                b.update(&batch, &mut rb).unwrap(),
            );
            let bits = |s: UpdateStats| (s.q_loss, s.policy_loss.to_bits(), s.alpha);
            assert_eq!(bits(sa), bits(sb));
        }
        let mut broken = cash_model::checkpoint::load(&path).unwrap();
        broken.tensors.remove("q1.bn0.running_mean");
        let err = new().restore(&broken, a.optimizer_steps()).unwrap_err();
        assert!(err.to_string().contains("q1.bn0.running_mean"), "{err}");
    }

    #[test]
    fn the_published_q1_of_a_renormalised_critic_is_its_inference_mode() {
        let config = config(SacCritic::BatchRenorm);
        let mut sac = Sac::new(&shape(&config), &config, 2).unwrap();
        let mut rng = StdRng::seed_from_u64(3);
        for _ in 0..20 {
            let batch = bandit(&mut rng, 32);
            sac.update(&batch, &mut rng).unwrap();
        }
        let probe = bandit(&mut rng, 16);
        let Critics::Renorm(q) = &sac.critics else {
            unreachable!("a batch_renorm config builds renormalised critics")
        };
        let want = q.eval(&probe.obs, &probe.action).unwrap().0;
        let x = TwinQ::input(&probe.obs, &probe.action).unwrap();
        let got = sac.q1().unwrap().forward(&x).unwrap();
        let diff = scalar(&(got - want).unwrap().abs().unwrap().max_all().unwrap()).unwrap();
        assert!(diff < 1e-4, "{diff}");
    }
}
