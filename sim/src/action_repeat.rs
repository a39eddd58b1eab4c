//! Action repeat, as TD-MPC and the DrQ/Dreamer line of work apply it to dm_control: one agent
//! step holds its action for `repeat` environment steps and receives the sum of their rewards;
//! the episode ends as soon as one of them ends it.

use crate::{Env, EnvError, EnvSpec, StepOutcome};

/// An environment whose every step repeats its action.
pub struct ActionRepeat {
    inner: Box<dyn Env>,
    repeat: u32,
    spec: EnvSpec,
}

impl ActionRepeat {
    /// Repeats each action of `inner` `repeat` (≥ 1) times; episodes last
    /// ⌈inner episode length / repeat⌉ agent steps.
    pub fn new(inner: Box<dyn Env>, repeat: u32) -> Self {
        let repeat = repeat.max(1);
        let mut spec = inner.spec().clone();
        spec.max_episode_steps = spec.max_episode_steps.div_ceil(repeat);
        Self {
            inner,
            repeat,
            spec,
        }
    }
}

impl Env for ActionRepeat {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn initial_state(&self, seed: u64) -> (Vec<f64>, Vec<f64>) {
        self.inner.initial_state(seed)
    }

    fn reset_to(&mut self, qpos: &[f64], qvel: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        self.inner.reset_to(qpos, qvel, obs)
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        let mut total = StepOutcome {
            reward: 0.0,
            terminated: false,
            truncated: false,
        };
        for _ in 0..self.repeat {
            let out = self.inner.step(action, obs)?;
            total.reward += out.reward;
            total.terminated = out.terminated;
            total.truncated = out.truncated;
            if out.terminated || out.truncated {
                break;
            }
        }
        Ok(total)
    }

    fn observation_f64(&self) -> Vec<f64> {
        self.inner.observation_f64()
    }

    fn joint_state(&self) -> Vec<f64> {
        self.inner.joint_state()
    }

    fn snapshot(&self) -> Vec<f64> {
        self.inner.snapshot()
    }

    fn restore(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        self.inner.restore(state, obs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Pendulum;

    #[test]
    fn repeats_the_action_and_sums_the_rewards() {
        let mut once = Pendulum::new();
        let mut twice = ActionRepeat::new(Box::new(Pendulum::new()), 2);
        let (mut o1, mut o2) = ([0.0; 3], [0.0; 3]);
        once.reset(4, &mut o1);
        twice.reset(4, &mut o2);
        for t in 0..100 {
            let a = [(t as f32 * 0.3).sin()];
            let r = once.step(&a, &mut o1).unwrap().reward + once.step(&a, &mut o1).unwrap().reward;
            let out = twice.step(&a, &mut o2).unwrap();
            assert_eq!((out.reward, o2), (r, o1), "agent step {t}");
            assert_eq!(out.truncated, t == 99);
        }
        assert_eq!(twice.spec().max_episode_steps, 100);
    }
}
