//! dm_control's planar walker (suite/walker.py) with its stand, walk and run tasks, on MuJoCo
//! 3.17: physics step 2.5 ms (Euler), control step 25 ms (10 physics steps), 1000-step episodes
//! that never terminate early, observation `orientations (xx, xz of every body's frame) ++ torso
//! height ++ qvel` (24 values, in dm_control's flattening order).
//!
//! Stepping follows dm_control's "legacy step": the data are kept after `mj_step1`, so a control
//! step is `mj_step2`, nine `mj_step`s and `mj_step1` — which leaves positions, velocities and the
//! centre-of-mass velocity sensor consistent with the new state, where rewards read them.

use std::f64::consts::PI;

use mujoco_rs::mujoco_c::mjtJoint;
use mujoco_rs::prelude::MjtObjBase;
use rand::{Rng, SeedableRng};

use crate::physics::Physics;
use crate::tolerance::{Sigmoid, Tolerance};
use crate::{check_action, Env, EnvError, EnvSpec, StepOutcome};

pub(crate) const XML: &str = include_str!("../assets/dmc_walker.xml");
/// dm_control's `_CONTROL_TIMESTEP` / the model's timestep.
const PHYSICS_STEPS: usize = 10;
/// 25 s at 25 ms per control step.
const EPISODE_STEPS: u32 = 1000;
/// Minimal torso height above which the stand reward is 1.
const STAND_HEIGHT: f64 = 1.2;

/// Which of dm_control's walker tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WalkerTask {
    /// Stand upright (move speed 0).
    Stand,
    /// Stand and move forward at ≥ 1 m/s.
    Walk,
    /// Stand and move forward at ≥ 8 m/s.
    Run,
}

impl WalkerTask {
    fn move_speed(self) -> f64 {
        match self {
            WalkerTask::Stand => 0.0,
            WalkerTask::Walk => 1.0,
            WalkerTask::Run => 8.0,
        }
    }

    fn id(self) -> &'static str {
        match self {
            WalkerTask::Stand => "dmc-walker-stand",
            WalkerTask::Walk => "dmc-walker-walk",
            WalkerTask::Run => "dmc-walker-run",
        }
    }
}

/// dm_control's planar walker.
pub struct DmcWalker {
    spec: EnvSpec,
    physics: Physics,
    task: WalkerTask,
    steps: u32,
    /// Index of the torso body and of its centre-of-mass velocity sensor's first value.
    torso: usize,
    velocity_sensor: usize,
    /// `(joint qpos address, low, high)` of the joints dm_control randomises at reset.
    random_joints: Vec<(usize, f64, f64)>,
}

impl DmcWalker {
    /// A walker for `task`; call [`Env::reset`] before stepping.
    pub fn new(task: WalkerTask) -> Result<Self, String> {
        let physics = Physics::load(XML, "dmc_walker.xml")?;
        let (low, high) = physics.control_bounds();
        let model = physics.data.model();
        let torso = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, "torso")
            .ok_or("dmc_walker.xml: no body named torso")?;
        let sensor = model
            .name_to_id(MjtObjBase::mjOBJ_SENSOR, "torso_subtreelinvel")
            .ok_or("dmc_walker.xml: no sensor named torso_subtreelinvel")?;
        let velocity_sensor = model.sensor_adr()[sensor] as usize;
        // randomize_limited_and_rotational_joints: limited hinges and slides uniform within
        // their range, unlimited hinges in ±π; the root's slides stay where they are.
        let random_joints = (0..model.jnt_type().len())
            .filter_map(|j| {
                let address = model.jnt_qposadr()[j] as usize;
                let kind = model.jnt_type()[j];
                let [lo, hi] = model.jnt_range()[j];
                let rotational_or_slide =
                    kind == mjtJoint::mjJNT_HINGE || kind == mjtJoint::mjJNT_SLIDE;
                if model.jnt_limited()[j] && rotational_or_slide {
                    Some((address, lo, hi))
                } else if kind == mjtJoint::mjJNT_HINGE {
                    Some((address, -PI, PI))
                } else {
                    None
                }
            })
            .collect();
        let obs_dim = 2 * (model.body_mass().len() - 1) + 1 + physics.init_qvel.len();
        Ok(Self {
            spec: EnvSpec {
                id: task.id(),
                obs_dim,
                act_dim: low.len(),
                action_low: low,
                action_high: high,
                max_episode_steps: EPISODE_STEPS,
            },
            physics,
            task,
            steps: 0,
            torso,
            velocity_sensor,
            random_joints,
        })
    }

    /// `orientations ++ height ++ velocity` (dm_control's `flatten_observation` order) into the
    /// observation buffer.
    fn read_obs(&mut self) {
        let height = self.torso_height();
        let p = &mut self.physics;
        p.obs.clear();
        for xmat in &p.data.xmat()[1..] {
            p.obs.extend([xmat[0], xmat[2]]);
        }
        p.obs.push(height);
        p.obs.extend_from_slice(p.data.qvel());
    }

    fn torso_height(&self) -> f64 {
        self.physics.data.xpos()[self.torso][2]
    }

    fn reward(&self) -> f64 {
        let mut standing = Tolerance::new((STAND_HEIGHT, f64::INFINITY));
        standing.margin = STAND_HEIGHT / 2.0;
        let standing = standing.value(self.torso_height());
        let upright = (1.0 + self.physics.data.xmat()[self.torso][8]) / 2.0;
        let stand_reward = (3.0 * standing + upright) / 4.0;
        let speed = self.task.move_speed();
        if speed == 0.0 {
            return stand_reward;
        }
        let moving = Tolerance {
            bounds: (speed, f64::INFINITY),
            margin: speed / 2.0,
            sigmoid: Sigmoid::Linear,
            value_at_margin: 0.5,
        };
        let horizontal_velocity = self.physics.data.sensordata()[self.velocity_sensor];
        stand_reward * (5.0 * moving.value(horizontal_velocity) + 1.0) / 6.0
    }
}

impl Env for DmcWalker {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn initial_state(&self, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut qpos = self.physics.init_qpos.clone();
        for &(address, lo, hi) in &self.random_joints {
            qpos[address] = rng.random_range(lo..hi);
        }
        (qpos, self.physics.init_qvel.clone())
    }

    fn reset_to(&mut self, qpos: &[f64], qvel: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        // dm_control's after_reset runs mj_forward with actuation disabled.
        self.physics.reset_to(&self.spec, qpos, qvel, false)?;
        self.steps = 0;
        self.read_obs();
        self.physics.emit(obs);
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        check_action(&self.spec, action)?;
        self.physics.set_ctrl(action);
        let data = &mut self.physics.data;
        data.step2();
        for _ in 1..PHYSICS_STEPS {
            data.step();
        }
        data.step1();
        let reward = self.reward();
        self.steps += 1;
        self.read_obs();
        self.physics
            .finish_step(&self.spec, self.steps, reward, obs)?;
        Ok(StepOutcome {
            reward,
            terminated: false,
            truncated: self.steps >= EPISODE_STEPS,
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

    /// Restores the state and redoes `mj_step1`, which recomputes what the last step left
    /// (positions, velocities, sensors) from it.
    fn restore(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        let (steps, _) = self.physics.restore(&self.spec, state, 0)?;
        self.physics.data.step1();
        self.steps = steps;
        self.read_obs();
        self.physics.emit(obs);
        Ok(())
    }
}
