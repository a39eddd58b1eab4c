//! `[planner]`: TD-MPC's MPPI planner.

use serde::{Deserialize, Serialize};

use super::check;

/// Settings of TD-MPC's MPPI planner (the planner service; LOOP's ARC has its own in `[loop]`).
/// The horizon is the model's, `tdmpc.horizon`: TD-MPC trains its model on sub-trajectories of
/// the length it plans over, and TD-MPC2 has one field for both.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    /// Trajectories sampled per iteration (N).
    pub samples: usize,
    /// Refinement iterations (J).
    pub iterations: usize,
    /// `planner.horizon` of configs written before the planner read `tdmpc.horizon`: accepted
    /// only when equal to it (so that older run directories resume), never written.
    #[serde(rename = "horizon", skip_serializing)]
    pub legacy_horizon: Option<usize>,
    /// Elite trajectories kept per iteration.
    pub elites: usize,
    /// Policy-guided trajectories per iteration.
    pub policy_trajectories: usize,
    /// MPPI temperature.
    pub temperature: f64,
    /// Lower bound of the sampling standard deviation.
    pub min_std: f64,
    /// Upper bound of the sampling standard deviation.
    pub max_std: f64,
    /// Pessimism κ of the value a plan ends in: ½(Q_i + Q_j) − κ·½|Q_i − Q_j| of the plan's two
    /// ensemble members. 0 (default): TD-MPC2's mean of the two; 1: their minimum, as the TD
    /// targets take. Why a knob: MPPI picks the best of ~3 000 scored sequences, so it finds the
    /// actions where the value overestimates most (a Walker2d-v5 run's plans fell where its
    /// policy prior alone walked, docs/results.md); the members' disagreement marks such places.
    pub q_pessimism: f64,
    /// Weight λ of a penalty λ·mean_j (a_t − π̄(z_t))_j² on every planned step's distance from the
    /// policy prior's mean π̄ at the step's latent, subtracted from its reward, so that the plan
    /// departs from π only where the model's gain outweighs it (after LOOP's actor-regularised
    /// control, which plans within a trust region of its policy). Why: a model trained on data
    /// near one policy knows little of actions far from it, and MPPI's best-scored samples are
    /// found there. 0 (default): TD-MPC2's score.
    pub prior_coef: f64,
    /// TD-MPC's schedules: over this many env steps of the run the horizon grows linearly from
    /// `horizon_start` to `tdmpc.horizon` and the lower std bound falls from `min_std_start` to
    /// `min_std` (TD-MPC: over 25 000 of its agent steps, 1 → 5, 0.5 → 0.05; at action repeat
    /// 2 that is 50 000 here). 0 (default, TD-MPC2): both fixed.
    pub schedule_steps: u64,
    /// First horizon of the schedule.
    pub horizon_start: usize,
    /// First lower std bound of the schedule.
    pub min_std_start: f64,
    /// Threads of the planner process that plan a request of evaluation episodes (TD-MPC's
    /// MPPI and LOOP's ARC), each a share of its environments; 0 (default): one per core of the
    /// machine. While actor 0 evaluates it sends no transitions, so the learner's core waits;
    /// training requests plan on one thread, the learner's core being busy.
    pub eval_threads: usize,
}

impl PlannerConfig {
    /// [`PlannerConfig::eval_threads`] resolved: 0 is the machine's cores.
    pub fn evaluation_threads(&self) -> usize {
        match self.eval_threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        }
    }

    /// The horizon and lower std bound after `env_steps` env steps of the run, planning up to
    /// `horizon` steps (`tdmpc.horizon`).
    pub fn scheduled(&self, horizon: usize, env_steps: u64) -> (usize, f64) {
        if self.schedule_steps == 0 {
            return (horizon, self.min_std);
        }
        let f = (env_steps as f64 / self.schedule_steps as f64).min(1.0);
        let (h0, h1) = (self.horizon_start as f64, horizon as f64);
        let scheduled = (h0 + f * (h1 - h0)).floor() as usize;
        let min_std = (1.0 - f) * self.min_std_start + f * self.min_std;
        (scheduled.clamp(1, horizon), min_std)
    }
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            samples: 512,
            iterations: 6,
            legacy_horizon: None,
            elites: 64,
            policy_trajectories: 24,
            temperature: 0.5,
            min_std: 0.05,
            max_std: 2.0,
            q_pessimism: 0.0,
            prior_coef: 0.0,
            schedule_steps: 0,
            horizon_start: 1,
            min_std_start: 0.5,
            eval_threads: 0,
        }
    }
}

impl PlannerConfig {
    /// Checks ranges against the model's `horizon` (`tdmpc.horizon`); `(field, message)` on the
    /// first bad one.
    pub fn validate(&self, horizon: usize) -> Result<(), (String, String)> {
        let p = self;
        check(
            p.samples >= 1 && p.iterations >= 1,
            "planner.samples",
            "samples and iterations must be ≥ 1",
        )?;
        check(
            p.legacy_horizon.is_none_or(|h| h == horizon),
            "planner.horizon",
            "differs from tdmpc.horizon, which the planner plans over now (one horizon for the \
             model and the planner, as in TD-MPC2): remove planner.horizon",
        )?;
        check(
            p.elites >= 1 && p.elites <= p.samples + p.policy_trajectories,
            "planner.elites",
            "must be 1 to samples + policy_trajectories",
        )?;
        check(
            p.min_std > 0.0 && p.min_std <= p.max_std,
            "planner.min_std",
            "must be positive and ≤ planner.max_std",
        )?;
        check(
            p.temperature.is_finite() && p.temperature > 0.0,
            "planner.temperature",
            "must be a positive number",
        )?;
        check(
            (1..=horizon).contains(&p.horizon_start),
            "planner.horizon_start",
            "must be 1 to tdmpc.horizon",
        )?;
        check(
            p.min_std_start.is_finite() && p.min_std_start > 0.0 && p.min_std_start <= p.max_std,
            "planner.min_std_start",
            "must be positive and ≤ planner.max_std",
        )?;
        check(
            p.q_pessimism.is_finite() && p.q_pessimism >= 0.0,
            "planner.q_pessimism",
            "must be a non-negative number",
        )?;
        check(
            p.prior_coef.is_finite() && p.prior_coef >= 0.0,
            "planner.prior_coef",
            "must be a non-negative number",
        )?;
        check(
            p.eval_threads <= 256,
            "planner.eval_threads",
            "must be 0 (one per core) to 256",
        )?;
        Ok(())
    }
}
