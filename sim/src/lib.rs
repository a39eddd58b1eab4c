//! Environments of cash-rl behind one trait.
//!
//! Every environment writes its observation into a caller-owned buffer, so stepping a batch costs
//! no allocation, and exposes its full state through [`Env::snapshot`] / [`Env::restore`], which
//! conformance tests use to replay a reference trajectory from the same initial state and which
//! CASH later uses for rollouts.

mod pendulum;
mod walker2d;

pub use pendulum::Pendulum;
pub use walker2d::Walker2d;

use cash_proto::config::EnvId;

/// Shapes and bounds of an environment.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    /// Identifier as written in run configs.
    pub id: &'static str,
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub act_dim: usize,
    /// Lower action bound per dimension (actions beyond are clipped, as the references do).
    pub action_low: Vec<f32>,
    /// Upper action bound per dimension.
    pub action_high: Vec<f32>,
    /// Steps after which an episode is truncated.
    pub max_episode_steps: u32,
}

/// What one step produced besides the observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// Reward of the transition (f64, as the references return it).
    pub reward: f64,
    /// The episode reached a terminal state.
    pub terminated: bool,
    /// The episode was cut by the time limit.
    pub truncated: bool,
}

/// Why an environment refused a call.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnvError {
    /// The action has the wrong length.
    #[error("{env}: action has {got} values, expected {expected}")]
    ActionLength {
        /// Environment id.
        env: &'static str,
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// The action holds NaN or an infinity; the episode is left untouched.
    #[error("{env}: action[{index}] is {value}, not a finite number; the step was refused")]
    NonFiniteAction {
        /// Environment id.
        env: &'static str,
        /// Index of the bad value.
        index: usize,
        /// The bad value.
        value: f32,
    },
    /// A snapshot of another environment or shape was given to restore.
    #[error("{env}: snapshot has {got} values, expected {expected}")]
    Snapshot {
        /// Environment id.
        env: &'static str,
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
}

/// An environment, stepped by one thread.
pub trait Env: Send {
    /// Shapes and bounds.
    fn spec(&self) -> &EnvSpec;
    /// Starts a new episode from `seed` and writes the first observation into `obs`.
    fn reset(&mut self, seed: u64, obs: &mut [f32]);
    /// Applies `action` (clipped to the bounds) and writes the next observation into `obs`.
    /// A refused action leaves the environment as it was.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError>;
    /// The full state, enough to continue the episode exactly.
    fn snapshot(&self) -> Vec<f64>;
    /// Continues from a state taken by [`Env::snapshot`] and writes its observation into `obs`.
    fn restore(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError>;
}

/// Creates the environment a run config names; fails only when a MuJoCo model does not load.
pub fn make(id: EnvId) -> Result<Box<dyn Env>, String> {
    Ok(match id {
        EnvId::PendulumV1 => Box::new(Pendulum::new()),
        EnvId::Walker2dV5 => Box::new(Walker2d::new()?),
    })
}

/// Checks an action's length and finiteness for environment `spec`.
pub fn check_action(spec: &EnvSpec, action: &[f32]) -> Result<(), EnvError> {
    if action.len() != spec.act_dim {
        return Err(EnvError::ActionLength {
            env: spec.id,
            expected: spec.act_dim,
            got: action.len(),
        });
    }
    match action.iter().position(|a| !a.is_finite()) {
        Some(index) => Err(EnvError::NonFiniteAction {
            env: spec.id,
            index,
            value: action[index],
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_config_id_makes_its_environment() {
        let pendulum = make(EnvId::PendulumV1).unwrap();
        assert_eq!(
            (
                pendulum.spec().id,
                pendulum.spec().obs_dim,
                pendulum.spec().act_dim
            ),
            ("pendulum-v1", 3, 1)
        );
        let walker = make(EnvId::Walker2dV5).unwrap();
        assert_eq!(
            (
                walker.spec().id,
                walker.spec().obs_dim,
                walker.spec().act_dim
            ),
            ("walker2d-v5", 17, 6)
        );
        assert_eq!(walker.spec().action_low, vec![-1.0; 6]);
        assert_eq!(walker.spec().max_episode_steps, 1000);
    }
}
