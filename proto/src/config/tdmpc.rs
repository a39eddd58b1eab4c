//! TD-MPC's settings: the world model's shapes and its training. Two presets, chosen by
//! `[tdmpc] preset`: [`TdmpcConfig::paper`] (TD-MPC2's official 5 M-parameter model and training,
//! shared/notes/anchors.md) and [`TdmpcConfig::cpu`] (the default, sized for a 2-core machine).
//! Fields written in the section override the preset's values.

use serde::{Deserialize, Serialize};

use super::preset::{self, Preset};

/// The longest n-step target `tdmpc.td_steps` takes: each step lengthens every sampled window.
const MAX_TD_STEPS: usize = 16;

/// Which paper's world model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TdmpcFormulation {
    /// TD-MPC2: SimNorm latents, LayerNorm + Mish, two-hot symlog reward and value, Q dropout.
    #[serde(rename = "tdmpc2")]
    TdMpc2,
    /// TD-MPC: ELU MLPs, unnormalised latents, reward and value by squared error.
    #[serde(rename = "tdmpc")]
    TdMpc,
}

/// How TD-MPC's Qs are made and trained (see [`TdmpcConfig::critic`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TdmpcCritic {
    /// TD-MPC2's: an ensemble of `num_q` Qs on the unrolled latents, Polyak-averaged targets.
    Ensemble,
    /// CrossQ's: `num_q` Batch-Renormalized scalar Qs on the encoded latents, no targets.
    BatchRenorm,
}

/// Which replay actions the behaviour term imitates (see [`TdmpcConfig::behaviour_on`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BehaviourOn {
    /// Every executed action: the planner's, and in actor mode `cash` the cached policies'.
    Executed,
    /// Only the actions that a cached policy chose (actor mode `cash`; the transitions' `cached`
    /// flag); none in any other mode.
    Cached,
}

/// The world model and how it trains (learner algorithm `tdmpc`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TdmpcConfig {
    /// `"cpu"` (default) or `"paper"`: the values of the fields not written.
    pub preset: Preset,
    /// `"tdmpc2"` (default) or `"tdmpc"`.
    pub formulation: TdmpcFormulation,
    /// Latent length (a multiple of `simnorm_dim`).
    pub latent_dim: usize,
    /// Encoder hidden width.
    pub enc_dim: usize,
    /// Encoder layers, output included (≥ 2).
    pub enc_layers: usize,
    /// Hidden width of dynamics, reward, policy and Q networks (two hidden layers each).
    pub mlp_dim: usize,
    /// SimNorm group size.
    pub simnorm_dim: usize,
    /// Q networks in the ensemble (two of them, drawn at random, form each target).
    pub num_q: usize,
    /// Dropout on each Q's first layer.
    pub dropout: f64,
    /// Two-hot bins of reward and value (TD-MPC2; `tdmpc` uses 1).
    pub bins: usize,
    /// Lowest bin, symlog space.
    pub vmin: f64,
    /// Highest bin, symlog space.
    pub vmax: f64,
    /// Lower bound of the policy's log standard deviation.
    pub log_std_min: f64,
    /// Upper bound of the policy's log standard deviation.
    pub log_std_max: f64,
    /// Horizon H: the length of the sub-trajectories the model is trained on and the number of
    /// steps MPPI plans over (the planner reads this field; `[planner]` has no horizon).
    pub horizon: usize,
    /// ρ: weight ρ^t of the losses at step t of a sub-trajectory.
    pub rho: f64,
    /// Adam learning rate.
    pub lr: f64,
    /// The encoder's learning rate is `lr · enc_lr_scale`.
    pub enc_lr_scale: f64,
    /// Global-norm gradient clipping.
    pub grad_clip_norm: f64,
    /// Polyak rate of the target Qs.
    pub tau: f64,
    /// Discount γ.
    pub discount: f64,
    /// Weight of the latent consistency loss.
    pub consistency_coef: f64,
    /// Weight of the reward loss.
    pub reward_coef: f64,
    /// Weight of the value loss.
    pub value_coef: f64,
    /// Weight of the policy's entropy bonus.
    pub entropy_coef: f64,
    /// Episodic mode, TD-MPC2's `episodic`: a termination head predicts from z' whether the
    /// episode ends there (trained by binary cross-entropy), and planning adds no reward or value
    /// past a predicted termination. Unset in a file: on for tasks whose episodes end at a fall
    /// (Walker2d-v5, Humanoid-v5), off for the others; the resolved config records the value.
    pub episodic: Option<bool>,
    /// Weight of the termination loss (TD-MPC2: 1); read only in episodic mode.
    pub termination_coef: f64,
    /// Weight of a behaviour term in the policy's loss: the ρ-weighted mean over the
    /// sub-trajectory of ‖π(z_t) − a_t‖², a_t the replay's action (the planner's, as executed).
    /// After TD-M(PC)² (Lin et al. 2025): the TD targets and the planner's terminal value take Q
    /// at the policy prior's actions, but the data come from the planner, so where π strays from
    /// what the planner did Q is read where it was never trained, and overestimates. TD-M(PC)²
    /// measures π against the planner's own mean and std, which our transitions do not carry;
    /// the executed action is one draw from that distribution, and its squared distance has the
    /// same gradient in expectation (its "bc_sac" form). 0 (default): TD-MPC2's policy loss.
    pub behaviour_coef: f64,
    /// Which of the replay's actions the behaviour term imitates: `"executed"` (default), all
    /// of them, or `"cached"`, only those a cached policy chose in actor mode `cash`, so that the
    /// online policy is taught what the cache did and nothing of its own planner's actions
    /// (whose imitation is TD-M(PC)²'s regulariser, a different question). With `"cached"` the
    /// term is the mean over all steps with the others' distances zeroed: its weight grows with
    /// the share of the replay that the cache acted, and vanishes when the cache stops acting.
    pub behaviour_on: BehaviourOn,
    /// Weight of the value and termination losses repeated on the encoded latents h(s_t) of
    /// every step of a sub-trajectory, beside TD-MPC2's on the unrolled latents z_t; their
    /// gradient reaches the encoder, which must tell a state before a fall from the others.
    /// Why: a sub-trajectory never crosses an episode's end, so the last two transitions before
    /// a fall are never a sub-trajectory's first step, and Q is trained at their encodings
    /// nowhere, yet the previous step's TD target and the planner read Q there.
    /// 0 (default): TD-MPC2's losses.
    pub encoded_coef: f64,
    /// Sub-trajectories may end early at a termination: a terminal transition may sit at any
    /// position of a window, and the steps after it (padding) count in no loss. TD-MPC2's sampler
    /// (as ours when false) takes only whole windows of one episode, so a fall is always the
    /// *last* step of its one window: the termination head learns it only at unroll depth H and
    /// the value only at the latent unrolled H − 1 times, while the planner reads both after one
    /// step. With this on, each fall is in H windows, once at every depth. false (default):
    /// TD-MPC2's windows.
    pub windows_end_at_terminations: bool,
    /// n of the value's TD targets: each of the H steps' target sums n rewards of its window
    /// before the target Q, G_t = Σ_{k<n} γ^k·r_{t+k} + γ^n·Q̄(h(s_{t+n}), π), each term counted
    /// only while no earlier step of the n ended the episode; the windows are sampled n − 1
    /// transitions longer for it. Why: a fall's zero value reaches the states n steps before it
    /// in one update instead of n (MR.Q's value uses n = 3). 1 (default): TD-MPC2's one-step
    /// targets.
    pub td_steps: usize,
    /// `"ensemble"` (default): TD-MPC2's Qs — LayerNorm + Mish MLPs in the model's value
    /// regression (two-hot or squared error), trained on the unrolled latents z_t with the
    /// world model's losses (their gradient shapes the latent), targets from Polyak copies.
    /// `"batch_renorm"` (ours; CrossQ's critic, Bhatt et al. 2024, on TD-MPC's latent): `num_q`
    /// MLPs with Batch Renormalization before every linear layer and ReLU, `critic_dim` wide,
    /// scalar values by squared error, no target copies — each target is the critics' own value
    /// of (h(s_{t+n}), π), taken in the same training-mode pass as (h(s_t), a_t). They learn on
    /// the detached encodings h(s_t) of the window's first `critic_steps` real states, with their own optimiser and
    /// no gradient clipping (CrossQ's), and the policy's loss reads them in inference mode on
    /// the same encodings; the world model learns from consistency, reward and termination
    /// alone (MR.Q's split: its value sits on a latent the value does not train). Why: our SAC
    /// with this critic walks Walker2d-v5 (CrossQ 4 121 at 100k, SAC 968), and TD-MPC's value
    /// does not see a fall coming (docs/results.md). With it `value_coef`, `tau` and `dropout`
    /// are not read; windows that end at a fall keep their padding (copies of the terminal
    /// step) out of its loss but not out of its batch statistics.
    pub critic: TdmpcCritic,
    /// `batch_renorm` critic: hidden width of its two hidden layers (our CrossQ's 512).
    pub critic_dim: usize,
    /// `batch_renorm` critic: how many of a window's first steps it and the policy learn on,
    /// 1 ..= `horizon`. 1 (default): each window's first transition, CrossQ's batch of
    /// `batch_size` transitions per update; H: every real step of the window (H times the
    /// critic's work per update, on transitions that overlap between windows).
    pub critic_steps: usize,
    /// `batch_renorm` critic: its Adam learning rate (CrossQ: 1e-3).
    pub critic_lr: f64,
    /// `batch_renorm` critic: its Adam β₁ (CrossQ: 0.5).
    pub critic_beta1: f64,
    /// `batch_renorm` critic: rate at which the running statistics follow the batch's.
    pub renorm_momentum: f64,
    /// `batch_renorm` critic: added to the variance before its square root.
    pub renorm_eps: f64,
    /// `batch_renorm` critic: critic updates of plain batch normalisation before the
    /// renormalisation's corrections start (CrossQ: 100 000).
    pub renorm_warmup: u64,
}

impl TdmpcConfig {
    /// The smallest networks that still have every part (latent 8, MLPs 16, 11 value bins), for
    /// tests that need a real model and no learning.
    pub fn with_tiny_networks(mut self) -> Self {
        self.latent_dim = 8;
        self.enc_dim = 16;
        self.mlp_dim = 16;
        self.bins = 11;
        self
    }

    /// TD-MPC2's official model (latent 512, MLPs 512, 5 Qs) and training (lr 3e-4, encoder ×0.3,
    /// clip 20, τ 0.01, ρ 0.5, H 3, coefficients 20 / 0.1 / 0.1, entropy 1e-4).
    pub fn paper() -> Self {
        Self {
            preset: Preset::Paper,
            formulation: TdmpcFormulation::TdMpc2,
            latent_dim: 512,
            enc_dim: 256,
            enc_layers: 2,
            mlp_dim: 512,
            simnorm_dim: 8,
            num_q: 5,
            dropout: 0.01,
            bins: 101,
            vmin: -10.0,
            vmax: 10.0,
            log_std_min: -10.0,
            log_std_max: 2.0,
            horizon: 3,
            rho: 0.5,
            lr: 3e-4,
            enc_lr_scale: 0.3,
            grad_clip_norm: 20.0,
            tau: 0.01,
            discount: 0.99,
            consistency_coef: 20.0,
            reward_coef: 0.1,
            value_coef: 0.1,
            entropy_coef: 1e-4,
            episodic: None,
            termination_coef: 1.0,
            behaviour_coef: 0.0,
            behaviour_on: BehaviourOn::Executed,
            encoded_coef: 0.0,
            windows_end_at_terminations: false,
            td_steps: 1,
            critic: TdmpcCritic::Ensemble,
            critic_dim: 512,
            critic_steps: 1,
            critic_lr: 1e-3,
            critic_beta1: 0.5,
            renorm_momentum: 0.01,
            renorm_eps: 1e-3,
            renorm_warmup: 100_000,
        }
    }

    /// The paper's training with a model a 2-core machine updates several times per env step's
    /// worth of wall time: latent 128 and MLPs 256 (≈ 16× fewer multiply-adds per layer than 512),
    /// 5 Qs kept (the ensemble is what makes the value estimate pessimistic enough), 101 bins kept.
    pub fn cpu() -> Self {
        Self {
            preset: Preset::Cpu,
            latent_dim: 128,
            enc_dim: 256,
            mlp_dim: 256,
            ..Self::paper()
        }
    }

    /// Checks ranges; `(field, message)` on the first bad one.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let fail = |field: &str, message: &str| Err((format!("tdmpc.{field}"), message.to_owned()));
        let positive = [
            ("latent_dim", self.latent_dim),
            ("enc_dim", self.enc_dim),
            ("mlp_dim", self.mlp_dim),
            ("simnorm_dim", self.simnorm_dim),
            ("bins", self.bins),
            ("horizon", self.horizon),
            ("td_steps", self.td_steps),
            ("critic_dim", self.critic_dim),
            ("critic_steps", self.critic_steps),
        ];
        if let Some((field, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return fail(field, "must be ≥ 1");
        }
        if self.td_steps > MAX_TD_STEPS {
            return fail("td_steps", &format!("must be at most {MAX_TD_STEPS}"));
        }
        if !self.latent_dim.is_multiple_of(self.simnorm_dim) {
            return fail("latent_dim", "must be a multiple of tdmpc.simnorm_dim");
        }
        if self.enc_layers < 2 {
            return fail("enc_layers", "must be ≥ 2");
        }
        if self.num_q < 2 {
            return fail("num_q", "must be ≥ 2 (targets take the minimum of two)");
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return fail("dropout", "must lie in [0, 1)");
        }
        if !(self.vmin.is_finite() && self.vmax.is_finite() && self.vmin < self.vmax) {
            return fail("vmin", "must be finite and below tdmpc.vmax");
        }
        if !(self.log_std_min.is_finite()
            && self.log_std_max.is_finite()
            && self.log_std_min < self.log_std_max)
        {
            return fail("log_std_min", "must be finite and below tdmpc.log_std_max");
        }
        if self.critic_steps > self.horizon {
            return fail("critic_steps", "must be at most tdmpc.horizon");
        }
        if !(0.0..1.0).contains(&self.critic_beta1) {
            return fail("critic_beta1", "must lie in [0, 1)");
        }
        if self.critic == TdmpcCritic::BatchRenorm && self.encoded_coef > 0.0 {
            return fail(
                "encoded_coef",
                "must be 0 with tdmpc.critic = \"batch_renorm\" (that critic already learns on \
                 the encoded latents; the term repeats the ensemble's value loss there)",
            );
        }
        for (field, v) in [
            ("rho", self.rho),
            ("renorm_momentum", self.renorm_momentum),
            ("tau", self.tau),
            ("discount", self.discount),
        ] {
            if !(v > 0.0 && v <= 1.0) {
                return fail(field, "must lie in (0, 1]");
            }
        }
        for (field, v) in [
            ("lr", self.lr),
            ("critic_lr", self.critic_lr),
            ("renorm_eps", self.renorm_eps),
            ("enc_lr_scale", self.enc_lr_scale),
            ("grad_clip_norm", self.grad_clip_norm),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return fail(field, "must be a positive number");
            }
        }
        for (field, v) in [
            ("consistency_coef", self.consistency_coef),
            ("reward_coef", self.reward_coef),
            ("value_coef", self.value_coef),
            ("entropy_coef", self.entropy_coef),
            ("termination_coef", self.termination_coef),
            ("behaviour_coef", self.behaviour_coef),
            ("encoded_coef", self.encoded_coef),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return fail(field, "must be a non-negative number");
            }
        }
        Ok(())
    }
}

impl Default for TdmpcConfig {
    /// The preset being parsed ([`preset::with_defaults`]); `cpu` otherwise.
    fn default() -> Self {
        match preset::defaults().tdmpc {
            Preset::Cpu => Self::cpu(),
            Preset::Paper => Self::paper(),
        }
    }
}
