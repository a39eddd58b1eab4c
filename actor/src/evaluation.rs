//! Evaluation episodes: `actor.eval_episodes` environments of their own (their steps are not
//! training steps), acting without exploration, stepped side by side so that in planner mode
//! each step is one plan request for all of them.
//!
//! An evaluation is stepped, not run in one go: with `actor.eval_beside_training` the actor takes
//! one evaluation step after each training step, and evaluation steps alone while it waits for
//! budget. A planned evaluation costs as many plans as its episodes have steps (on walker-walk
//! with the default config about 100 s of the planner's core, a third of a run's planning); run in
//! one go, it stopped the transitions and so left the learner idle for all of it, every 10k env
//! steps. Stepped beside training, the learner keeps learning, and an evaluation started at N env
//! steps acts with the parameters published while the run goes from N to about N + its length
//! (the learner's updates go on); the one at the end of the run, after the last training step,
//! acts on the final parameters alone, as before.

use anyhow::Context;
use cash_proto::services::PlanClient;
use cash_proto::RunConfig;
use cash_sim::{Env, EnvSpec};
use rand::rngs::StdRng;
use rand::Rng;

use crate::policy::ActorPolicy;
use crate::PLAN_TIMEOUT;

/// One evaluation in progress.
pub(crate) struct Evaluation {
    envs: Vec<Box<dyn Env>>,
    spec: EnvSpec,
    obs: Vec<f32>,
    unit: Vec<f32>,
    actions: Vec<f32>,
    returns: Vec<f64>,
    lengths: Vec<u64>,
    running: Vec<bool>,
    /// Bit i: environment i was just reset (sent with the next plan request).
    reset_mask: u32,
    /// The actor's training env steps when it started (they set the planner's schedules, and
    /// the metrics row is filed under them).
    pub(crate) env_steps: u64,
    /// The learner's updates in the parameters the actor held when it started.
    pub(crate) updates: u64,
}

/// What a finished evaluation measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Outcome {
    /// Mean return over the episodes.
    pub(crate) mean_return: f64,
    /// Mean episode length in agent steps.
    pub(crate) mean_length: u32,
}

impl Evaluation {
    /// Resets `actor.eval_episodes` fresh environments from `rng`.
    pub(crate) fn start(
        config: &RunConfig,
        (env_steps, updates): (u64, u64),
        rng: &mut StdRng,
    ) -> anyhow::Result<Self> {
        let n = config.actor.eval_episodes;
        let mut envs = (0..n)
            .map(|_| cash_sim::make(config.env.id, config.env.action_repeat))
            .collect::<Result<Vec<_>, _>>()
            .map_err(anyhow::Error::msg)
            .context("the evaluation's environments")?;
        let spec = envs[0].spec().clone();
        let (o, a) = (spec.obs_dim, spec.act_dim);
        let mut obs = vec![0.0; n * o];
        for (e, env) in envs.iter_mut().enumerate() {
            env.reset(rng.random(), &mut obs[e * o..(e + 1) * o]);
        }
        Ok(Self {
            envs,
            spec,
            obs,
            unit: vec![0.0; n * a],
            actions: vec![0.0; n * a],
            returns: vec![0.0; n],
            lengths: vec![0; n],
            running: vec![true; n],
            // Every environment has just been reset (n ≤ 32, checked by the config).
            reset_mask: u32::MAX >> (32 - n),
            env_steps,
            updates,
        })
    }

    /// One step of every episode still running; the outcome once all have ended.
    pub(crate) fn step(
        &mut self,
        policy: &ActorPolicy,
        planner: Option<&PlanClient>,
        rng: &mut StdRng,
    ) -> anyhow::Result<Option<Outcome>> {
        let n = self.envs.len();
        // In planner mode the evaluation acts on the plan without exploration noise; a finished
        // episode's environment stays in the request (frozen) so that every environment keeps
        // its warm start, and its plan is ignored.
        let planned = planner.map(|client| {
            let (obs, mask, unit) = (&self.obs, self.reset_mask, &mut self.unit);
            client.plan(obs, mask, false, self.env_steps, unit, PLAN_TIMEOUT)
        });
        match planned {
            Some(Ok(_)) => self.spec.to_bounds(&self.unit, &mut self.actions),
            Some(Err(e)) => {
                tracing::warn!(error = %e, "no plan for the evaluation; acting with the policy");
                policy.act(&self.obs, n, true, rng, &mut self.actions)?;
            }
            None => policy.act(&self.obs, n, true, rng, &mut self.actions)?,
        }
        self.reset_mask = 0;
        let (o, a) = (self.spec.obs_dim, self.spec.act_dim);
        for (e, env) in self.envs.iter_mut().enumerate() {
            if !self.running[e] {
                continue;
            }
            let action = &self.actions[e * a..(e + 1) * a];
            match env.step(action, &mut self.obs[e * o..(e + 1) * o]) {
                Ok(out) => {
                    self.returns[e] += out.reward;
                    self.lengths[e] += 1;
                    self.running[e] = !(out.terminated || out.truncated);
                }
                Err(err @ cash_sim::EnvError::Diverged { .. }) => {
                    tracing::warn!(error = %err, "evaluation episode cut short");
                    self.running[e] = false;
                }
                Err(err) => return Err(err.into()),
            }
        }
        if self.running.iter().any(|&r| r) {
            return Ok(None);
        }
        Ok(Some(Outcome {
            mean_return: self.returns.iter().sum::<f64>() / n as f64,
            mean_length: (self.lengths.iter().sum::<u64>() / n as u64) as u32,
        }))
    }

    /// Steps every episode to its end.
    pub(crate) fn finish(
        &mut self,
        policy: &ActorPolicy,
        planner: Option<&PlanClient>,
        rng: &mut StdRng,
    ) -> anyhow::Result<Outcome> {
        loop {
            if let Some(outcome) = self.step(policy, planner, rng)? {
                return Ok(outcome);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn pendulum() -> (RunConfig, ActorPolicy) {
        let mut config = RunConfig::default();
        config.actor.eval_episodes = 3;
        let spec = cash_sim::make(config.env.id, 1).unwrap().spec().clone();
        let policy = ActorPolicy::new(&config, &spec).unwrap();
        (config, policy)
    }

    #[test]
    fn an_evaluation_stepped_one_step_at_a_time_measures_what_one_in_one_go_does() {
        let (config, policy) = pendulum();
        let mut rng = StdRng::seed_from_u64(7);
        let mut whole = Evaluation::start(&config, (100, 5), &mut rng).unwrap();
        let in_one_go = whole.finish(&policy, None, &mut rng).unwrap();

        let mut rng = StdRng::seed_from_u64(7);
        let mut stepped = Evaluation::start(&config, (100, 5), &mut rng).unwrap();
        let mut steps = 1;
        let outcome = loop {
            if let Some(outcome) = stepped.step(&policy, None, &mut rng).unwrap() {
                break outcome;
            }
            steps += 1;
        };
        assert_eq!(outcome, in_one_go);
        // Pendulum-v1's episodes are cut at 200 steps: all three end together, at the 200th.
        assert_eq!((steps, outcome.mean_length), (200, 200));
        assert!(outcome.mean_return < 0.0, "Pendulum's rewards are negative");
        assert_eq!((stepped.env_steps, stepped.updates), (100, 5));
    }
}
