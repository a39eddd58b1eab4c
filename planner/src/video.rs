//! `cash-video`: a run's policy rolled out as its evaluations do ([`crate::rollout`]), drawn by MuJoCo's offscreen renderer ([`cash_sim::render`]) with the episode, step and
//! return on each frame, and encoded by ffmpeg (Debian's package; H.264 MP4, or a GIF when the
//! output ends in `.gif`).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

use anyhow::Context;
use cash_proto::config::EnvId;
use cash_sim::render::Renderer;
use plotters::prelude::*;

use crate::rollout::{RolloutArgs, RunPolicy};

/// What to record.
#[derive(Debug, Clone)]
pub struct VideoOptions {
    /// The run, checkpoint, episode length and first seed.
    pub rollout: RolloutArgs,
    /// Episodes, one after the other.
    pub episodes: u32,
    /// The output file; `<run_dir>/videos/learner-<updates>.mp4` when `None`.
    pub out: Option<PathBuf>,
    /// Frame width and height.
    pub size: (usize, usize),
}

/// What was recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSummary {
    /// The video file.
    pub out: PathBuf,
    /// Frames written.
    pub frames: usize,
    /// Frames per second of simulated time.
    pub fps: u32,
    /// Each episode's return.
    pub returns: Vec<f64>,
}

/// Simulated seconds per env step of each MuJoCo task, as its reference defines it: Gymnasium's
/// frame skip × timestep (Walker2d-v5 4 × 0.002 s, Humanoid-v5 5 × 0.003 s), dm_control's
/// walker control timestep (0.025 s).
fn step_seconds(id: EnvId) -> f64 {
    match id {
        EnvId::Walker2dV5 => 0.008,
        EnvId::HumanoidV5 => 0.015,
        EnvId::PendulumV1 => 0.05,
        EnvId::DmcWalkerStand | EnvId::DmcWalkerWalk | EnvId::DmcWalkerRun => 0.025,
    }
}

/// Most frames per second written; faster tasks draw every k-th step.
const MAX_FPS: f64 = 60.0;

/// Rolls the run's policy out and writes the video (see the module documentation).
pub fn record(options: &VideoOptions) -> anyhow::Result<VideoSummary> {
    let (mut policy, mut env) = RunPolicy::open(&options.rollout)?;
    let (id, repeat) = (policy.config.env.id, policy.config.env.action_repeat);
    let mut renderer =
        Renderer::new(id, options.size.0, options.size.1).map_err(anyhow::Error::msg)?;

    let per_step = step_seconds(id) * f64::from(repeat);
    let stride = (MAX_FPS * per_step).recip().ceil().max(1.0) as u32;
    let fps = (1.0 / (per_step * f64::from(stride))).round().max(1.0) as u32;
    let out = match &options.out {
        Some(out) => out.clone(),
        None => {
            let stem = policy
                .checkpoint
                .file_stem()
                .map_or("learner".into(), |s| s.to_string_lossy());
            options
                .rollout
                .run_dir
                .join("videos")
                .join(format!("{stem}.mp4"))
        }
    };
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", parent.display()))?;
    }
    let mut encoder = Encoder::start(&out, options.size, fps)?;
    let spec = env.spec();
    let limit = options.rollout.max_steps.unwrap_or(spec.max_episode_steps);
    let mut obs = vec![0.0f32; spec.obs_dim];
    let mut returns = Vec::new();
    for episode in 0..options.episodes {
        env.reset(options.rollout.seed + u64::from(episode), &mut obs);
        policy.episode_started();
        let mut ret = 0.0;
        for step in 0..limit {
            if step % stride == 0 {
                let caption = format!("episode {}  step {step}  return {ret:.1}", episode + 1);
                draw(&mut encoder, &mut renderer, env.as_ref(), &caption)?;
            }
            let (_, outcome) = policy.step(env.as_mut(), &mut obs)?;
            ret += outcome.reward;
            if outcome.terminated || outcome.truncated {
                break;
            }
        }
        let caption = format!("episode {}  end  return {ret:.1}", episode + 1);
        draw(&mut encoder, &mut renderer, env.as_ref(), &caption)?;
        returns.push(ret);
    }
    let frames = encoder.finish()?;
    Ok(VideoSummary {
        out,
        frames,
        fps,
        returns,
    })
}

/// Draws `env`'s state with `caption` and hands the frame to the encoder.
fn draw(
    encoder: &mut Encoder,
    renderer: &mut Renderer,
    env: &dyn cash_sim::Env,
    caption: &str,
) -> anyhow::Result<()> {
    let rgb = renderer
        .frame(&env.joint_state())
        .map_err(anyhow::Error::msg)?;
    encoder.frame(rgb, caption)
}

/// Fonts searched for the caption, in order; without any the frames carry no caption.
const FONTS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSansMono.ttf",
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
];

/// ffmpeg reading raw RGB frames on its standard input.
struct Encoder {
    child: Child,
    stdin: Option<ChildStdin>,
    size: (usize, usize),
    frame: Vec<u8>,
    frames: usize,
    captions: bool,
}

impl Encoder {
    fn start(out: &Path, size: (usize, usize), fps: u32) -> anyhow::Result<Self> {
        let gif = out.extension().is_some_and(|e| e == "gif");
        let mut command = Command::new("ffmpeg");
        command
            .args([
                "-y",
                "-loglevel",
                "error",
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgb24",
            ])
            .args(["-s", &format!("{}x{}", size.0, size.1)])
            .args(["-framerate", &fps.to_string(), "-i", "-"]);
        if gif {
            command.args(["-f", "gif"]);
        } else {
            // yuv420p, the pixel format every player reads; H.264 wants even sides.
            command.args(["-c:v", "libx264", "-pix_fmt", "yuv420p"]);
            command.args(["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2"]);
        }
        let mut child = command
            .arg(out)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                anyhow::anyhow!(
                    "cannot start ffmpeg ({e}): the video is encoded by ffmpeg (apt-get install ffmpeg)"
                )
            })?;
        let captions = FONTS.iter().any(|path| {
            std::fs::read(path).is_ok_and(|bytes| {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            })
        });
        Ok(Self {
            stdin: child.stdin.take(),
            child,
            size,
            frame: Vec::new(),
            frames: 0,
            captions,
        })
    }

    /// Writes one frame (RGB rows from the top) with `caption` drawn in its top-left corner.
    fn frame(&mut self, rgb: &[u8], caption: &str) -> anyhow::Result<()> {
        self.frame.clear();
        self.frame.extend_from_slice(rgb);
        if self.captions {
            let (w, h) = self.size;
            let area = BitMapBackend::with_buffer(&mut self.frame, (w as u32, h as u32))
                .into_drawing_area();
            let style = ("sans-serif", (h / 18).max(10) as u32)
                .into_font()
                .color(&WHITE);
            area.draw_text(caption, &style, (6, 4))
                .map_err(|e| anyhow::anyhow!("drawing the caption: {e}"))?;
            area.present()
                .map_err(|e| anyhow::anyhow!("drawing the caption: {e}"))?;
        }
        let stdin = self.stdin.as_mut().context("ffmpeg's input is closed")?;
        stdin
            .write_all(&self.frame)
            .context("ffmpeg stopped reading frames")?;
        self.frames += 1;
        Ok(())
    }

    /// Closes ffmpeg's input and waits for the file; returns the frames written.
    fn finish(mut self) -> anyhow::Result<usize> {
        drop(self.stdin.take());
        let out = self.child.wait_with_output()?;
        anyhow::ensure!(
            out.status.success(),
            "ffmpeg failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
        Ok(self.frames)
    }
}
