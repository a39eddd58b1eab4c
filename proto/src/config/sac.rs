//! `[sac]`: Soft Actor-Critic's settings, and CrossQ's (its critic variant).

use serde::{Deserialize, Serialize};

use super::check;

/// Soft Actor-Critic hyperparameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    /// Hidden layer widths of the policy and of each Q network.
    pub hidden: Vec<usize>,
    /// Adam learning rate of the policy.
    pub policy_lr: f64,
    /// Adam learning rate of the twin Q networks.
    pub q_lr: f64,
    /// Adam learning rate of log α.
    pub alpha_lr: f64,
    /// Discount factor γ.
    pub gamma: f64,
    /// Polyak rate τ of the target Q networks.
    pub tau: f64,
    /// Initial temperature α.
    pub init_alpha: f64,
    /// Target entropy; `None` (field omitted) means −action_dim.
    pub target_entropy: Option<f64>,
    /// Lower bound of the policy's log standard deviation.
    pub log_std_min: f64,
    /// Upper bound of the policy's log standard deviation.
    pub log_std_max: f64,
    /// How the critics are made and their targets taken: `"target_network"` (default, SAC:
    /// MLPs with Polyak-averaged copies, `tau`) or `"batch_renorm"` (CrossQ: Batch
    /// Renormalization before every linear layer, no target copies; the targets come from one
    /// training-mode pass over (s, a) and (s′, a′) together, so both share batch statistics).
    pub critic: SacCritic,
    /// Hidden widths of each Q network; omitted: `hidden` (CrossQ widens them to 2048).
    pub critic_hidden: Option<Vec<usize>>,
    /// β₁ of every Adam of SAC (CrossQ: 0.5; the usual 0.9 by default).
    pub adam_beta1: f64,
    /// The policy and α are updated once per this many critic updates (CrossQ: 3).
    pub policy_delay: u64,
    /// `batch_renorm` critics: rate at which the running statistics follow the batch's.
    pub renorm_momentum: f64,
    /// `batch_renorm` critics: added to the variance before its square root.
    pub renorm_eps: f64,
    /// `batch_renorm` critics: critic updates of plain batch normalisation before the
    /// renormalisation's corrections start (CrossQ: 100 000).
    pub renorm_warmup: u64,
}

/// The critic of SAC (see [`SacConfig::critic`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SacCritic {
    /// Twin MLPs with Polyak-averaged target copies (SAC).
    TargetNetwork,
    /// Twin Batch-Renormalized MLPs without target copies (CrossQ).
    BatchRenorm,
}

impl SacConfig {
    /// Hidden widths of each Q network.
    pub fn critic_widths(&self) -> &[usize] {
        self.critic_hidden.as_deref().unwrap_or(&self.hidden)
    }
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            hidden: vec![256, 256],
            policy_lr: 3e-4,
            q_lr: 1e-3,
            alpha_lr: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            init_alpha: 1.0,
            target_entropy: None,
            log_std_min: -5.0,
            log_std_max: 2.0,
            critic: SacCritic::TargetNetwork,
            critic_hidden: None,
            adam_beta1: 0.9,
            policy_delay: 1,
            renorm_momentum: 0.01,
            renorm_eps: 1e-3,
            renorm_warmup: 100_000,
        }
    }
}

impl SacConfig {
    /// Checks ranges; `(field, message)` on the first bad one.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let unit = |x: f64| x > 0.0 && x < 1.0;
        let s = self;
        check(
            !s.hidden.is_empty() && s.hidden.iter().all(|&h| h >= 1),
            "sac.hidden",
            "must list at least one width, each ≥ 1",
        )?;
        for (field, lr) in [
            ("sac.policy_lr", s.policy_lr),
            ("sac.q_lr", s.q_lr),
            ("sac.alpha_lr", s.alpha_lr),
        ] {
            check(
                lr.is_finite() && lr > 0.0,
                field,
                "must be a positive number",
            )?;
        }
        check(unit(s.gamma), "sac.gamma", "must lie in (0, 1)")?;
        check(s.tau > 0.0 && s.tau <= 1.0, "sac.tau", "must lie in (0, 1]")?;
        check(
            s.init_alpha.is_finite() && s.init_alpha > 0.0,
            "sac.init_alpha",
            "must be a positive number",
        )?;
        check(
            s.target_entropy.is_none_or(f64::is_finite),
            "sac.target_entropy",
            "must be a finite number",
        )?;
        check(
            s.log_std_min.is_finite() && s.log_std_max.is_finite() && s.log_std_min < s.log_std_max,
            "sac.log_std_min",
            "must be finite and below sac.log_std_max",
        )?;
        check(
            s.critic_hidden
                .as_ref()
                .is_none_or(|h| !h.is_empty() && h.iter().all(|&w| w >= 1)),
            "sac.critic_hidden",
            "must list at least one width, each ≥ 1",
        )?;
        check(
            (0.0..1.0).contains(&s.adam_beta1),
            "sac.adam_beta1",
            "must lie in [0, 1)",
        )?;
        check(s.policy_delay >= 1, "sac.policy_delay", "must be ≥ 1")?;
        check(
            s.renorm_momentum > 0.0 && s.renorm_momentum <= 1.0,
            "sac.renorm_momentum",
            "must lie in (0, 1]",
        )?;
        check(
            s.renorm_eps.is_finite() && s.renorm_eps > 0.0,
            "sac.renorm_eps",
            "must be a positive number",
        )?;
        Ok(())
    }
}
