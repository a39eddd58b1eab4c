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
use cash_proto::config::TdmpcConfig;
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
        let critic_opt = model
            .renorm_critic()
            .then(|| {
                Ok::<_, cash_model::ModelError>(
                    Adam::new(model.renorm_critic_vars(), config.critic_lr)?
                        .with_beta1(config.critic_beta1),
                )
            })
            .transpose()?;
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
        //    others the consistency targets.
        let k = c.critic_steps.min(horizon);
        let encoded_states = Tensor::cat(
            &[
                &latents[0].detach().unsqueeze(0)?,
                &next_z.narrow(0, 0, k - 1)?,
            ],
            0,
        )?;
        if renorm {
            let next = (
                &bootstrap_z.narrow(0, 0, k)?,
                &next_pi.action.narrow(0, 0, k)?,
            );
            let loss = self.renorm_critic_update(window, &encoded_states, next, rng)?;
            value_loss = scalar(&loss)?;
        }

        // 4. Policy on detached latents, maximising scaled Q + entropy: TD-MPC2's on the unrolled
        //    latents z_0 … z_H, ρ-weighted; beside a renormalised critic on the encodings it
        //    learns on, a plain mean (an encoding has no compounding error for ρ to discount).
        let policy_loss = if renorm {
            let first = batch.first(k)?;
            let weights = Tensor::ones(k, cash_model::DType::F32, &Device::Cpu)?;
            self.policy_loss(
                &encoded_states,
                &weights,
                &first.actions,
                first.valid.as_ref(),
                rng,
            )?
        } else {
            let zs = Tensor::stack(&latents.iter().map(Tensor::detach).collect::<Vec<_>>(), 0)?;
            let weights = self.rho_weights(horizon + 1)?;
            self.policy_loss(&zs, &weights, &batch.actions, batch.valid.as_ref(), rng)?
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
    /// over the steps that have a replay action `actions` (`[H, B, act]`;
    /// `tdmpc.behaviour_coef`); the padding that `valid` marks is left out of both.
    pub fn policy_loss(
        &mut self,
        zs: &Tensor,
        weights: &Tensor,
        actions: &Tensor,
        valid: Option<&Tensor>,
        rng: &mut StdRng,
    ) -> cash_model::Result<Tensor> {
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
        let apart = (pi.action.narrow(0, 0, steps)? - actions)?
            .sqr()?
            .sum_keepdim(D::Minus1)?;
        let apart = masked(apart, valid)?.mean((1, 2))?;
        let behaviour = (apart * self.rho_weights(steps)?)?.mean_all()?;
        Ok((loss + (behaviour * coef)?)?)
    }

    /// One step of the renormalised critic (`tdmpc.critic = "batch_renorm"`), CrossQ's update
    /// on TD-MPC's latent: every Q by squared error at (h(s_t), a_t) for the window's first H
    /// steps (`states`, detached encodings) against the n-step targets whose bootstrap is the
    /// smaller of two random Qs at `next` = (h(s_{t+n}), π(h(s_{t+n}))), taken in the same
    /// training-mode pass; a plain mean over steps and the batch's real elements, then the mean
    /// over the Qs. No gradient clipping (CrossQ has none). Returns the loss.
    fn renorm_critic_update(
        &mut self,
        window: &SubTrajectories,
        states: &Tensor,
        next: (&Tensor, &Tensor),
        rng: &mut StdRng,
    ) -> cash_model::Result<Tensor> {
        let c = &self.config;
        let horizon = states.dims()[0];
        let pair = sample(rng, self.model.shape.config.num_q, 2);
        let which = [pair.index(0), pair.index(1)];
        let opt = self
            .critic_opt
            .as_mut()
            .expect("a renormalised critic has its optimiser");
        let actions = window.actions.narrow(0, 0, horizon)?;
        let (qs, next_min) =
            self.model
                .renorm_joint((states, &actions), next, opt.steps(), which)?;
        let target = n_step_targets(
            &window.rewards,
            &window.terminated,
            &next_min,
            c.discount,
            c.td_steps,
            horizon,
        )?;
        let valid = window
            .valid
            .as_ref()
            .map(|v| v.narrow(0, 0, horizon))
            .transpose()?;
        let mut losses = Vec::with_capacity(qs.len());
        for q in &qs {
            losses.push(masked((q - &target)?.sqr()?, valid.as_ref())?.mean_all()?);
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
mod tests {
    use super::*;
    use cash_model::tdmpc::TdmpcShape;
    use cash_proto::config::TdmpcFormulation;
    use rand::{Rng, SeedableRng};

    fn shape(formulation: TdmpcFormulation) -> TdmpcShape {
        TdmpcShape {
            obs_dim: 5,
            act_dim: 2,
            config: TdmpcConfig {
                formulation,
                latent_dim: 16,
                enc_dim: 32,
                mlp_dim: 32,
                bins: 21,
                ..TdmpcConfig::cpu()
            },
        }
    }

    /// A batch from a fixed linear system: s' = 0.9 s + B a, r = −|s|² (learnable, not trivial).
    fn batch(rng: &mut StdRng, horizon: usize, b: usize) -> SubTrajectories {
        let (o, a) = (5, 2);
        let mut obs = vec![0.0f32; (horizon + 1) * b * o];
        let mut actions = vec![0.0f32; horizon * b * a];
        let mut rewards = vec![0.0f32; horizon * b];
        for i in 0..b {
            let mut s: Vec<f32> = (0..o).map(|_| rng.random_range(-1.0..1.0)).collect();
            for t in 0..=horizon {
                obs[(t * b + i) * o..(t * b + i + 1) * o].copy_from_slice(&s);
                if t == horizon {
                    break;
                }
                let act: Vec<f32> = (0..a).map(|_| rng.random_range(-1.0..1.0)).collect();
                actions[(t * b + i) * a..(t * b + i + 1) * a].copy_from_slice(&act);
                rewards[t * b + i] = -s.iter().map(|x| x * x).sum::<f32>();
                s = s
                    .iter()
                    .enumerate()
                    .map(|(k, x)| 0.9 * x + 0.3 * act[k % a])
                    .collect();
            }
        }
        let d = &Device::Cpu;
        SubTrajectories {
            obs: Tensor::from_vec(obs, (horizon + 1, b, o), d).unwrap(),
            actions: Tensor::from_vec(actions, (horizon, b, a), d).unwrap(),
            rewards: Tensor::from_vec(rewards, (horizon, b, 1), d).unwrap(),
            terminated: Tensor::zeros((horizon, b, 1), cash_model::DType::F32, d).unwrap(),
            valid: None,
        }
    }

    fn episodic(shape: &TdmpcShape) -> TdmpcShape {
        let mut s = shape.clone();
        s.config.episodic = Some(true);
        s
    }

    /// [`batch`] where step t terminates exactly when s_{t+1}'s first value exceeds 0.3: a rule of
    /// the next state, which the head sees through the predicted next latent.
    fn terminating_batch(rng: &mut StdRng, horizon: usize, b: usize) -> SubTrajectories {
        let mut data = batch(rng, horizon, b);
        let first = data
            .obs
            .narrow(0, 1, horizon)
            .unwrap()
            .narrow(2, 0, 1)
            .unwrap();
        data.terminated = first
            .gt(0.3)
            .unwrap()
            .to_dtype(cash_model::DType::F32)
            .unwrap();
        data
    }

    #[test]
    fn the_termination_head_learns_a_known_rule_from_data() {
        let mut rng = StdRng::seed_from_u64(4);
        let shape = episodic(&shape(TdmpcFormulation::TdMpc2));
        let model = WorldModel::new(&shape, 5, &Device::Cpu).unwrap();
        let mut learner = Tdmpc::new(model, &shape.config).unwrap();
        let mut first_loss = None;
        for _ in 0..400 {
            let data = terminating_batch(&mut rng, 3, 64);
            let stats = learner.update(&data, &mut rng).unwrap();
            first_loss.get_or_insert(stats.termination);
        }
        // Fresh data: the head's calls on the encoded next states against the rule.
        let data = terminating_batch(&mut rng, 3, 256);
        let z = learner
            .model
            .encode(&data.obs.narrow(0, 1, 3).unwrap())
            .unwrap();
        let logits = learner.model.termination_logit(&z).unwrap().unwrap();
        let called = logits
            .gt(0.0)
            .unwrap()
            .to_dtype(cash_model::DType::F32)
            .unwrap();
        let wrong = (called - &data.terminated)
            .unwrap()
            .abs()
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let rate = data
            .terminated
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((0.15..0.5).contains(&rate), "both classes present: {rate}");
        assert!(wrong < 0.05, "{:.1} % of calls wrong", wrong * 100.0);
        assert!(first_loss.unwrap() > 0.5, "it started untrained");
    }

    #[test]
    fn a_checkpoint_from_before_the_head_is_refused_by_name() {
        let base = shape(TdmpcFormulation::TdMpc2);
        let old = Tdmpc::new(
            WorldModel::new(&base, 1, &Device::Cpu).unwrap(),
            &base.config,
        )
        .unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("old.safetensors");
        cash_model::checkpoint::save(&path, &old.state_tensors().unwrap(), &serde_json::json!({}))
            .unwrap();
        let ckpt = cash_model::checkpoint::load(&path).unwrap();
        let new_shape = episodic(&base);
        let mut new = Tdmpc::new(
            WorldModel::new(&new_shape, 1, &Device::Cpu).unwrap(),
            &new_shape.config,
        )
        .unwrap();
        let e = new
            .restore(&ckpt, old.optimizer_steps())
            .unwrap_err()
            .to_string();
        assert!(e.contains("termination"), "{e}");
    }

    #[test]
    fn every_parameter_receives_a_gradient() {
        for formulation in [TdmpcFormulation::TdMpc2, TdmpcFormulation::TdMpc] {
            let mut rng = StdRng::seed_from_u64(1);
            let model = WorldModel::new(&shape(formulation), 3, &Device::Cpu).unwrap();
            let mut learner = Tdmpc::new(model, &TdmpcConfig::cpu()).unwrap();
            // TD-MPC2's zero-initialised heads pass no gradient back until their first step.
            let data = batch(&mut rng, 3, 16);
            learner.update(&data, &mut rng).unwrap();
            // The model's losses reach the encoder, dynamics, reward and Qs; the policy loss the policy.
            let z = learner.model.encode(&data.obs.get(0).unwrap()).unwrap();
            let a = data.actions.get(0).unwrap();
            let h = learner.model.two_hot();
            let mut loss = (learner
                .model
                .next(&z, &a)
                .unwrap()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap()
                + h.loss(
                    &learner.model.reward_logits(&z, &a).unwrap(),
                    &data.rewards.get(0).unwrap(),
                )
                .unwrap()
                .mean_all()
                .unwrap())
            .unwrap();
            for q in learner.model.q_logits(&z, &a, false, None).unwrap() {
                loss = (loss + q.sqr().unwrap().mean_all().unwrap()).unwrap();
            }
            let model_grads = loss.backward().unwrap();
            let policy_grads = learner
                .policy_loss(
                    &z.detach().unsqueeze(0).unwrap(),
                    &Tensor::ones(1, cash_model::DType::F32, &Device::Cpu).unwrap(),
                    &data.actions.narrow(0, 0, 1).unwrap(),
                    None,
                    &mut rng,
                )
                .unwrap()
                .backward()
                .unwrap();
            let policy_ids: Vec<_> = learner.model.policy_vars().iter().map(|v| v.id()).collect();
            for (name, var) in learner.model.named_vars() {
                let grads = if policy_ids.contains(&var.id()) {
                    &policy_grads
                } else {
                    &model_grads
                };
                let g = grads
                    .get(var.as_tensor())
                    .unwrap_or_else(|| panic!("{formulation:?}: {name} has no gradient"));
                let norm = g
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(norm > 0.0, "{formulation:?}: {name} has a zero gradient");
            }
        }
    }

    #[test]
    fn the_behaviour_term_pulls_the_policy_to_the_replay_s_actions() {
        // The replay's actions are one fixed action everywhere; with the behaviour term the
        // policy's mean goes to it, without it the policy follows Q alone and stays away.
        let target = [0.5f32, -0.3];
        let distance_after = |coef: f64| {
            let mut rng = StdRng::seed_from_u64(11);
            let s = shape(TdmpcFormulation::TdMpc2);
            let config = TdmpcConfig {
                behaviour_coef: coef,
                ..s.config.clone()
            };
            let model = WorldModel::new(&s, 3, &Device::Cpu).unwrap();
            let mut learner = Tdmpc::new(model, &config).unwrap();
            let mut data = batch(&mut rng, 3, 64);
            data.actions =
                Tensor::from_vec(target.repeat(3 * 64), (3, 64, 2), &Device::Cpu).unwrap();
            for _ in 0..150 {
                learner.update(&data, &mut rng).unwrap();
            }
            let z = learner.model.encode(&data.obs.get(0).unwrap()).unwrap();
            let mean = learner.model.pi_mean(&z).unwrap();
            let want = Tensor::from_vec(target.repeat(64), (64, 2), &Device::Cpu).unwrap();
            (mean - want)
                .unwrap()
                .sqr()
                .unwrap()
                .sum(1)
                .unwrap()
                .sqrt()
                .unwrap()
                .mean_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let (with, without) = (distance_after(10.0), distance_after(0.0));
        assert!(with < 0.1, "with the term: {with}");
        assert!(without > 3.0 * with, "without it: {without}, with: {with}");
    }

    /// Sub-trajectories of fresh random states (nothing to predict from one step to the next),
    /// the step index written into the last observation value, every one ending in a fall at
    /// its last step: reward 1 before it, −5 on it. As in a replay where windows never cross an
    /// episode's end, the states just before a fall occur only after a window's first step.
    fn falling_batch(rng: &mut StdRng, horizon: usize, b: usize) -> SubTrajectories {
        let (o, a) = (5, 2);
        let obs: Vec<f32> = (0..=horizon)
            .flat_map(|t| (0..b).map(move |_| t))
            .flat_map(|t| {
                let mut s: Vec<f32> = (0..o - 1).map(|_| rng.random_range(-1.0..1.0)).collect();
                s.push(t as f32);
                s
            })
            .collect();
        let actions: Vec<f32> = (0..horizon * b * a)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let d = &Device::Cpu;
        // `at` on the last step, `before` on the others, for every sub-trajectory.
        let per_step = |at: f32, before: f32| {
            let column: Vec<f32> = (1..=horizon)
                .map(|t| if t == horizon { at } else { before })
                .collect();
            Tensor::from_vec(column, (horizon, 1, 1), d)
                .and_then(|t| t.broadcast_as((horizon, b, 1))?.contiguous())
                .unwrap()
        };
        SubTrajectories {
            obs: Tensor::from_vec(obs, (horizon + 1, b, o), d).unwrap(),
            actions: Tensor::from_vec(actions, (horizon, b, a), d).unwrap(),
            rewards: per_step(-5.0, 1.0),
            terminated: per_step(1.0, 0.0),
            valid: None,
        }
    }

    #[test]
    fn the_encoded_term_teaches_q_the_states_before_a_fall() {
        // Q's mean error at the encoded state of the fall's own step (TD target −5), after the
        // same updates with and without `encoded_coef`.
        let error_after = |coef: f64| {
            let mut rng = StdRng::seed_from_u64(12);
            let s = episodic(&shape(TdmpcFormulation::TdMpc2));
            let config = TdmpcConfig {
                encoded_coef: coef,
                lr: 3e-3,
                ..s.config.clone()
            };
            let model = WorldModel::new(&s, 3, &Device::Cpu).unwrap();
            let mut learner = Tdmpc::new(model, &config).unwrap();
            for _ in 0..400 {
                let data = falling_batch(&mut rng, 3, 64);
                learner.update(&data, &mut rng).unwrap();
            }
            let data = falling_batch(&mut rng, 3, 256);
            let z = learner.model.encode(&data.obs.get(2).unwrap()).unwrap();
            let q = learner
                .model
                .q_mean(&z, &data.actions.get(2).unwrap())
                .unwrap();
            let error = (q + 5.0).unwrap().abs().unwrap().mean_all().unwrap();
            error.to_scalar::<f32>().unwrap()
        };
        let (with, without) = (error_after(1.0), error_after(0.0));
        // Without the term Q reads the states before a fall like any other (~3, climbing toward
        // the never-falling value) as Walker2d's Q did; with it, −5 (seen: 0.02 and 5.8 apart).
        assert!(with < 0.5, "with the term: {with}");
        assert!(without > 2.0, "without it: {without}, with: {with}");
    }

    /// [`batch`] (`[H + 1, B, 5]` observations, 2-d actions) where window b ends early after
    /// `len(b)` steps, terminal there, and its padding is filled with `fill`; `masked` false
    /// leaves out the mask, as if the padding were real steps.
    fn ending_early(
        data: &SubTrajectories,
        len: impl Fn(usize) -> usize,
        fill: f32,
        masked: bool,
    ) -> SubTrajectories {
        let values = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
        let (mut obs, mut actions) = (values(&data.obs), values(&data.actions));
        let (mut rewards, mut terminated) = (values(&data.rewards), values(&data.terminated));
        let (h, b) = (data.actions.dims()[0], data.actions.dims()[1]);
        let mut valid = vec![1.0f32; h * b];
        for w in 0..b {
            let len = len(w);
            terminated[(len - 1) * b + w] = 1.0;
            for t in len..h {
                valid[t * b + w] = 0.0;
                rewards[t * b + w] = fill;
                terminated[t * b + w] = 1.0;
                actions[(t * b + w) * 2..(t * b + w + 1) * 2].fill(fill);
                obs[((t + 1) * b + w) * 5..((t + 1) * b + w + 1) * 5].fill(fill);
            }
        }
        let d = &Device::Cpu;
        SubTrajectories {
            obs: Tensor::from_vec(obs, data.obs.dims(), d).unwrap(),
            actions: Tensor::from_vec(actions, data.actions.dims(), d).unwrap(),
            rewards: Tensor::from_vec(rewards, data.rewards.dims(), d).unwrap(),
            terminated: Tensor::from_vec(terminated, data.terminated.dims(), d).unwrap(),
            valid: masked.then(|| Tensor::from_vec(valid, (h, b, 1), d).unwrap()),
        }
    }

    #[test]
    fn the_padding_after_an_early_end_reaches_no_loss_and_no_gradient() {
        // Windows end after 1, 2 or 3 steps; two batches differ only in their padding's values.
        // Every loss and every learnt tensor (networks, optimiser moments, Q scale) must come
        // out bit-identical; without the mask the padding would change them.
        let s = episodic(&shape(TdmpcFormulation::TdMpc2));
        let config = TdmpcConfig {
            encoded_coef: 1.0,
            behaviour_coef: 1.0,
            ..s.config.clone()
        };
        let data = batch(&mut StdRng::seed_from_u64(12), 3, 48);
        let run = |fill: f32, masked: bool| {
            let model = WorldModel::new(&s, 7, &Device::Cpu).unwrap();
            let mut learner = Tdmpc::new(model, &config).unwrap();
            let data = ending_early(&data, |w| 1 + w % 3, fill, masked);
            let mut rng = StdRng::seed_from_u64(13);
            let stats: Vec<[f32; 5]> = (0..4)
                .map(|_| {
                    let st = learner.update(&data, &mut rng).unwrap();
                    [
                        st.consistency,
                        st.reward,
                        st.value,
                        st.policy,
                        st.termination,
                    ]
                })
                .collect();
            let state: Vec<Vec<f32>> = learner
                .state_tensors()
                .unwrap()
                .iter()
                .map(|(_, t)| t.flatten_all().unwrap().to_vec1().unwrap())
                .collect();
            (stats, state)
        };
        let (a, b) = (run(0.5, true), run(-3.0, true));
        assert_eq!(a.0, b.0, "the padding changed a loss");
        assert!(a.1 == b.1, "the padding changed a learnt tensor");
        let (c, d) = (run(0.5, false), run(-3.0, false));
        assert_ne!(c.0, d.0, "unmasked, the padding would count");
        assert_ne!(a.0, c.0, "the mask changes nothing");
    }

    /// [`shape`] with CrossQ's critic, 64 wide, and its two Qs.
    fn renormalised(shape: &TdmpcShape) -> TdmpcShape {
        let mut s = shape.clone();
        s.config.critic = cash_proto::config::TdmpcCritic::BatchRenorm;
        s.config.critic_dim = 64;
        s.config.num_q = 2;
        // Every step of the window, so that tests see the critic at each depth before a fall.
        s.config.critic_steps = 3;
        s
    }

    #[test]
    fn a_restored_checkpoint_continues_exactly() {
        let mut first_step_only = renormalised(&shape(TdmpcFormulation::TdMpc2));
        first_step_only.config.critic_steps = 1;
        for s in [
            shape(TdmpcFormulation::TdMpc2),
            renormalised(&shape(TdmpcFormulation::TdMpc2)),
            first_step_only,
        ] {
            let mut rng = StdRng::seed_from_u64(5);
            let config = TdmpcConfig {
                // Past the warm-up, so the renormalisation's corrections read the statistics.
                renorm_warmup: 3,
                ..s.config.clone()
            };
            let new = || {
                let model = WorldModel::new(&s, 6, &Device::Cpu).unwrap();
                Tdmpc::new(model, &config).unwrap()
            };
            let mut a = new();
            let data = batch(&mut rng, 3, 32);
            for _ in 0..5 {
                a.update(&data, &mut rng).unwrap();
            }
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("learner.safetensors");
            let meta = serde_json::json!({});
            cash_model::checkpoint::save(&path, &a.state_tensors().unwrap(), &meta).unwrap();
            let mut b = new();
            b.restore(
                &cash_model::checkpoint::load(&path).unwrap(),
                a.optimizer_steps(),
            )
            .unwrap();
            let (mut ra, mut rb) = (StdRng::seed_from_u64(9), StdRng::seed_from_u64(9));
            for _ in 0..3 {
                let (sa, sb) = (
                    a.update(&data, &mut ra).unwrap(),
                    b.update(&data, &mut rb).unwrap(),
                );
                assert_eq!(
                    (sa.consistency, sa.reward, sa.value, sa.policy),
                    (sb.consistency, sb.reward, sb.value, sb.policy),
                    "{:?}, {} steps",
                    s.config.critic,
                    s.config.critic_steps
                );
            }
            let mut names = vec!["q0.0.weight"];
            if a.model.renorm_critic() {
                names = vec!["q0.l0.weight", "q1.bn2.running_var", "adam.critic.m0"];
            }
            for name in names {
                let mut broken = cash_model::checkpoint::load(&path).unwrap();
                assert!(broken.tensors.remove(name).is_some(), "{name} is saved");
                let err = new().restore(&broken, a.optimizer_steps()).unwrap_err();
                assert!(err.to_string().contains(name), "{err}");
            }
        }
    }

    #[test]
    fn a_renormalised_critic_learns_the_values_before_a_fall() {
        // Windows of three steps whose states carry their step t; rewards 1, 2, −5 (so that the
        // model's reward loss makes the latent tell the steps apart: the critic's gradient does
        // not reach it) and the third step a fall, so the values are known: Q(s_2) = −5,
        // Q(s_1) = 2 + γ·(−5), Q(s_0) = 1 + γ·Q(s_1). Q(s_0) and Q(s_1) are reached only
        // through the critic's own bootstrap at (h(s_{t+1}), π), taken in its training pass.
        let mut rng = StdRng::seed_from_u64(12);
        let mut s = renormalised(&episodic(&shape(TdmpcFormulation::TdMpc2)));
        // Running statistics that follow within ~10 updates: at CrossQ's 0.01 they lag a critic
        // (and an encoder) that changes this fast on 400 updates, and inference mode reads them.
        s.config.renorm_momentum = 0.1;
        // The replay's actions are uniform and the value does not depend on them; the behaviour
        // term holds π inside them, so that the bootstrap reads Q where it was trained (a free
        // π finds the actions where an untrained Q extrapolates high).
        s.config.behaviour_coef = 10.0;
        let model = WorldModel::new(&s, 3, &Device::Cpu).unwrap();
        let mut learner = Tdmpc::new(model, &s.config).unwrap();
        let before: Vec<Vec<f32>> = learner
            .model
            .renorm_critic_vars()
            .iter()
            .map(|v| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
            .collect();
        let rewards = |b: usize| {
            let column = Tensor::new(&[1f32, 2.0, -5.0], &Device::Cpu).unwrap();
            column
                .reshape((3, 1, 1))
                .unwrap()
                .repeat((1, b, 1))
                .unwrap()
        };
        let falling = |rng: &mut StdRng, b: usize| SubTrajectories {
            rewards: rewards(b),
            ..falling_batch(rng, 3, b)
        };
        for _ in 0..800 {
            let stats = learner.update(&falling(&mut rng, 64), &mut rng).unwrap();
            assert!(stats.value.is_finite());
        }
        let after = learner.model.renorm_critic_vars();
        for (b, a) in before.iter().zip(&after) {
            let a: Vec<f32> = a.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            assert_ne!(b, &a, "every parameter of the critic is trained");
        }
        let gamma = s.config.discount as f32;
        let q1 = 2.0 + gamma * -5.0;
        let data = falling(&mut rng, 256);
        for (t, want) in [(2, -5.0), (1, q1), (0, 1.0 + gamma * q1)] {
            let z = learner.model.encode(&data.obs.get(t).unwrap()).unwrap();
            let q = learner
                .model
                .q_mean(&z, &data.actions.get(t).unwrap())
                .unwrap();
            let error = scalar(
                &(q - f64::from(want))
                    .unwrap()
                    .abs()
                    .unwrap()
                    .mean_all()
                    .unwrap(),
            )
            .unwrap();
            assert!(error < 0.5, "step {t}: Q is off by {error} from {want}");
        }
    }

    #[test]
    fn updates_fit_a_fixed_batch() {
        for formulation in [TdmpcFormulation::TdMpc2, TdmpcFormulation::TdMpc] {
            let mut rng = StdRng::seed_from_u64(2);
            let model = WorldModel::new(&shape(formulation), 4, &Device::Cpu).unwrap();
            let config = TdmpcConfig {
                lr: 3e-3,
                ..TdmpcConfig::cpu()
            };
            let mut learner = Tdmpc::new(model, &config).unwrap();
            let data = batch(&mut rng, 3, 64);
            let first = learner.update(&data, &mut rng).unwrap();
            let mut last = first;
            for _ in 0..150 {
                last = learner.update(&data, &mut rng).unwrap();
            }
            assert!(
                last.reward < 0.5 * first.reward && last.consistency.is_finite(),
                "{formulation:?}: reward loss {} → {}",
                first.reward,
                last.reward
            );
        }
    }

    /// `[T, B, 1]` from rows of `B` values per step.
    fn steps(rows: &[&[f32]]) -> Tensor {
        let b = rows[0].len();
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.to_vec()).collect();
        Tensor::from_vec(flat, (rows.len(), b, 1), &Device::Cpu).unwrap()
    }

    #[test]
    fn n_step_targets_sum_the_window_s_rewards_until_a_termination_then_bootstrap() {
        // H = 2, n = 3: windows of 4 steps. Element 0 runs on; element 1 ends at step 1.
        let rewards = steps(&[&[1.0, 1.0], &[2.0, 2.0], &[4.0, 5.0], &[8.0, 9.0]]);
        let terminated = steps(&[&[0.0, 0.0], &[0.0, 1.0], &[0.0, 0.0], &[0.0, 0.0]]);
        // V_2 and V_3: the values at s_3 and s_4.
        let bootstrap = steps(&[&[10.0, 20.0], &[30.0, 40.0]]);
        let g = 0.5f64;
        let got = n_step_targets(&rewards, &terminated, &bootstrap, g, 3, 2).unwrap();
        let got: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
        let want = [
            // t = 0: r0 + γ r1 + γ² r2 + γ³ V_2.
            1.0 + 0.5 * 2.0 + 0.25 * 4.0 + 0.125 * 10.0,
            // Element 1 ends at step 1: r0 + γ r1, nothing after.
            1.0 + 0.5 * 2.0,
            // t = 1: r1 + γ r2 + γ² r3 + γ³ V_3.
            2.0 + 0.5 * 4.0 + 0.25 * 8.0 + 0.125 * 30.0,
            2.0,
        ];
        for (got, want) in got.iter().zip(want) {
            assert!((got - want).abs() < 1e-6, "{got} against {want}");
        }
    }

    #[test]
    fn one_step_targets_are_td_mpc2_s_bit_for_bit() {
        let mut rng = StdRng::seed_from_u64(3);
        let d = &Device::Cpu;
        let r = standard_normal(&mut rng, &[3, 8, 1]).unwrap();
        let v = standard_normal(&mut rng, &[3, 8, 1]).unwrap();
        let flags: Vec<f32> = (0..24).map(|i| f32::from(i % 5 == 0)).collect();
        let done = Tensor::from_vec(flags, (3, 8, 1), d).unwrap();
        let td_mpc2 = (&r
            + ((1.0 - &done).unwrap() * &v)
                .unwrap()
                .affine(0.99, 0.0)
                .unwrap())
        .unwrap();
        let ours = n_step_targets(&r, &done, &v, 0.99, 1, 3).unwrap();
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|x| x.to_bits()).collect()
        };
        assert_eq!(bits(&ours), bits(&td_mpc2));
    }

    #[test]
    fn the_steps_after_the_horizon_reach_only_the_value_s_targets() {
        // td_steps = 2: windows of H + 1 = 4 steps. Two windows that differ only in the reward of
        // their last step: the model's losses read the first 3 steps and are equal; the targets of
        // step 2 read the last reward, so the Qs learn differently.
        let config = TdmpcConfig {
            td_steps: 2,
            ..TdmpcConfig::cpu()
        };
        let run = |last_reward: f32| {
            let model = WorldModel::new(&shape(TdmpcFormulation::TdMpc2), 6, &Device::Cpu).unwrap();
            let mut learner = Tdmpc::new(model, &config).unwrap();
            assert_eq!(learner.window_steps(), 4);
            let mut data = batch(&mut StdRng::seed_from_u64(7), 4, 16);
            let mut rewards: Vec<f32> = data.rewards.flatten_all().unwrap().to_vec1().unwrap();
            rewards[3 * 16..].fill(last_reward);
            data.rewards = Tensor::from_vec(rewards, (4, 16, 1), &Device::Cpu).unwrap();
            let stats = learner
                .update(&data, &mut StdRng::seed_from_u64(8))
                .unwrap();
            let q: Vec<Vec<f32>> = learner
                .state_tensors()
                .unwrap()
                .iter()
                .filter(|(name, _)| name.starts_with("q0."))
                .map(|(_, t)| t.flatten_all().unwrap().to_vec1().unwrap())
                .collect();
            assert!(!q.is_empty());
            (stats, q)
        };
        let ((a, qa), (b, qb)) = (run(-1.0), run(5.0));
        // (The Qs' last layers start at zero, TD-MPC2's init, so a first value loss is the same
        // for any target; its gradient is not.)
        assert_eq!(
            (a.consistency, a.reward, a.value),
            (b.consistency, b.reward, b.value)
        );
        assert!(qa != qb, "the extra step's reward reached no target");
    }
}
