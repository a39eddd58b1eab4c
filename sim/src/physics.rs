//! What every MuJoCo environment shares: loading a model, applying an action as controls, the
//! full physics state for snapshots, and noticing a diverged simulation.
//!
//! A snapshot is `[episode step, MuJoCo's mjSTATE_INTEGRATION state, environment extras]`.
//! mjSTATE_INTEGRATION is everything `mj_step` reads (time, qpos, qvel, act, warm-start
//! accelerations, controls, applied forces, …), so stepping from a restored snapshot repeats the
//! original trajectory bit for bit. The extras are what an environment derived from the previous
//! step and cannot recompute from the state (Humanoid's centre of mass before the step, say).

use std::sync::Once;

use mujoco_rs::mujoco_c::{mjtDisableBit, mjtState, mjtWarning};
use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};

use crate::{check_finite, snapshot_step, EnvError, EnvSpec};

/// The state `mj_step` depends on.
const STATE: u32 = mjtState::mjSTATE_INTEGRATION as u32;

/// Warnings MuJoCo raises when the state holds NaN, infinities or values beyond 1e10. MuJoCo
/// then resets the data to the model's initial pose, so the episode cannot go on.
const DIVERGENCE: [(mjtWarning, &str); 3] = [
    (mjtWarning::mjWARN_BADQPOS, "joint positions"),
    (mjtWarning::mjWARN_BADQVEL, "joint velocities"),
    (mjtWarning::mjWARN_BADQACC, "joint accelerations"),
];

/// MuJoCo's default log handler writes MUJOCO_LOG.TXT into the working directory and prints
/// to stdout, where it would break a process's JSON log. Divergence is read from the warning
/// counters and reported through tracing instead.
fn quiet_mujoco_log() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let config = mujoco_rs::wrappers::mj_logging::log_config()
            .with_logto_file(false)
            .with_logto_console(false);
        // SAFETY: runs once, before this process's first model exists (Once orders it before
        // every later load), so no MuJoCo call reads the configuration meanwhile.
        unsafe { mujoco_rs::wrappers::mj_logging::set_log_config(config) };
    });
}

/// A MuJoCo model and its data, stepped by one thread.
pub(crate) struct Physics {
    pub(crate) data: MjData<Box<MjModel>>,
    /// The model's initial joint positions (`qpos0`) and zero velocities.
    pub(crate) init_qpos: Vec<f64>,
    pub(crate) init_qvel: Vec<f64>,
    /// The environment's current float64 observation (each environment fills it; one buffer, so
    /// a step allocates nothing).
    pub(crate) obs: Vec<f64>,
    warnings_seen: [i32; DIVERGENCE.len()],
}

impl Physics {
    /// Compiles `xml` (`name` is its file, for the error message).
    pub(crate) fn load(xml: &str, name: &str) -> Result<Self, String> {
        quiet_mujoco_log();
        let model = MjModel::from_xml_string(xml).map_err(|e| format!("{name}: {e:?}"))?;
        let data = MjData::new(Box::new(model));
        Ok(Self {
            init_qpos: data.qpos().to_vec(),
            init_qvel: data.qvel().to_vec(),
            data,
            obs: Vec::new(),
            warnings_seen: [0; DIVERGENCE.len()],
        })
    }

    /// Gymnasium's reset: the initial pose and velocities, each value plus uniform noise in
    /// ±`scale` (from our seeded generator; Gymnasium's draws from NumPy's PCG64).
    pub(crate) fn noisy_initial_state(&self, seed: u64, scale: f64) -> (Vec<f64>, Vec<f64>) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut noisy = |init: &[f64]| -> Vec<f64> {
            init.iter()
                .map(|x| x + rng.random_range(-scale..scale))
                .collect()
        };
        (noisy(&self.init_qpos), noisy(&self.init_qvel))
    }

    /// qpos ++ qvel.
    pub(crate) fn joint_state(&self) -> Vec<f64> {
        [self.data.qpos(), self.data.qvel()].concat()
    }

    /// The actuators' control ranges, as an [`EnvSpec`]'s action bounds.
    pub(crate) fn control_bounds(&self) -> (Vec<f32>, Vec<f32>) {
        self.data
            .model()
            .actuator_ctrlrange()
            .iter()
            .map(|r| (r[0] as f32, r[1] as f32))
            .unzip()
    }

    /// Writes `action` into the controls. MuJoCo clamps them to the control range while
    /// stepping, as it does for Gymnasium and dm_control.
    pub(crate) fn set_ctrl(&mut self, action: &[f32]) {
        for (c, a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *c = f64::from(*a);
        }
    }

    /// Starts from joint state (`qpos`, `qvel`) the way Gymnasium and dm_control reset: data
    /// reset to defaults, the joint state written, then `mj_forward` (with actuation off for
    /// dm_control, whose `after_reset` disables it).
    pub(crate) fn reset_to(
        &mut self,
        spec: &EnvSpec,
        qpos: &[f64],
        qvel: &[f64],
        actuation: bool,
    ) -> Result<(), EnvError> {
        let (nq, nv) = (self.init_qpos.len(), self.init_qvel.len());
        if qpos.len() != nq || qvel.len() != nv {
            return Err(EnvError::JointState {
                env: spec.id,
                expected: (nq, nv),
                got: (qpos.len(), qvel.len()),
            });
        }
        check_finite(spec, "joint state", qpos.iter().chain(qvel))?;
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        let flags = self.data.model_opt().disableflags;
        if !actuation {
            self.data.model_opt_mut().disableflags = flags | mjtDisableBit::mjDSBL_ACTUATION as i32;
        }
        self.warnings_seen = self.warning_counts();
        self.data.forward();
        self.data.model_opt_mut().disableflags = flags;
        match self.flagged() {
            Some(what) => Err(EnvError::Diverged {
                env: spec.id,
                step: 0,
                what,
            }),
            None => Ok(()),
        }
    }

    /// Length of the physics part of a snapshot.
    pub(crate) fn state_len(&self) -> usize {
        self.data.model().state_size(STATE)
    }

    /// Appends `[step, physics state, extras]` to an empty `out`.
    pub(crate) fn snapshot(&self, step: u32, extras: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; 1 + self.state_len() + extras.len()];
        out[0] = f64::from(step);
        let n = self.data.read_state_into(STATE, &mut out[1..]);
        out[1 + n..].copy_from_slice(extras);
        out
    }

    /// Restores a snapshot with `n_extras` extras; returns the step count and the extras.
    pub(crate) fn restore<'s>(
        &mut self,
        spec: &EnvSpec,
        snapshot: &'s [f64],
        n_extras: usize,
    ) -> Result<(u32, &'s [f64]), EnvError> {
        let n = self.state_len();
        if snapshot.len() != 1 + n + n_extras {
            return Err(EnvError::Snapshot {
                env: spec.id,
                expected: 1 + n + n_extras,
                got: snapshot.len(),
            });
        }
        check_finite(spec, "snapshot", snapshot)?;
        let step = snapshot_step(spec, snapshot[0])?;
        self.data
            .set_state(&snapshot[1..1 + n], STATE)
            .map_err(|e| EnvError::Physics {
                env: spec.id,
                detail: e.to_string(),
            })?;
        self.warnings_seen = self.warning_counts();
        Ok((step, &snapshot[1 + n..]))
    }

    fn warning_counts(&self) -> [i32; DIVERGENCE.len()] {
        let warnings = self.data.warning();
        DIVERGENCE.map(|(w, _)| warnings[w as usize].number)
    }

    /// The quantity MuJoCo flagged as bad since the last call (or reset/restore), if any.
    fn flagged(&mut self) -> Option<&'static str> {
        let counts = self.warning_counts();
        let flagged = DIVERGENCE
            .iter()
            .zip(counts.iter().zip(self.warnings_seen))
            .find(|(_, (now, before))| *now > before)
            .map(|((_, what), _)| *what);
        self.warnings_seen = counts;
        flagged
    }

    /// Ends a step whose observation is in [`Physics::obs`]: fails with [`EnvError::Diverged`]
    /// when MuJoCo flagged a bad state or the observation or reward is not finite; otherwise
    /// writes the observation into the agent's `out`.
    pub(crate) fn finish_step(
        &mut self,
        spec: &EnvSpec,
        step: u32,
        reward: f64,
        out: &mut [f32],
    ) -> Result<(), EnvError> {
        let bad_values = !(reward.is_finite() && self.obs.iter().all(|v| v.is_finite()));
        let what = self
            .flagged()
            .or_else(|| bad_values.then_some("observation or reward"));
        if let Some(what) = what {
            return Err(EnvError::Diverged {
                env: spec.id,
                step,
                what,
            });
        }
        self.emit(out);
        Ok(())
    }

    /// Writes [`Physics::obs`] into an agent's float32 buffer.
    pub(crate) fn emit(&self, out: &mut [f32]) {
        for (o, v) in out.iter_mut().zip(&self.obs) {
            *o = *v as f32;
        }
    }
}

/// `np.sum` of a contiguous float64 array, in NumPy's summation order (pairwise, eight
/// accumulators per 128-value block), so that sums of more than seven terms match it bit for
/// bit. Checked against NumPy 2.4 for lengths 14, 17 and 84 (the Humanoid's bodies, controls
/// and contact forces).
pub(crate) fn numpy_sum(v: &[f64]) -> f64 {
    let n = v.len();
    if n < 8 {
        v.iter().fold(0.0, |s, x| s + x)
    } else if n <= 128 {
        let mut r = [0.0; 8];
        r.copy_from_slice(&v[..8]);
        let blocks_end = n - n % 8;
        for chunk in v[8..blocks_end].chunks_exact(8) {
            for (acc, x) in r.iter_mut().zip(chunk) {
                *acc += x;
            }
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for x in &v[blocks_end..] {
            res += x;
        }
        res
    } else {
        let half = (n / 2) - (n / 2) % 8;
        numpy_sum(&v[..half]) + numpy_sum(&v[half..])
    }
}
