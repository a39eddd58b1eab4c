//! Gymnasium's Walker2d-v5 on MuJoCo 3.17 (the same library build Gymnasium's `mujoco` wheel
//! ships): frame skip 4, observation `qpos[1:] ++ clip(qvel, ±10)`, reward
//! `forward velocity + 1 (healthy) − 1e-3·|a|²`, terminated when the torso height leaves (0.8, 2)
//! or its angle leaves (−1, 1), truncated at 1000 steps, reset noise ±5e-3.
//!
//! The control cost is computed in float32, as NumPy does for Gymnasium's float32 actions, so
//! rewards match bit for bit (tests/walker2d_conformance.rs).

use crate::physics::Physics;
use crate::{check_action, Env, EnvError, EnvSpec, StepOutcome};

pub(crate) const XML: &str = include_str!("../assets/walker2d_v5.xml");
const FRAME_SKIP: usize = 4;
const RESET_NOISE: f64 = 5e-3;

/// The planar biped of Gymnasium's Walker2d-v5.
pub struct Walker2d {
    spec: EnvSpec,
    physics: Physics,
    dt: f64,
    steps: u32,
}

impl Walker2d {
    /// A walker in its initial pose; call [`Env::reset`] before stepping.
    pub fn new() -> Result<Self, String> {
        let physics = Physics::load(XML, "walker2d_v5.xml")?;
        let (low, high) = physics.control_bounds();
        let dt = physics.data.model_opt().timestep * FRAME_SKIP as f64;
        Ok(Self {
            spec: EnvSpec {
                id: "walker2d-v5",
                obs_dim: physics.init_qpos.len() - 1 + physics.init_qvel.len(),
                act_dim: low.len(),
                action_low: low,
                action_high: high,
                max_episode_steps: 1000,
            },
            physics,
            dt,
            steps: 0,
        })
    }

    /// `qpos[1:] ++ clip(qvel, ±10)` into the observation buffer.
    fn read_obs(&mut self) {
        let p = &mut self.physics;
        p.obs.clear();
        p.obs.extend_from_slice(&p.data.qpos()[1..]);
        p.obs
            .extend(p.data.qvel().iter().map(|v| v.clamp(-10.0, 10.0)));
    }

    fn healthy(&self) -> bool {
        let q = self.physics.data.qpos();
        healthy_pose(q[1], q[2])
    }
}

/// Walker2d-v5's health rule: torso height in (0.8, 2) and angle in (−1, 1).
fn healthy_pose(z: f64, angle: f64) -> bool {
    0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0
}

/// Whether an observation (`qpos[1:] ++ qvel`: height first, then angle) is a terminal state:
/// the health rule on an observation, for states a model imagines.
pub(crate) fn terminal_observation(obs: &[f32]) -> bool {
    !healthy_pose(f64::from(obs[0]), f64::from(obs[1]))
}

impl Env for Walker2d {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn initial_state(&self, seed: u64) -> (Vec<f64>, Vec<f64>) {
        self.physics.noisy_initial_state(seed, RESET_NOISE)
    }

    fn reset_to(&mut self, qpos: &[f64], qvel: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        self.physics.reset_to(&self.spec, qpos, qvel, true)?;
        self.steps = 0;
        self.read_obs();
        self.physics.emit(obs);
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        check_action(&self.spec, action)?;
        let x_before = self.physics.data.qpos()[0];
        self.physics.set_ctrl(action);
        for _ in 0..FRAME_SKIP {
            self.physics.data.step();
        }
        self.physics.data.rne_post_constraint();
        let x_velocity = (self.physics.data.qpos()[0] - x_before) / self.dt;
        let healthy = self.healthy();
        // NumPy: 1e-3 * np.sum(np.square(a)) stays float32 for a float32 action; for six values
        // its reduction is a plain left-to-right sum.
        let ctrl_cost = 1e-3f32 * action.iter().fold(0.0f32, |s, a| s + a * a);
        let reward = (x_velocity + if healthy { 1.0 } else { 0.0 }) - f64::from(ctrl_cost);
        self.steps += 1;
        self.read_obs();
        self.physics
            .finish_step(&self.spec, self.steps, reward, obs)?;
        Ok(StepOutcome {
            reward,
            terminated: !healthy,
            truncated: self.steps >= self.spec.max_episode_steps,
        })
    }

    fn observation_f64(&self) -> Vec<f64> {
        self.physics.obs.clone()
    }

    fn joint_state(&self) -> Vec<f64> {
        self.physics.joint_state()
    }

    fn snapshot(&self) -> Vec<f64> {
        self.physics.snapshot(self.steps, &[])
    }

    fn restore(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        let (steps, _) = self.physics.restore(&self.spec, state, 0)?;
        self.steps = steps;
        self.read_obs();
        self.physics.emit(obs);
        Ok(())
    }
}
