//! Frames of a MuJoCo task's state, drawn offscreen by MuJoCo's own renderer (EGL, headless; the
//! Debian packages `libegl1` and `libegl-mesa0`, with `libgl1-mesa-dri` for a machine without a
//! GPU), from a camera that tracks the torso from the side as Gymnasium's and dm_control's
//! default views do. Feature `render`.

use cash_proto::config::EnvId;
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::physics::Physics;

/// An offscreen renderer for one task: its own model and data, set to the joint states it is
/// given (the environments' own physics is never touched).
pub struct Renderer {
    data: MjData<Box<MjModel>>,
    renderer: MjRenderer,
    width: usize,
    height: usize,
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer")
            .field("width", &self.width)
            .field("height", &self.height)
            .finish_non_exhaustive()
    }
}

/// The MJCF of a MuJoCo task; `None` for Pendulum, which is not simulated by MuJoCo.
fn task_xml(id: EnvId) -> Option<&'static str> {
    match id {
        EnvId::PendulumV1 => None,
        EnvId::Walker2dV5 => Some(crate::walker2d::XML),
        EnvId::HumanoidV5 => Some(crate::humanoid::XML),
        EnvId::DmcWalkerStand | EnvId::DmcWalkerWalk | EnvId::DmcWalkerRun => {
            Some(crate::dmc_walker::XML)
        }
    }
}

impl Renderer {
    /// A `width` × `height` renderer of task `id` (at most 640 × 480, MuJoCo's offscreen
    /// buffer). Fails, naming the cause, for a task without MuJoCo model or where no EGL
    /// device can be opened.
    pub fn new(id: EnvId, width: usize, height: usize) -> Result<Self, String> {
        let xml = task_xml(id)
            .ok_or_else(|| format!("{}: not a MuJoCo task, nothing to render", id.name()))?;
        if !(1..=640).contains(&width) || !(1..=480).contains(&height) {
            return Err(format!(
                "frame size {width} x {height}: each side from 1 to 640 x 480"
            ));
        }
        let data = Physics::load(xml, id.name())?.data;
        let torso = data
            .model()
            .name_to_id(MjtObjBase::mjOBJ_BODY, "torso")
            .ok_or_else(|| format!("{}: no body named torso to follow", id.name()))?;
        let mut camera = MjvCamera::new_tracking(torso);
        camera.distance = if id == EnvId::HumanoidV5 { 5.0 } else { 4.0 };
        camera.azimuth = 90.0;
        camera.elevation = -15.0;
        let renderer = MjRenderer::builder()
            .width(width as u32)
            .height(height as u32)
            .camera(camera)
            .build(data.model())
            .map_err(|e| {
                format!(
                    "offscreen rendering is not available ({e}); it needs EGL: \
                     apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri"
                )
            })?;
        Ok(Self {
            data,
            renderer,
            width,
            height,
        })
    }

    /// The frame size, width then height.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Draws the task at `joint_state` (qpos ++ qvel, as [`crate::Env::joint_state`] gives
    /// it) and returns the frame, RGB, row by row from the top.
    pub fn frame(&mut self, joint_state: &[f64]) -> Result<&[u8], String> {
        let (nq, nv) = (self.data.qpos().len(), self.data.qvel().len());
        if joint_state.len() != nq + nv {
            return Err(format!(
                "a joint state of {} values, the model has {nq} + {nv}",
                joint_state.len()
            ));
        }
        if joint_state.iter().any(|x| !x.is_finite()) {
            return Err("a joint state with non-finite values".into());
        }
        self.data.qpos_mut().copy_from_slice(&joint_state[..nq]);
        self.data.qvel_mut().copy_from_slice(&joint_state[nq..]);
        self.data.forward();
        self.renderer
            .sync_data(&mut self.data)
            .and_then(|()| self.renderer.render())
            .map_err(|e| format!("rendering failed: {e}"))?;
        self.renderer
            .rgb_flat()
            .ok_or_else(|| "the renderer holds no RGB frame".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::make;

    #[test]
    fn a_frame_shows_the_state_it_was_given() {
        for id in [EnvId::Walker2dV5, EnvId::HumanoidV5, EnvId::DmcWalkerWalk] {
            let mut renderer = Renderer::new(id, 160, 120).unwrap();
            let mut env = make(id, 1).unwrap();
            let mut obs = vec![0.0; env.spec().obs_dim];
            env.reset(0, &mut obs);
            let standing = renderer.frame(&env.joint_state()).unwrap().to_vec();
            assert_eq!(standing.len(), 160 * 120 * 3);
            let mean = standing.iter().map(|&b| f64::from(b)).sum::<f64>() / standing.len() as f64;
            let distinct = standing
                .chunks_exact(3)
                .collect::<std::collections::BTreeSet<_>>()
                .len();
            assert!(
                mean > 5.0 && distinct > 50,
                "{id:?}: a blank frame ({mean:.1}, {distinct} colours)"
            );
            // Another pose: the body bent at its first hinge after the root.
            let mut bent = env.joint_state();
            let root = if id == EnvId::HumanoidV5 { 7 } else { 3 };
            bent[root] += 1.0;
            let other = renderer.frame(&bent).unwrap();
            let changed = standing.iter().zip(other).filter(|(a, b)| a != b).count();
            assert!(
                changed > 100,
                "{id:?}: the bent pose changed {changed} bytes"
            );
            // The same state draws the same frame.
            assert_eq!(renderer.frame(&env.joint_state()).unwrap(), &standing[..]);
        }
    }

    #[test]
    fn what_cannot_be_drawn_is_refused_by_name() {
        let e = Renderer::new(EnvId::PendulumV1, 160, 120).unwrap_err();
        assert!(e.contains("not a MuJoCo task"), "{e}");
        let e = Renderer::new(EnvId::Walker2dV5, 1000, 120).unwrap_err();
        assert!(e.contains("frame size"), "{e}");
        let mut r = Renderer::new(EnvId::Walker2dV5, 16, 16).unwrap();
        assert!(r.frame(&[0.0; 3]).unwrap_err().contains("joint state of 3"));
        let mut nan = vec![0.0; r.data.qpos().len() + r.data.qvel().len()];
        nan[0] = f64::NAN;
        assert!(r.frame(&nan).unwrap_err().contains("non-finite"));
    }
}
