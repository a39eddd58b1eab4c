//! Gymnasium's Pendulum-v1, reproduced operation for operation.
//!
//! Gymnasium keeps the state in float64 but receives the action as float32; under NumPy 2's
//! promotion rules the terms that involve the action (`3/(m l²)·u` and `0.001·u²`) are computed
//! in float32 and only then widened. Doing the same here is what makes the trajectories
//! bit-identical to Gymnasium's (see tests/pendulum_conformance.rs), together with NumPy's scalar
//! `**2`, which is the C library's `pow` rather than a multiplication.

use std::f64::consts::PI;

use rand::{Rng, SeedableRng};

use crate::{check_action, check_finite, snapshot_step, Env, EnvError, EnvSpec, StepOutcome};

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f32 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;
/// Reset draws θ uniformly in ±π and θ̇ in ±1, as Gymnasium's defaults.
const RESET_HIGH: [f64; 2] = [PI, 1.0];

/// The inverted pendulum swing-up task.
#[derive(Debug, Clone)]
pub struct Pendulum {
    spec: EnvSpec,
    theta: f64,
    theta_dot: f64,
    steps: u32,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

/// NumPy's `%` on floats: the remainder takes the sign of the divisor.
fn py_mod(a: f64, b: f64) -> f64 {
    let r = a % b;
    if r != 0.0 {
        if (b < 0.0) != (r < 0.0) {
            r + b
        } else {
            r
        }
    } else {
        0.0f64.copysign(b)
    }
}

/// NumPy's scalar `x ** 2`, which calls the C library's `pow` (not always equal to `x * x` in
/// the last bit). The exponent goes through `black_box` because the compiler would otherwise turn
/// `powf(x, 2.0)` into `x * x`.
fn np_square(x: f64) -> f64 {
    x.powf(std::hint::black_box(2.0))
}

/// [`np_square`] for a float32 scalar (`powf`).
fn np_square_f32(x: f32) -> f32 {
    x.powf(std::hint::black_box(2.0))
}

fn angle_normalize(x: f64) -> f64 {
    py_mod(x + PI, 2.0 * PI) - PI
}

impl Pendulum {
    /// A pendulum hanging at rest; call [`Env::reset`] before stepping.
    pub fn new() -> Self {
        Self {
            spec: EnvSpec {
                id: "pendulum-v1",
                obs_dim: 3,
                act_dim: 1,
                action_low: vec![-MAX_TORQUE],
                action_high: vec![MAX_TORQUE],
                max_episode_steps: 200,
            },
            theta: 0.0,
            theta_dot: 0.0,
            steps: 0,
        }
    }

    fn write_obs(&self, obs: &mut [f32]) {
        obs[0] = self.theta.cos() as f32;
        obs[1] = self.theta.sin() as f32;
        obs[2] = self.theta_dot as f32;
    }
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn initial_state(&self, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let theta = rng.random_range(-RESET_HIGH[0]..RESET_HIGH[0]);
        let theta_dot = rng.random_range(-RESET_HIGH[1]..RESET_HIGH[1]);
        (vec![theta], vec![theta_dot])
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        check_action(&self.spec, action)?;
        let u = action[0].clamp(-MAX_TORQUE, MAX_TORQUE);
        let (th, thdot) = (self.theta, self.theta_dot);
        let costs = np_square(angle_normalize(th))
            + 0.1 * np_square(thdot)
            + f64::from(0.001f32 * np_square_f32(u));
        let torque_term = f64::from((3.0 / (M * L * L)) as f32 * u);
        let new_thdot = (thdot + (3.0 * G / (2.0 * L) * th.sin() + torque_term) * DT)
            .clamp(-MAX_SPEED, MAX_SPEED);
        self.theta = th + new_thdot * DT;
        self.theta_dot = new_thdot;
        self.steps += 1;
        self.write_obs(obs);
        Ok(StepOutcome {
            reward: -costs,
            terminated: false,
            truncated: self.steps >= self.spec.max_episode_steps,
        })
    }

    fn reset_to(&mut self, qpos: &[f64], qvel: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        let (&[theta], &[theta_dot]) = (qpos, qvel) else {
            return Err(EnvError::JointState {
                env: self.spec.id,
                expected: (1, 1),
                got: (qpos.len(), qvel.len()),
            });
        };
        check_finite(&self.spec, "joint state", [theta, theta_dot].iter())?;
        self.restore(&[theta, theta_dot, 0.0], obs)
    }

    /// `[cos θ, sin θ, θ̇]` as the float32 values Gymnasium returns.
    fn observation_f64(&self) -> Vec<f64> {
        let mut obs = [0.0f32; 3];
        self.write_obs(&mut obs);
        obs.map(f64::from).to_vec()
    }

    fn joint_state(&self) -> Vec<f64> {
        vec![self.theta, self.theta_dot]
    }

    fn snapshot(&self) -> Vec<f64> {
        vec![self.theta, self.theta_dot, f64::from(self.steps)]
    }

    fn restore(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        let &[theta, theta_dot, steps] = state else {
            return Err(EnvError::Snapshot {
                env: self.spec.id,
                expected: 3,
                got: state.len(),
            });
        };
        check_finite(&self.spec, "snapshot", state)?;
        self.steps = snapshot_step(&self.spec, steps)?;
        self.theta = theta;
        self.theta_dot = theta_dot;
        self.write_obs(obs);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_modulo_semantics() {
        assert_eq!(py_mod(-1.0, 3.0), 2.0);
        assert_eq!(py_mod(1.0, -3.0), -2.0);
        assert_eq!(py_mod(4.0, 2.0), 0.0);
        assert!(angle_normalize(3.5 * PI).abs() - 0.5 * PI < 1e-12);
    }

    #[test]
    fn episodes_truncate_at_200_steps() {
        let mut env = Pendulum::new();
        let mut obs = [0.0; 3];
        env.reset(0, &mut obs);
        for i in 1..=200 {
            let out = env.step(&[0.0], &mut obs).unwrap();
            assert_eq!(out.truncated, i == 200);
            assert!(!out.terminated);
        }
    }
}
