//! Gymnasium's Humanoid-v5, the 3D biped, on MuJoCo 3.17: frame skip 5, observation
//! `qpos[2:] ++ qvel ++ cinert[1:] ++ cvel[1:] ++ qfrc_actuator[6:] ++ cfrc_ext[1:]` (348 values),
//! reward `1.25·ẋ_com + 5 (healthy) − 0.1·|ctrl|² − min(5e-7·|cfrc_ext|², 10)`, terminated when the
//! torso height leaves (1, 2), truncated at 1000 steps, reset noise ±1e-2.
//!
//! Gymnasium reads the centre of mass, `cinert` and `cvel` after `mj_step`, when they still
//! belong to the last substep's starting positions; they are read at the same moment here, and a
//! snapshot carries them (the centre of mass and the observation) so that a restored episode
//! continues exactly. Sums follow NumPy's order ([`numpy_sum`], einsum's sequential one).

use crate::physics::{numpy_sum, Physics};
use crate::{check_action, Env, EnvError, EnvSpec, StepOutcome};

pub(crate) const XML: &str = include_str!("../assets/humanoid_v5.xml");
const FRAME_SKIP: usize = 5;
const RESET_NOISE: f64 = 1e-2;
const FORWARD_REWARD_WEIGHT: f64 = 1.25;
const HEALTHY_REWARD: f64 = 5.0;
const CTRL_COST_WEIGHT: f64 = 0.1;
const CONTACT_COST_WEIGHT: f64 = 5e-7;
const CONTACT_COST_MAX: f64 = 10.0;
const HEALTHY_Z: (f64, f64) = (1.0, 2.0);

/// The 3D humanoid of Gymnasium's Humanoid-v5.
pub struct Humanoid {
    spec: EnvSpec,
    physics: Physics,
    dt: f64,
    steps: u32,
    /// x, y of the centre of mass as of the last step (Gymnasium's `mass_center`).
    com: [f64; 2],
    /// Scratch space for the squared terms of the costs (no allocation per step).
    squares: Vec<f64>,
}

impl Humanoid {
    /// A humanoid in its initial pose; call [`Env::reset`] before stepping.
    pub fn new() -> Result<Self, String> {
        let physics = Physics::load(XML, "humanoid_v5.xml")?;
        let (low, high) = physics.control_bounds();
        let dt = physics.data.model_opt().timestep * FRAME_SKIP as f64;
        let (nq, nv, nbody) = (
            physics.init_qpos.len(),
            physics.init_qvel.len(),
            physics.data.model().body_mass().len(),
        );
        let obs_dim =
            (nq - 2) + nv + 10 * (nbody - 1) + 6 * (nbody - 1) + (nv - 6) + 6 * (nbody - 1);
        Ok(Self {
            spec: EnvSpec {
                id: "humanoid-v5",
                obs_dim,
                act_dim: low.len(),
                action_low: low,
                action_high: high,
                max_episode_steps: 1000,
            },
            physics,
            dt,
            steps: 0,
            com: [0.0; 2],
            squares: Vec::with_capacity(6 * nbody),
        })
    }

    /// `(Σ m_b x_b) / Σ m_b` over bodies: einsum's sequential sum over the numerator, `np.sum`'s
    /// pairwise one over the masses.
    fn mass_center(&self) -> [f64; 2] {
        let mass = self.physics.data.model().body_mass();
        let xipos = self.physics.data.xipos();
        let mut num = [0.0; 2];
        for (m, x) in mass.iter().zip(xipos) {
            num[0] += m * x[0];
            num[1] += m * x[1];
        }
        let total = numpy_sum(mass);
        [num[0] / total, num[1] / total]
    }

    /// The 348-value observation into the observation buffer.
    fn read_obs(&mut self) {
        let (d, obs) = (&self.physics.data, &mut self.physics.obs);
        obs.clear();
        obs.extend_from_slice(&d.qpos()[2..]);
        obs.extend_from_slice(d.qvel());
        obs.extend(d.cinert()[1..].iter().flatten());
        obs.extend(d.cvel()[1..].iter().flatten());
        obs.extend_from_slice(&d.qfrc_actuator()[6..]);
        obs.extend(d.cfrc_ext()[1..].iter().flatten());
    }

    fn healthy(&self) -> bool {
        healthy_height(self.physics.data.qpos()[2])
    }
}

fn healthy_height(z: f64) -> bool {
    HEALTHY_Z.0 < z && z < HEALTHY_Z.1
}

/// Whether an observation (`qpos[2:] ++ …`: the torso height first) is a terminal state: the
/// health rule on an observation, for states a model imagines.
pub(crate) fn terminal_observation(obs: &[f32]) -> bool {
    !healthy_height(f64::from(obs[0]))
}

impl Env for Humanoid {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn initial_state(&self, seed: u64) -> (Vec<f64>, Vec<f64>) {
        self.physics.noisy_initial_state(seed, RESET_NOISE)
    }

    fn reset_to(&mut self, qpos: &[f64], qvel: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        self.physics.reset_to(&self.spec, qpos, qvel, true)?;
        self.steps = 0;
        self.com = self.mass_center();
        self.read_obs();
        self.physics.emit(obs);
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        check_action(&self.spec, action)?;
        let before = self.com;
        self.physics.set_ctrl(action);
        for _ in 0..FRAME_SKIP {
            self.physics.data.step();
        }
        self.physics.data.rne_post_constraint();
        self.com = self.mass_center();
        let x_velocity = (self.com[0] - before[0]) / self.dt;
        let healthy = self.healthy();
        let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
        let healthy_reward = if healthy { HEALTHY_REWARD } else { 0.0 };
        let squares = &mut self.squares;
        squares.clear();
        squares.extend(self.physics.data.ctrl().iter().map(|c| c * c));
        let ctrl_cost = CTRL_COST_WEIGHT * numpy_sum(squares);
        squares.clear();
        squares.extend(self.physics.data.cfrc_ext().iter().flatten().map(|f| f * f));
        let contact_cost = (CONTACT_COST_WEIGHT * numpy_sum(squares)).min(CONTACT_COST_MAX);
        let reward = (forward_reward + healthy_reward) - (ctrl_cost + contact_cost);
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
        self.physics
            .snapshot(self.steps, &[&self.com[..], &self.physics.obs].concat())
    }

    fn restore(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        let (steps, extras) = self
            .physics
            .restore(&self.spec, state, 2 + self.spec.obs_dim)?;
        self.steps = steps;
        self.com = [extras[0], extras[1]];
        self.physics.obs.clear();
        self.physics.obs.extend_from_slice(&extras[2..]);
        self.physics.emit(obs);
        Ok(())
    }
}
