//! LOOP's settings (learner algorithm `loop`): the probabilistic dynamics ensemble the learner
//! trains beside SAC (whose settings stay in `[sac]`), and Actor-Regularized Control, the
//! planner's method for it. Two presets, chosen by `[loop] preset`: [`LoopConfig::paper`] (the
//! official LOOP settings, shared/notes/anchors.md) and [`LoopConfig::cpu`] (the default, sized
//! for a 2-core machine). Fields written in the section override the preset's values.

use serde::{Deserialize, Serialize};

use super::preset::{self, Preset};

/// The dynamics ensemble, how it trains, and ARC.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopConfig {
    /// `"cpu"` (default) or `"paper"`: the values of the fields not written.
    pub preset: Preset,
    /// Members E of the ensemble (each an MLP giving a Gaussian over the reward and the
    /// observation's change).
    pub ensemble_size: usize,
    /// Members with the lowest holdout error that plan (the elites).
    pub elites: usize,
    /// Hidden widths of each member (Swish between layers).
    pub model_hidden: Vec<usize>,
    /// Adam learning rate of the ensemble.
    pub model_lr: f64,
    /// Transitions per member per gradient step.
    pub model_batch_size: usize,
    /// Share of the replay held out to measure each member's error (early stopping, elites).
    pub holdout_ratio: f64,
    /// At most this many transitions are held out (0: no limit).
    pub max_holdout: usize,
    /// The ensemble is retrained on the whole replay every this many env steps of the run.
    pub retrain_every: u64,
    /// A retraining stops after this many epochs in which no member's holdout error fell by
    /// more than `min_improvement` (relative).
    pub patience: usize,
    /// Relative fall of a member's holdout error that counts as an improvement.
    pub min_improvement: f64,
    /// At most this many epochs per retraining (0: until the patience runs out).
    pub max_epochs: usize,
    /// Initial upper bound of the predicted log-variance (a learned parameter).
    pub max_logvar: f64,
    /// Initial lower bound of the predicted log-variance (a learned parameter).
    pub min_logvar: f64,
    /// Weight of the penalty `Σ max_logvar − Σ min_logvar` that keeps the learned bounds tight.
    pub logvar_bound_coef: f64,
    /// ARC: planning horizon H (the terminal value is SAC's Q₁ at step H − 1).
    pub horizon: usize,
    /// ARC: action sequences sampled per iteration around the current mean.
    pub population: usize,
    /// ARC: the prior's sequences from SAC's actor, rolled through the ensemble (fixed for the
    /// iterations of one plan).
    pub actor_trajectories: usize,
    /// ARC: particles per sequence and elite member (each propagated with its own noise).
    pub particles: usize,
    /// ARC: refinement iterations.
    pub iterations: usize,
    /// ARC: temperature κ of the weights `exp(κ·(return − max))`.
    pub kappa: f64,
    /// ARC: variance smoothing α: `var ← α·var + (1 − α)·weighted variance`.
    pub var_smoothing: f64,
    /// ARC: sampling standard deviation at the start of each plan, in action units ([-1, 1]
    /// per dimension; LOOP: a quarter of the range).
    pub init_std: f64,
    /// ARC: samples are drawn from a normal truncated at ± this many standard deviations.
    pub truncation: f64,
    /// Standard deviation of Gaussian noise added to the executed action when exploring.
    pub exploration_noise: f64,
}

impl LoopConfig {
    /// LOOP's official settings: 7 members, 5 elites, 4 × 200 Swish, lr 1e-3, batch 256,
    /// holdout 20 %, patience 5 epochs at 1 %, retrained every 250 env steps; ARC with H 3,
    /// population 100, 5 actor sequences, 4 particles, 5 iterations, κ 1, α 0.1.
    pub fn paper() -> Self {
        Self {
            preset: Preset::Paper,
            ensemble_size: 7,
            elites: 5,
            model_hidden: vec![200; 4],
            model_lr: 1e-3,
            model_batch_size: 256,
            holdout_ratio: 0.2,
            max_holdout: 0,
            retrain_every: 250,
            patience: 5,
            min_improvement: 0.01,
            max_epochs: 0,
            max_logvar: 0.5,
            min_logvar: -10.0,
            logvar_bound_coef: 0.01,
            horizon: 3,
            population: 100,
            actor_trajectories: 5,
            particles: 4,
            iterations: 5,
            kappa: 1.0,
            var_smoothing: 0.1,
            init_std: 0.5,
            truncation: 2.0,
            exploration_noise: 0.0,
        }
    }

    /// The paper's method at a cost a 2-core machine pays per agent step: 5 members (3 elites)
    /// of 3 × 128, retrained every 1 000 env steps for at most 5 epochs on a holdout of at most
    /// 5 000 transitions; ARC with population 64, 4 actor sequences, 2 particles, 4 iterations.
    pub fn cpu() -> Self {
        Self {
            preset: Preset::Cpu,
            ensemble_size: 5,
            elites: 3,
            model_hidden: vec![128; 3],
            max_holdout: 5000,
            retrain_every: 1000,
            max_epochs: 5,
            population: 64,
            actor_trajectories: 4,
            particles: 2,
            iterations: 4,
            ..Self::paper()
        }
    }

    /// Checks ranges; `(field, message)` on the first bad one.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let fail = |field: &str, message: &str| Err((format!("loop.{field}"), message.to_owned()));
        let at_least_one = [
            ("ensemble_size", self.ensemble_size),
            ("elites", self.elites),
            ("model_batch_size", self.model_batch_size),
            ("patience", self.patience),
            ("horizon", self.horizon),
            ("population", self.population),
            ("particles", self.particles),
            ("iterations", self.iterations),
        ];
        if let Some((field, _)) = at_least_one.iter().find(|(_, v)| *v == 0) {
            return fail(field, "must be ≥ 1");
        }
        if self.elites > self.ensemble_size {
            return fail("elites", "must be at most loop.ensemble_size");
        }
        if self.model_hidden.is_empty() || self.model_hidden.contains(&0) {
            return fail("model_hidden", "must list at least one width, each ≥ 1");
        }
        if self.retrain_every == 0 {
            return fail("retrain_every", "must be ≥ 1");
        }
        if !(self.holdout_ratio > 0.0 && self.holdout_ratio < 1.0) {
            return fail("holdout_ratio", "must lie in (0, 1)");
        }
        if !(0.0..1.0).contains(&self.var_smoothing) {
            return fail("var_smoothing", "must lie in [0, 1)");
        }
        if !(self.max_logvar.is_finite()
            && self.min_logvar.is_finite()
            && self.min_logvar < self.max_logvar)
        {
            return fail("min_logvar", "must be finite and below loop.max_logvar");
        }
        for (field, v) in [
            ("model_lr", self.model_lr),
            ("kappa", self.kappa),
            ("init_std", self.init_std),
            ("truncation", self.truncation),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return fail(field, "must be a positive number");
            }
        }
        for (field, v) in [
            ("min_improvement", self.min_improvement),
            ("logvar_bound_coef", self.logvar_bound_coef),
            ("exploration_noise", self.exploration_noise),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return fail(field, "must be a non-negative number");
            }
        }
        Ok(())
    }
}

impl Default for LoopConfig {
    /// The preset being parsed ([`preset::with_defaults`]); `cpu` otherwise.
    fn default() -> Self {
        match preset::defaults().loop_sac {
            Preset::Cpu => Self::cpu(),
            Preset::Paper => Self::paper(),
        }
    }
}
