//! TD-MPC's learner (Hansen et al. 2022; TD-MPC2, 2024), read top to bottom: on a batch of
//! sub-trajectories of length H it unrolls the latent dynamics from the first encoded state and
//! trains, with weights ρ^t over the horizon,
//! - consistency: d(z_t, a_t) towards sg(h(s_{t+1}));
//! - reward: R(z_t, a_t) towards r_t (two-hot cross-entropy or squared error);
//! - value: every Q(z_t, a_t) towards r_t + γ·(1 − terminated)·min of two random target Qs at
//!   (h(s_{t+1}), π(h(s_{t+1})));
//! - episodic mode: a termination head on z_1 … z_H by binary cross-entropy;
//! - with `encoded_coef` > 0, the value and termination losses once more on the encoded latents
//!   h(s_t) (`Tdmpc::encoded_loss`, ours, not TD-MPC2's);
//! - with `windows_end_at_terminations`, windows that end early at a fall, their padding masked
//!   out of every loss above and of the policy's (`SubTrajectories::valid`; ours: TD-MPC2 samples
//!   whole windows of one episode only);
//!
//! With `critic = "batch_renorm"` (ours; CrossQ's critic on this latent) the value is not one
//! of the model's losses: after the model's step, renormalised Qs learn by squared error on the
//! detached encodings h(s_0 … s_{k−1}) (`critic_steps`), their targets from their own pass over
//! (h(s_{t+n}), π) (`Tdmpc::renorm_critic_update`), and the policy learns on those encodings.
//!
//! then the policy on the detached latents, maximising Q (scaled by its running 5–95 % range, as
//! TD-MPC2 does so that one entropy weight fits every task's reward scale) plus an entropy bonus.
//! Every hyperparameter is a field of `[tdmpc]`.

use cash_model::adam::{clip_grad_norm, Adam};
use cash_model::tdmpc::WorldModel;
use cash_model::{scalar, standard_normal, Device, Tensor, Var, D};
use cash_proto::config::{BehaviourOn, TdmpcConfig};
use cash_proto::TRAIN_VALUES;
use rand::rngs::StdRng;
use rand::seq::index::sample;

/// A batch of sub-trajectories of T steps, time-major: `obs` `[T+1, B, obs]`, `actions`
/// `[T, B, act]`, `rewards`, `terminated` (1.0 where s_{t+1} is terminal) and `valid`
/// `[T, B, 1]`; the model trains on the first H steps, T − H more feed the n-step targets.
#[derive(Debug)]
pub struct SubTrajectories {
    /// Observations s_0 … s_T of windows of T = H + `td_steps` − 1 steps ([`Tdmpc::window_steps`]).
    pub obs: Tensor,
    /// Actions a_0 … a_{T−1}, in [-1, 1].
    pub actions: Tensor,
    /// Rewards r_0 … r_{T−1}.
    pub rewards: Tensor,
    /// 1.0 where the step ended the episode in a terminal state.
    pub terminated: Tensor,
    /// 1.0 where a cached policy chose the step's action (actor mode `cash`).
    pub cached: Tensor,
    /// 1.0 at the steps a loss may read, 0.0 at the padding after a window that ended early at
    /// a termination (`tdmpc.windows_end_at_terminations`); `None`: every step is real.
    pub valid: Option<Tensor>,
}

impl SubTrajectories {
    /// The first `steps` steps of every window (and its `steps + 1` observations).
    fn first(&self, steps: usize) -> cash_model::Result<Self> {
        let narrow = |t: &Tensor| t.narrow(0, 0, steps);
        Ok(Self {
            obs: self.obs.narrow(0, 0, steps + 1)?,
            actions: narrow(&self.actions)?,
            rewards: narrow(&self.rewards)?,
            terminated: narrow(&self.terminated)?,
            cached: narrow(&self.cached)?,
            valid: self.valid.as_ref().map(narrow).transpose()?,
        })
    }

    /// `per_step` with this batch's padding zeroed ([`masked`]).
    fn masked(&self, per_step: Tensor) -> cash_model::Result<Tensor> {
        masked(per_step, self.valid.as_ref())
    }

    /// The termination loss of `logits` (`[H, B, 1]`) against the steps' flags: the mean binary
    /// cross-entropy over the real steps' elements.
    fn termination_loss(&self, logits: &Tensor) -> cash_model::Result<Tensor> {
        Ok(self
            .masked(bce_with_logits(logits, &self.terminated)?)?
            .mean_all()?)
    }
}

/// The TD targets of the first `horizon` steps, each over `n` steps of its window:
/// G_t = Σ_{k<n} γ^k·c_{t,k}·r_{t+k} + γ^n·c_{t,n}·V_{t+n−1}, where c_{t,k} = Π_{j<k} (1 − d_{t+j})
/// counts a term only while no earlier step ended the episode and V_k is the bootstrap value at
/// s_{k+1}. `rewards` and `terminated` are `[T, B, 1]` with T ≥ horizon + n − 1; `bootstrap`
/// is `[horizon, B, 1]`, V_{n−1} … V_{n+horizon−2}. At n = 1 this is r_t + γ·(1 − d_t)·V_t,
/// computed in that order (TD-MPC2's target, bit for bit).
fn n_step_targets(
    rewards: &Tensor,
    terminated: &Tensor,
    bootstrap: &Tensor,
    discount: f64,
    n: usize,
    horizon: usize,
) -> cash_model::Result<Tensor> {
    let step = |t: &Tensor, k: usize| t.narrow(0, k, horizon);
    let mut target = step(rewards, 0)?;
    let mut alive = (1.0 - step(terminated, 0)?)?;
    for k in 1..n {
        let reward = (step(rewards, k)? * &alive)?.affine(discount.powi(k as i32), 0.0)?;
        target = (target + reward)?;
        alive = (alive * (1.0 - step(terminated, k)?)?)?;
    }
    Ok((target + (alive * bootstrap)?.affine(discount.powi(n as i32), 0.0)?)?)
}

/// `per_step` (`[H, B, 1]`, or `[H + 1, B, 1]` over the latents z_0 … z_H) times the mask
/// `valid` (`[H, B, 1]`; `None`: unchanged). Latent z_{t+1} is real where step t is, since it is
/// predicted from a real action; z_0 always is. A masked element's gradient is exactly zero.
fn masked(per_step: Tensor, valid: Option<&Tensor>) -> cash_model::Result<Tensor> {
    let Some(valid) = valid else {
        return Ok(per_step);
    };
    let steps = valid.dims()[0];
    let valid = match per_step.dims()[0] {
        n if n == steps => valid.clone(),
        n if n == steps + 1 => Tensor::cat(&[&valid.get(0)?.ones_like()?.unsqueeze(0)?, valid], 0)?,
        n => {
            return Err(cash_model::ModelError::Layout(format!(
                "a mask of {steps} steps cannot cover {n}"
            )))
        }
    };
    Ok(per_step.broadcast_mul(&valid)?)
}

/// Means of the losses of one update.
#[derive(Debug, Clone, Copy, Default)]
pub struct TdmpcStats {
    /// Latent consistency loss.
    pub consistency: f32,
    /// Reward loss.
    pub reward: f32,
    /// Value loss (all Qs).
    pub value: f32,
    /// Policy loss.
    pub policy: f32,
    /// Termination loss (episodic mode; NaN, "none", otherwise).
    pub termination: f32,
    /// Global gradient norm of the model before clipping.
    pub grad_norm: f32,
}

impl TdmpcStats {
    /// The values of a train record, in the order of `Algorithm::Tdmpc.train_columns()`.
    pub fn values(&self) -> [f32; TRAIN_VALUES] {
        [
            self.value,
            self.policy,
            self.consistency,
            self.reward,
            self.termination,
        ]
    }
}

/// TD-MPC2's running scale of Q: an exponential average of the batch's 5–95 % percentile range.
#[derive(Debug, Clone, Copy)]
struct RunningScale {
    value: f64,
    tau: f64,
}

impl RunningScale {
    fn update(&mut self, q: &[f32]) -> f64 {
        let mut sorted: Vec<f32> = q.to_vec();
        sorted.sort_by(f32::total_cmp);
        let at = |p: f64| f64::from(sorted[((sorted.len() - 1) as f64 * p).round() as usize]);
        let range = (at(0.95) - at(0.05)).max(1.0);
        self.value = if self.value == 0.0 {
            range
        } else {
            self.value + self.tau * (range - self.value)
        };
        self.value
    }
}

/// Which Qs [`Tdmpc::two_q`] evaluates, and how.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum QsFor {
    /// The TD target: the minimum of two target Qs (no gradient at all).
    TdTarget,
    /// The policy's loss: the mean of two online Qs with their parameters as constants.
    PolicyLoss,
}

/// The learning state of TD-MPC.
pub struct Tdmpc {
    /// The world model (published to the planner and actors).
    pub model: WorldModel,
    encoder_opt: Adam,
    model_opt: Adam,
    policy_opt: Adam,
    /// The renormalised critic's optimiser (`tdmpc.critic = "batch_renorm"`); `None` for the
    /// ensemble, which `model_opt` steps with the model.
    critic_opt: Option<Adam>,
    model_vars: Vec<Var>,
    scale: RunningScale,
    config: TdmpcConfig,
}

impl Tdmpc {
    /// Optimisers for `model`: the encoder at `lr · enc_lr_scale`, dynamics, reward and Qs at `lr`,
    /// the policy at `lr`.
    pub fn new(model: WorldModel, config: &TdmpcConfig) -> cash_model::Result<Self> {
        let encoder = model.encoder_vars();
        let rest = model.dynamics_reward_q_vars();
        let policy = model.policy_vars();
        let mut model_vars = encoder.clone();
        model_vars.extend(rest.iter().cloned());
        let critic_opt = if model.renorm_critic() {
            let opt = Adam::new(model.renorm_critic_vars(), config.critic_lr)?;
            Some(opt.with_beta1(config.critic_beta1))
        } else {
            None
        };
        Ok(Self {
            critic_opt,
            encoder_opt: Adam::new(encoder, config.lr * config.enc_lr_scale)?,
            model_opt: Adam::new(rest, config.lr)?,
            policy_opt: Adam::new(policy, config.lr)?,
            model,
            model_vars,
            scale: RunningScale {
                value: 0.0,
                tau: 0.01,
            },
            config: config.clone(),
        })
    }

    /// Transitions of each sampled window: the H the model trains on, and n − 1 more that only
    /// the n-step TD targets of its last steps read (`tdmpc.td_steps`).
    pub fn window_steps(&self) -> usize {
        self.config.horizon + self.config.td_steps - 1
    }

    /// Mean of two randomly chosen Qs (`min`: their minimum) at (z, a), decoded to scalars.
    fn two_q(
        &self,
        z: &Tensor,
        a: &Tensor,
        qs: QsFor,
        rng: &mut StdRng,
    ) -> cash_model::Result<Tensor> {
        let pair = sample(rng, self.model.shape.config.num_q, 2);
        let which = [pair.index(0), pair.index(1)];
        let [q1, q2] = match qs {
            QsFor::TdTarget => self.model.q_values(z, a, true, which)?,
            QsFor::PolicyLoss => self.model.q_values_constant(z, a, which)?,
        };
        let min = qs == QsFor::TdTarget;
        Ok(if min {
            q1.minimum(&q2)?
        } else {
            ((q1 + q2)? * 0.5)?
        })
    }

    /// One update of the world model and then of the policy on `batch`.
    pub fn update(
        &mut self,
        batch: &SubTrajectories,
        rng: &mut StdRng,
    ) -> cash_model::Result<TdmpcStats> {
        let c = self.config.clone();
        let (horizon, n) = (c.horizon, c.td_steps);
        assert_eq!(
            batch.actions.dims()[0],
            self.window_steps(),
            "windows are sampled with Tdmpc::window_steps"
        );
        let window = batch;
        // Every loss but the TD targets reads the first H steps; the n − 1 after them are only
        // the targets' rewards and bootstrap states.
        let batch = &window.first(horizon)?;
        let (b, act_dim) = (batch.actions.dims()[1], self.model.shape.act_dim);
        let h = self.model.two_hot();

        // 1. Targets, without gradients: the encoded next states and the TD targets. With
        //    `encoded_coef`, h(s_0 … s_H) is taken once with gradient: its term trains on it and
        //    the targets read its detached copy (without it, h(s_0) alone needs a gradient).
        let encoded = (c.encoded_coef > 0.0)
            .then(|| self.model.encode(&batch.obs))
            .transpose()?;
        // h(s_1 … s_{H+n−1}), each observation encoded once: the consistency targets read the
        // first H, the TD targets bootstrap at the last H, s_n … s_{n+H−1} (the same at n = 1).
        let encoded_next = match &encoded {
            Some(all) if n == 1 => all.narrow(0, 1, horizon)?,
            Some(all) => Tensor::cat(
                &[
                    &all.narrow(0, 1, horizon)?,
                    &self
                        .model
                        .encode(&window.obs.narrow(0, horizon + 1, n - 1)?)?,
                ],
                0,
            )?,
            None => self
                .model
                .encode(&window.obs.narrow(0, 1, horizon + n - 1)?)?,
        }
        .detach();
        let next_z = encoded_next.narrow(0, 0, horizon)?;
        let bootstrap_z = encoded_next.narrow(0, n - 1, horizon)?;
        let next_pi = self
            .model
            .pi(&bootstrap_z, &standard_normal(rng, &[horizon, b, act_dim])?)?;
        let renorm = self.model.renorm_critic();
        // The ensemble's TD targets, from its target Qs (a renormalised critic takes its own in
        // its training pass, step 4).
        let td_target = if renorm {
            None
        } else {
            let next_q =
                self.two_q(&bootstrap_z, &next_pi.action.detach(), QsFor::TdTarget, rng)?;
            let targets = n_step_targets(
                &window.rewards,
                &window.terminated,
                &next_q,
                c.discount,
                n,
                horizon,
            )?;
            Some(targets.detach())
        };

        // 2. Unroll the latent dynamics from h(s_0) (the only sequential part), then the reward
        //    and every Q on all H latents at once; the losses are ρ^t-weighted means over t.
        let rho = self.rho_weights(horizon)?;
        let weighted = |per_element: Tensor| -> cash_model::Result<Tensor> {
            Ok((batch.masked(per_element)?.mean((1, 2))? * &rho)?.mean_all()?)
        };
        let mut z = match &encoded {
            Some(all) => all.get(0)?,
            None => self.model.encode(&batch.obs.get(0)?)?,
        };
        let mut latents = vec![z.clone()];
        let mut consistency = Vec::with_capacity(horizon);
        for t in 0..horizon {
            z = self.model.next(&z, &batch.actions.get(t)?)?;
            consistency.push((&z - next_z.get(t)?)?.sqr()?.mean_keepdim(D::Minus1)?);
            latents.push(z.clone());
        }
        let zs = Tensor::stack(&latents[..horizon], 0)?;
        let consistency = weighted(Tensor::stack(&consistency, 0)?)?;
        let reward_loss = weighted(h.loss(
            &self.model.reward_logits(&zs, &batch.actions)?,
            &batch.rewards,
        )?)?;
        let mut total = ((&consistency * c.consistency_coef)? + (&reward_loss * c.reward_coef)?)?;
        let mut value_loss = f32::NAN;
        if let Some(td_target) = &td_target {
            let loss = self.value_loss(&zs, &batch.actions, td_target, rng, weighted)?;
            total = (total + (&loss * c.value_coef)?)?;
            value_loss = scalar(&loss)?;
        }
        // Episodic mode, as TD-MPC2: the head on the predicted next latents z_1..z_H learns each
        // step's flag by binary cross-entropy, a plain mean over steps (not ρ-weighted).
        let mut termination_loss = f32::NAN;
        if self.model.episodic() {
            let next_latents = Tensor::stack(&latents[1..], 0)?;
            if let Some(logits) = self.model.termination_logit(&next_latents)? {
                let loss = batch.termination_loss(&logits)?;
                total = (total + (&loss * c.termination_coef)?)?;
                termination_loss = scalar(&loss)?;
            }
        }
        if let (Some(all), Some(td_target)) = (&encoded, &td_target) {
            let loss = self.encoded_loss(all, batch, td_target, rng)?;
            total = (total + (loss * c.encoded_coef)?)?;
        }
        let mut grads = total.backward()?;
        let grad_norm = clip_grad_norm(&mut grads, &self.model_vars, c.grad_clip_norm)?;
        self.encoder_opt.step(&grads)?;
        self.model_opt.step(&grads)?;

        // 3. A renormalised critic's own step, on the encodings of the window's first k real
        //    states h(s_0 … s_{k−1}) (`critic_steps`): h(s_0) is the unroll's first latent, the
        //    others the consistency targets. Then (4.) the policy on the same encodings, a plain
        //    mean over them (an encoding has no compounding error for ρ to discount); beside the
        //    ensemble it is TD-MPC2's, on the unrolled latents z_0 … z_H, ρ-weighted. Both
        //    maximise scaled Q + entropy on detached latents.
        let policy_loss = if renorm {
            let k = c.critic_steps.min(horizon);
            let first = batch.first(k)?;
            let states = Tensor::cat(
                &[
                    &latents[0].detach().unsqueeze(0)?,
                    &next_z.narrow(0, 0, k - 1)?,
                ],
                0,
            )?;
            let next = (
                &bootstrap_z.narrow(0, 0, k)?,
                &next_pi.action.narrow(0, 0, k)?,
            );
            let loss = self.renorm_critic_update(window, &first, &states, next, rng)?;
            value_loss = scalar(&loss)?;
            let weights = Tensor::ones(k, cash_model::DType::F32, &Device::Cpu)?;
            self.policy_loss(&states, &weights, &first, rng)?
        } else {
            let zs = Tensor::stack(&latents.iter().map(Tensor::detach).collect::<Vec<_>>(), 0)?;
            let weights = self.rho_weights(horizon + 1)?;
            self.policy_loss(&zs, &weights, batch, rng)?
        };
        let mut grads = policy_loss.backward()?;
        clip_grad_norm(&mut grads, &self.model.policy_vars(), c.grad_clip_norm)?;
        self.policy_opt.step(&grads)?;

        // 5. The ensemble's targets: Q̄ ← (1 − τ)·Q̄ + τ·Q.
        self.model.update_targets(c.tau)?;

        Ok(TdmpcStats {
            consistency: scalar(&consistency)?,
            reward: scalar(&reward_loss)?,
            value: value_loss,
            policy: scalar(&policy_loss)?,
            termination: termination_loss,
            grad_norm: grad_norm as f32,
        })
    }

    /// Every tensor of the learning state: the networks, the target Qs, the optimisers' moments
    /// and the running Q scale.
    pub fn state_tensors(&self) -> cash_model::Result<Vec<(String, Tensor)>> {
        let mut out: Vec<(String, Tensor)> = self
            .named_state_vars()
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect();
        out.extend(self.encoder_opt.state("adam.encoder"));
        out.extend(self.model_opt.state("adam.model"));
        out.extend(self.policy_opt.state("adam.policy"));
        if let Some(opt) = &self.critic_opt {
            out.extend(opt.state("adam.critic"));
        }
        out.push((
            "q_scale".into(),
            Tensor::new(&[self.scale.value as f32], &Device::Cpu)?,
        ));
        Ok(out)
    }

    fn named_state_vars(&self) -> Vec<(String, Var)> {
        self.model
            .named_published_vars()
            .into_iter()
            .map(|(n, v)| (n, v.clone()))
            .collect()
    }

    /// Step counts of the encoder, model and policy optimisers.
    pub fn optimizer_steps(&self) -> [u64; 3] {
        [
            self.encoder_opt.steps(),
            self.model_opt.steps(),
            self.policy_opt.steps(),
        ]
    }

    /// Restores the learning state from a checkpoint written from [`Tdmpc::state_tensors`].
    pub fn restore(
        &mut self,
        checkpoint: &cash_model::checkpoint::Checkpoint,
        optimizer_steps: [u64; 3],
    ) -> cash_model::Result<()> {
        checkpoint.restore_vars(&self.named_state_vars())?;
        let get = |name: &str| checkpoint.tensors.get(name).cloned();
        self.encoder_opt
            .load_state("adam.encoder", &get, optimizer_steps[0])?;
        self.model_opt
            .load_state("adam.model", &get, optimizer_steps[1])?;
        self.policy_opt
            .load_state("adam.policy", &get, optimizer_steps[2])?;
        if let Some(opt) = &mut self.critic_opt {
            // It steps once per update, as the model's optimiser does.
            opt.load_state("adam.critic", &get, optimizer_steps[1])?;
        }
        let scale = get("q_scale").ok_or_else(|| {
            cash_model::ModelError::Layout("checkpoint lacks tensor q_scale".into())
        })?;
        self.scale.value = f64::from(scale.flatten_all()?.to_vec1::<f32>()?[0]);
        Ok(())
    }

    /// `mean_t w_t · mean_batch (entropy_coef · log π − Q(z_t, π(z_t)) / scale)` over the
    /// detached latents `zs` (`[T, B, latent]`; only the policy's optimiser steps on it) with
    /// `weights` w (`[T]`), plus `behaviour_coef` times the ρ-weighted mean of ‖π(z_t) − a_t‖²
    /// over the steps of `data` (its actions `[H, B, act]`, H ≤ T; `tdmpc.behaviour_coef`),
    /// zeroed at the steps no cached policy acted with `tdmpc.behaviour_on = "cached"`; the
    /// padding that `data.valid` marks is left out of both.
    pub fn policy_loss(
        &mut self,
        zs: &Tensor,
        weights: &Tensor,
        data: &SubTrajectories,
        rng: &mut StdRng,
    ) -> cash_model::Result<Tensor> {
        let (actions, valid) = (&data.actions, data.valid.as_ref());
        let entropy_coef = self.config.entropy_coef;
        let dims = zs.dims().to_vec();
        let pi = self.model.pi(
            zs,
            &standard_normal(rng, &[dims[0], dims[1], self.model.shape.act_dim])?,
        )?;
        let q = self.two_q(zs, &pi.action, QsFor::PolicyLoss, rng)?;
        let first: Vec<f32> = q.get(0)?.flatten_all()?.to_vec1()?;
        let scale = self.scale.update(&first);
        let per_element = ((pi.log_prob * entropy_coef)? - (q / scale)?)?;
        let per_step = masked(per_element, valid)?.mean((1, 2))?;
        let loss = (per_step * weights)?.mean_all()?;
        let coef = self.config.behaviour_coef;
        if coef == 0.0 {
            return Ok(loss);
        }
        let steps = actions.dims()[0];
        let mut apart = (pi.action.narrow(0, 0, steps)? - actions)?
            .sqr()?
            .sum_keepdim(D::Minus1)?;
        if self.config.behaviour_on == BehaviourOn::Cached {
            apart = (apart * &data.cached)?;
        }
        let apart = masked(apart, valid)?.mean((1, 2))?;
        let behaviour = (apart * self.rho_weights(steps)?)?.mean_all()?;
        Ok((loss + (behaviour * coef)?)?)
    }

    /// One step of the renormalised critic (`tdmpc.critic = "batch_renorm"`), CrossQ's update
    /// on TD-MPC's latent: every Q by squared error at (h(s_t), a_t) for the k steps of `first`
    /// (the window's first k; `states` their detached encodings) against the n-step targets over
    /// `window`'s rewards, whose bootstrap is the smaller of two random Qs at `next` =
    /// (h(s_{t+n}), π(h(s_{t+n}))), taken in the same training-mode pass; a plain mean over
    /// steps and the batch's real elements, then the mean over the Qs. No gradient clipping
    /// (CrossQ has none). Returns the loss.
    fn renorm_critic_update(
        &mut self,
        window: &SubTrajectories,
        first: &SubTrajectories,
        states: &Tensor,
        next: (&Tensor, &Tensor),
        rng: &mut StdRng,
    ) -> cash_model::Result<Tensor> {
        let c = &self.config;
        let pair = sample(rng, self.model.shape.config.num_q, 2);
        let which = [pair.index(0), pair.index(1)];
        let opt = self
            .critic_opt
            .as_mut()
            .expect("a renormalised critic has its optimiser");
        let (qs, next_min) =
            self.model
                .renorm_joint((states, &first.actions), next, opt.steps(), which)?;
        let target = n_step_targets(
            &window.rewards,
            &window.terminated,
            &next_min,
            c.discount,
            c.td_steps,
            first.actions.dims()[0],
        )?;
        let mut losses = Vec::with_capacity(qs.len());
        for q in &qs {
            losses.push(first.masked((q - &target)?.sqr()?)?.mean_all()?);
        }
        let loss = Tensor::stack(&losses, 0)?.mean_all()?;
        opt.step(&loss.backward()?)?;
        Ok(loss)
    }

    /// `tdmpc.encoded_coef`'s term: the value loss (weight `value_coef`) of every Q at the
    /// encoded latents h(s_0 … s_{H−1}) against the same TD targets, and in episodic mode the
    /// termination loss (weight `termination_coef`) at h(s_1 … s_H), plain means over the steps
    /// (an encoding has no compounding error for ρ to discount). The gradient reaches the
    /// encoder, as Q's at h(s_0) does in TD-MPC2: the encoder is what must tell a state before a
    /// fall from the others (with the encodings detached, a test's Q could not).
    /// `encoded` is h(s_0 … s_H), `[H + 1, B, latent]`.
    fn encoded_loss(
        &self,
        encoded: &Tensor,
        batch: &SubTrajectories,
        td_target: &Tensor,
        rng: &mut StdRng,
    ) -> cash_model::Result<Tensor> {
        let c = &self.config;
        let horizon = batch.actions.dims()[0];
        let states = encoded.narrow(0, 0, horizon)?;
        let value = self.value_loss(&states, &batch.actions, td_target, rng, |l| {
            Ok(batch.masked(l)?.mean_all()?)
        })?;
        let mut loss = (value * c.value_coef)?;
        if let Some(logits) = self
            .model
            .termination_logit(&encoded.narrow(0, 1, horizon)?)?
        {
            let termination = batch.termination_loss(&logits)?;
            loss = (loss + (termination * c.termination_coef)?)?;
        }
        Ok(loss)
    }

    /// The value loss: `reduce` of each Q's per-element loss at (`zs`, `actions`) against
    /// `td_target` (ρ-weighted on the unrolled latents, a plain mean on the encoded ones),
    /// averaged over the ensemble.
    fn value_loss(
        &self,
        zs: &Tensor,
        actions: &Tensor,
        td_target: &Tensor,
        rng: &mut StdRng,
        reduce: impl Fn(Tensor) -> cash_model::Result<Tensor>,
    ) -> cash_model::Result<Tensor> {
        let h = self.model.two_hot();
        let mut losses = Vec::with_capacity(self.model.shape.config.num_q);
        for q in self.model.q_logits(zs, actions, false, Some(rng))? {
            losses.push(reduce(h.loss(&q, td_target)?)?);
        }
        Ok(Tensor::stack(&losses, 0)?.mean_all()?)
    }

    /// `[ρ^0, …, ρ^{n−1}]`, the weights of the losses over a sub-trajectory.
    fn rho_weights(&self, n: usize) -> cash_model::Result<Tensor> {
        let rho: Vec<f32> = (0..n)
            .map(|t| self.config.rho.powi(t as i32) as f32)
            .collect();
        Ok(Tensor::from_vec(rho, n, &Device::Cpu)?)
    }
}

/// Binary cross-entropy of `logits` against 0/1 `targets`, element by element, in the stable
/// form `max(x, 0) − x·y + ln(1 + e^−|x|)`.
fn bce_with_logits(logits: &Tensor, targets: &Tensor) -> cash_model::Result<Tensor> {
    let softplus = (logits.abs()?.neg()?.exp()? + 1.0)?.log()?;
    Ok(((logits.relu()? - (logits * targets)?)? + softplus)?)
}

#[cfg(test)]
mod tests;
