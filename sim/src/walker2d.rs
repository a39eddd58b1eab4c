//! Gymnasium's Walker2d-v5 on MuJoCo 3.17 (the same library build Gymnasium's `mujoco` wheel
//! ships): frame skip 4, observation `qpos[1:] ++ clip(qvel, ±10)`, reward
//! `forward velocity + 1 (healthy) − 1e-3·|a|²`, terminated when the torso height leaves (0.8, 2)
//! or its angle leaves (−1, 1), truncated at 1000 steps, reset noise ±5e-3.
//!
//! The control cost is computed in float32, as NumPy does for Gymnasium's float32 actions, so
//! rewards match bit for bit (tests/walker2d_conformance.rs).

use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};

use crate::{check_action, Env, EnvError, EnvSpec, StepOutcome};

const XML: &str = include_str!("../assets/walker2d_v5.xml");
const FRAME_SKIP: usize = 4;
const RESET_NOISE: f64 = 5e-3;

/// The planar biped of Gymnasium's Walker2d-v5.
pub struct Walker2d {
    spec: EnvSpec,
    data: MjData<Box<MjModel>>,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    dt: f64,
    steps: u32,
}

impl Walker2d {
    /// A walker in its initial pose; call [`Env::reset`] before stepping.
    pub fn new() -> Result<Self, String> {
        let model = MjModel::from_xml_string(XML).map_err(|e| format!("walker2d_v5.xml: {e:?}"))?;
        let (low, high): (Vec<f32>, Vec<f32>) = model
            .actuator_ctrlrange()
            .iter()
            .map(|r| (r[0] as f32, r[1] as f32))
            .unzip();
        let dt = model.ffi().opt.timestep * FRAME_SKIP as f64;
        let data = MjData::new(Box::new(model));
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        Ok(Self {
            spec: EnvSpec {
                id: "walker2d-v5",
                obs_dim: init_qpos.len() - 1 + init_qvel.len(),
                act_dim: low.len(),
                action_low: low,
                action_high: high,
                max_episode_steps: 1000,
            },
            data,
            init_qpos,
            init_qvel,
            dt,
            steps: 0,
        })
    }

    /// Sets the joint state and recomputes everything derived from it (Gymnasium's `set_state`).
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    /// The observation in float64, as Gymnasium returns it.
    pub fn observation_f64(&self) -> Vec<f64> {
        let mut obs: Vec<f64> = self.data.qpos()[1..].to_vec();
        obs.extend(self.data.qvel().iter().map(|v| v.clamp(-10.0, 10.0)));
        obs
    }

    fn write_obs(&self, obs: &mut [f32]) {
        for (o, v) in obs.iter_mut().zip(self.observation_f64()) {
            *o = v as f32;
        }
    }

    fn healthy(&self) -> bool {
        let q = self.data.qpos();
        let (z, angle) = (q[1], q[2]);
        0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0
    }
}

impl Env for Walker2d {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut noisy = |init: &[f64]| -> Vec<f64> {
            init.iter()
                .map(|x| x + rng.random_range(-RESET_NOISE..RESET_NOISE))
                .collect()
        };
        let (qpos, qvel) = (noisy(&self.init_qpos), noisy(&self.init_qvel));
        self.set_state(&qpos, &qvel);
        self.steps = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        check_action(&self.spec, action)?;
        let x_before = self.data.qpos()[0];
        for (c, a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *c = f64::from(*a);
        }
        for _ in 0..FRAME_SKIP {
            self.data.step();
        }
        self.data.rne_post_constraint();
        let x_velocity = (self.data.qpos()[0] - x_before) / self.dt;
        let healthy = self.healthy();
        // NumPy: 1e-3 * np.sum(np.square(a)) stays float32 for a float32 action; for six values
        // its reduction is a plain left-to-right sum.
        let ctrl_cost = 1e-3f32 * action.iter().fold(0.0f32, |s, a| s + a * a);
        let reward = (x_velocity + if healthy { 1.0 } else { 0.0 }) - f64::from(ctrl_cost);
        self.steps += 1;
        self.write_obs(obs);
        Ok(StepOutcome {
            reward,
            terminated: !healthy,
            truncated: self.steps >= self.spec.max_episode_steps,
        })
    }

    /// Joint positions, velocities and the step count: what Gymnasium's `set_state` restores.
    /// Not yet MuJoCo's full physics state (warm-start accelerations and the like), so a restore
    /// in the middle of an episode is close but not guaranteed exact; that comes with the biped
    /// issue's snapshot work.
    fn snapshot(&self) -> Vec<f64> {
        let mut s = self.data.qpos().to_vec();
        s.extend_from_slice(self.data.qvel());
        s.push(f64::from(self.steps));
        s
    }

    fn restore(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        let (nq, nv) = (self.init_qpos.len(), self.init_qvel.len());
        if state.len() != nq + nv + 1 {
            return Err(EnvError::Snapshot {
                env: self.spec.id,
                expected: nq + nv + 1,
                got: state.len(),
            });
        }
        self.set_state(&state[..nq], &state[nq..nq + nv]);
        self.steps = state[nq + nv] as u32;
        self.write_obs(obs);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refused_action_leaves_the_state_and_same_seed_gives_the_same_trajectory() {
        let mut a = Walker2d::new().unwrap();
        let mut obs = vec![0.0; a.spec().obs_dim];
        a.reset(7, &mut obs);
        let before = a.snapshot();
        assert!(a
            .step(&[f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0], &mut obs)
            .is_err());
        assert!(a.step(&[0.0; 5], &mut obs).is_err());
        assert_eq!(a.snapshot(), before);

        let run = |env: &mut Walker2d| -> Vec<Vec<f64>> {
            let mut obs = vec![0.0; 17];
            env.reset(7, &mut obs);
            (0..30)
                .map(|t| {
                    let action: Vec<f32> = (0..6)
                        .map(|i| ((t * 6 + i) as f32 * 0.7).sin() * 0.5)
                        .collect();
                    env.step(&action, &mut obs).unwrap();
                    env.snapshot()
                })
                .collect()
        };
        let mut b = Walker2d::new().unwrap();
        assert_eq!(run(&mut a), run(&mut b));
        assert_eq!(a.spec().obs_dim, 17);
        assert_eq!(a.spec().act_dim, 6);
    }
}
