//! Environments of cash-rl behind one trait.
//!
//! Every environment writes its observation into a caller-owned buffer, so stepping a batch costs
//! no allocation, and exposes its full state through [`Env::snapshot`] / [`Env::restore`], which
//! conformance tests use to replay a reference trajectory from the same initial state and which
//! CASH later uses for rollouts.

mod action_repeat;
mod dmc_walker;
mod humanoid;
mod pendulum;
mod physics;
#[cfg(feature = "render")]
pub mod render;
pub mod replay;
pub mod tolerance;
mod walker2d;

pub use action_repeat::ActionRepeat;
pub use dmc_walker::{DmcWalker, WalkerTask};
pub use humanoid::Humanoid;
pub use pendulum::Pendulum;
pub use walker2d::Walker2d;

use cash_proto::config::EnvId;

/// The MuJoCo release the environments are built and checked against (mujoco-rs refuses any other
/// library at model load).
pub const MUJOCO_VERSION: &str = "3.17.0";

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

impl EnvSpec {
    /// Maps actions in [-1, 1] (the networks', the planner's and the replay's units) to the
    /// environment's bounds, element by element over a batch of rows of `act_dim`.
    pub fn to_bounds(&self, unit: &[f32], out: &mut [f32]) {
        for (i, (o, u)) in out.iter_mut().zip(unit).enumerate() {
            let (lo, hi) = (
                self.action_low[i % self.act_dim],
                self.action_high[i % self.act_dim],
            );
            *o = lo + (u + 1.0) * 0.5 * (hi - lo);
        }
    }

    /// The inverse of [`to_bounds`](Self::to_bounds), in place, clipping to the bounds first:
    /// for transitions written in the environment's bounds (replay segments of the first
    /// format).
    pub fn to_unit(&self, actions: &mut [f32]) {
        for (i, x) in actions.iter_mut().enumerate() {
            let (lo, hi) = (
                self.action_low[i % self.act_dim],
                self.action_high[i % self.act_dim],
            );
            *x = 2.0 * (x.clamp(lo, hi) - lo) / (hi - lo) - 1.0;
        }
    }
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
    /// A snapshot's step count is not a whole number within the episode.
    #[error("{env}: snapshot step count {step} is not a whole number within the episode")]
    SnapshotStep {
        /// Environment id.
        env: &'static str,
        /// The bad count.
        step: f64,
    },
    /// A joint state of the wrong shape was given to start from.
    #[error("{env}: joint state has {} qpos and {} qvel values, expected {} and {}", got.0, got.1, expected.0, expected.1)]
    JointState {
        /// Environment id.
        env: &'static str,
        /// Expected (qpos, qvel) lengths.
        expected: (usize, usize),
        /// Given lengths.
        got: (usize, usize),
    },
    /// A state given from outside holds NaN or an infinity; nothing was changed.
    #[error("{env}: {what}[{index}] is {value}, not a finite number; refused")]
    NonFinite {
        /// Environment id.
        env: &'static str,
        /// What was given ("snapshot", "joint state").
        what: &'static str,
        /// Index of the bad value.
        index: usize,
        /// The bad value.
        value: f64,
    },
    /// The simulation diverged (MuJoCo found NaN or huge values in the state); the episode is
    /// over and the environment must be reset before it is stepped again.
    #[error("{env}: simulation diverged at episode step {step} (bad {what}); the episode ended")]
    Diverged {
        /// Environment id.
        env: &'static str,
        /// Episode step at which it was noticed.
        step: u32,
        /// Which quantity went bad.
        what: &'static str,
    },
    /// MuJoCo refused a call.
    #[error("{env}: MuJoCo: {detail}")]
    Physics {
        /// Environment id.
        env: &'static str,
        /// MuJoCo's message.
        detail: String,
    },
}

/// An environment, stepped by one thread.
pub trait Env: Send {
    /// Shapes and bounds.
    fn spec(&self) -> &EnvSpec;
    /// The randomised joint state (qpos, qvel) an episode from `seed` starts in (the references'
    /// reset distributions, drawn from our seeded generator).
    fn initial_state(&self, seed: u64) -> (Vec<f64>, Vec<f64>);
    /// Starts a new episode from `seed` and writes the first observation into `obs`.
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let (qpos, qvel) = self.initial_state(seed);
        self.reset_to(&qpos, &qvel, obs)
            .expect("an environment's own initial state is finite and of its shape");
    }
    /// Starts a new episode from joint positions `qpos` and velocities `qvel`, the way the
    /// reference resets to its randomised initial state (used to replay its trajectories).
    fn reset_to(&mut self, qpos: &[f64], qvel: &[f64], obs: &mut [f32]) -> Result<(), EnvError>;
    /// Applies `action` (clipped to the bounds) and writes the next observation into `obs`.
    /// A refused action leaves the environment as it was; after [`EnvError::Diverged`] the
    /// environment must be reset.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError>;
    /// The current observation at the precision the reference returns it (float64 for the
    /// MuJoCo tasks, float32 widened for Pendulum).
    fn observation_f64(&self) -> Vec<f64>;
    /// Joint positions followed by joint velocities (MuJoCo's qpos ++ qvel; θ, θ̇ for Pendulum).
    fn joint_state(&self) -> Vec<f64>;
    /// The full state, enough to continue the episode exactly.
    fn snapshot(&self) -> Vec<f64>;
    /// Continues from a state taken by [`Env::snapshot`] and writes its observation into `obs`.
    /// A snapshot of the wrong length or with non-finite values is refused, changing nothing.
    fn restore(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError>;
}

/// Creates the environment a run config names, its actions repeated `action_repeat` times
/// (1: as the reference). Fails only when a MuJoCo model does not load.
pub fn make(id: EnvId, action_repeat: u32) -> Result<Box<dyn Env>, String> {
    let env: Box<dyn Env> = match id {
        EnvId::PendulumV1 => Box::new(Pendulum::new()),
        EnvId::Walker2dV5 => Box::new(Walker2d::new()?),
        EnvId::HumanoidV5 => Box::new(Humanoid::new()?),
        EnvId::DmcWalkerStand => Box::new(DmcWalker::new(WalkerTask::Stand)?),
        EnvId::DmcWalkerWalk => Box::new(DmcWalker::new(WalkerTask::Walk)?),
        EnvId::DmcWalkerRun => Box::new(DmcWalker::new(WalkerTask::Run)?),
    };
    Ok(if action_repeat > 1 {
        Box::new(ActionRepeat::new(env, action_repeat))
    } else {
        env
    })
}

/// The rule that makes an observation of `id` a terminal state, for states a learned model
/// imagines (planners stop counting reward past one); `None` for tasks that never terminate.
pub fn terminal_observation(id: EnvId) -> Option<fn(&[f32]) -> bool> {
    match id {
        EnvId::Walker2dV5 => Some(walker2d::terminal_observation),
        EnvId::HumanoidV5 => Some(humanoid::terminal_observation),
        EnvId::PendulumV1 | EnvId::DmcWalkerStand | EnvId::DmcWalkerWalk | EnvId::DmcWalkerRun => {
            None
        }
    }
}

/// Fails with [`EnvError::NonFinite`] naming the first NaN or infinity in `values`.
pub(crate) fn check_finite<'a>(
    spec: &EnvSpec,
    what: &'static str,
    values: impl IntoIterator<Item = &'a f64>,
) -> Result<(), EnvError> {
    match values.into_iter().enumerate().find(|(_, v)| !v.is_finite()) {
        Some((index, &value)) => Err(EnvError::NonFinite {
            env: spec.id,
            what,
            index,
            value,
        }),
        None => Ok(()),
    }
}

/// A snapshot's step count, refused unless a whole number within the episode.
pub(crate) fn snapshot_step(spec: &EnvSpec, step: f64) -> Result<u32, EnvError> {
    if (0.0..=f64::from(spec.max_episode_steps)).contains(&step) && step.fract() == 0.0 {
        Ok(step as u32)
    } else {
        Err(EnvError::SnapshotStep { env: spec.id, step })
    }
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
        let shapes: Vec<_> = EnvId::ALL
            .iter()
            .map(|&id| {
                let env = make(id, 1).unwrap();
                let spec = env.spec();
                assert_eq!(spec.id, id.name());
                (spec.obs_dim, spec.act_dim, spec.max_episode_steps)
            })
            .collect();
        assert_eq!(
            shapes,
            [
                (3, 1, 200),
                (17, 6, 1000),
                (348, 17, 1000),
                (24, 6, 1000),
                (24, 6, 1000),
                (24, 6, 1000)
            ]
        );
        let walker = make(EnvId::Walker2dV5, 1).unwrap();
        assert_eq!(walker.spec().action_low, vec![-1.0; 6]);
        let humanoid = make(EnvId::HumanoidV5, 1).unwrap();
        assert_eq!(humanoid.spec().action_high, vec![0.4; 17]);
        let repeated = make(EnvId::DmcWalkerWalk, 2).unwrap();
        assert_eq!(repeated.spec().max_episode_steps, 500);
    }

    #[test]
    fn actions_map_between_units_and_bounds_both_ways() {
        let spec = make(EnvId::HumanoidV5, 1).unwrap().spec().clone();
        let unit: Vec<f32> = (0..2 * spec.act_dim)
            .map(|i| i as f32 / spec.act_dim as f32 - 1.0)
            .collect();
        let mut bounds = vec![0.0; unit.len()];
        spec.to_bounds(&unit, &mut bounds);
        assert_eq!((bounds[0], bounds[spec.act_dim]), (-0.4, 0.0));
        assert!(bounds.iter().all(|b| (-0.4..=0.4).contains(b)));
        spec.to_unit(&mut bounds);
        for (u, back) in unit.iter().zip(&bounds) {
            assert!((u - back).abs() < 1e-6, "{u} came back as {back}");
        }
        // Beyond the bounds is clipped to them first.
        let mut beyond = vec![0.5; spec.act_dim];
        spec.to_unit(&mut beyond);
        assert_eq!(beyond, vec![1.0; spec.act_dim]);
    }

    #[test]
    fn the_observation_rule_agrees_with_the_simulators_termination() {
        for id in [EnvId::Walker2dV5, EnvId::HumanoidV5] {
            let rule = terminal_observation(id).expect("a task that terminates");
            let mut env = make(id, 1).unwrap();
            let (a, o) = (env.spec().act_dim, env.spec().obs_dim);
            let mut obs = vec![0.0f32; o];
            let mut terminations = 0;
            for episode in 0..20u64 {
                env.reset(episode, &mut obs);
                assert!(!rule(&obs), "{id:?}: a fresh episode is not terminal");
                // Full-strength alternating actions make the bipeds fall within an episode.
                for t in 0..1000 {
                    let sign = if (t / 10) % 2 == 0 { 1.0 } else { -1.0 };
                    let action: Vec<f32> = (0..a)
                        .map(|j| sign * if j % 2 == 0 { 1.0 } else { -1.0 })
                        .collect();
                    let out = env.step(&action, &mut obs).unwrap();
                    assert_eq!(
                        rule(&obs),
                        out.terminated,
                        "{id:?} episode {episode} step {t}"
                    );
                    if out.terminated {
                        terminations += 1;
                        break;
                    }
                }
            }
            assert!(terminations >= 10, "{id:?}: {terminations} terminations");
        }
        assert!(terminal_observation(EnvId::DmcWalkerRun).is_none());
    }
}
