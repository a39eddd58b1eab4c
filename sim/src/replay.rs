//! Replays given initial states and actions and reports what our environments produce, so that
//! anyone can check them against trajectories of their own reference (the `cash-replay` command),
//! and our conformance tests against the committed fixtures.
//!
//! Input (JSON; other fields, such as a fixture's expected outputs, are ignored):
//! `{"env": "walker2d-v5", "action_repeat": 1, "episodes": [{"initial": {"qpos": [..],
//! "qvel": [..]}, "actions": [[..], ..]}]}`. Output, per episode: `observations` (the one after
//! the reset first, then one per step, float64 as the reference returns them), `states`
//! (qpos ++ qvel after each step), `rewards`, `terminated`, `truncated`, and `error` — set when a
//! step was refused or the episode ended before the actions did.

use cash_proto::config::EnvId;
use serde::{Deserialize, Serialize};

use crate::make;

/// Joint state an episode starts from (the reference's state right after its reset).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InitialState {
    /// Joint positions (MuJoCo's qpos; `[θ]` for Pendulum).
    pub qpos: Vec<f64>,
    /// Joint velocities (MuJoCo's qvel; `[θ̇]` for Pendulum).
    pub qvel: Vec<f64>,
}

/// One episode to replay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeInput {
    /// State after the reference's reset.
    pub initial: InitialState,
    /// Actions, one per step.
    pub actions: Vec<Vec<f32>>,
}

fn one() -> u32 {
    1
}

/// What to replay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayInput {
    /// Environment id as in run configs (`"walker2d-v5"`, `"dmc-walker-walk"`, …).
    pub env: String,
    /// Action repeat (default 1, the reference's own stepping).
    #[serde(default = "one")]
    pub action_repeat: u32,
    /// Episodes.
    pub episodes: Vec<EpisodeInput>,
}

/// What one episode produced.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutput {
    /// Observation after the reset, then after every step.
    pub observations: Vec<Vec<f64>>,
    /// qpos ++ qvel after every step.
    pub states: Vec<Vec<f64>>,
    /// Reward of every step.
    pub rewards: Vec<f64>,
    /// Terminal flag of every step.
    pub terminated: Vec<bool>,
    /// Time-limit flag of every step.
    pub truncated: Vec<bool>,
    /// Why the episode stopped short of its actions, if it did.
    pub error: Option<String>,
}

/// Everything replayed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayOutput {
    /// Environment id.
    pub env: String,
    /// MuJoCo version our environments run on.
    pub mujoco: String,
    /// One entry per input episode.
    pub episodes: Vec<EpisodeOutput>,
}

/// Replays every episode of `input`; fails only for an unknown environment or a bad repeat.
pub fn replay(input: &ReplayInput) -> Result<ReplayOutput, String> {
    let id: EnvId = input.env.parse()?;
    if !(1..=100).contains(&input.action_repeat) {
        return Err(format!(
            "action_repeat = {} must be 1 to 100",
            input.action_repeat
        ));
    }
    let mut env = make(id, input.action_repeat)?;
    let mut obs = vec![0.0f32; env.spec().obs_dim];
    let episodes = input
        .episodes
        .iter()
        .map(|episode| {
            let mut out = EpisodeOutput::default();
            if let Err(e) = env.reset_to(&episode.initial.qpos, &episode.initial.qvel, &mut obs) {
                out.error = Some(e.to_string());
                return out;
            }
            out.observations.push(env.observation_f64());
            for (t, action) in episode.actions.iter().enumerate() {
                let step = match env.step(action, &mut obs) {
                    Ok(step) => step,
                    Err(e) => {
                        out.error = Some(format!("step {t}: {e}"));
                        break;
                    }
                };
                out.observations.push(env.observation_f64());
                out.states.push(env.joint_state());
                out.rewards.push(step.reward);
                out.terminated.push(step.terminated);
                out.truncated.push(step.truncated);
                let left = episode.actions.len() - t - 1;
                if (step.terminated || step.truncated) && left > 0 {
                    out.error = Some(format!(
                        "the episode ended at step {t}; {left} actions were not applied"
                    ));
                    break;
                }
            }
            out
        })
        .collect();
    Ok(ReplayOutput {
        env: id.name().to_owned(),
        mujoco: crate::MUJOCO_VERSION.to_owned(),
        episodes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_episodes_say_what_is_wrong_and_the_others_still_replay() {
        let input: ReplayInput = serde_json::from_str(
            r#"{"env": "pendulum-v1", "episodes": [
                {"initial": {"qpos": [0.5], "qvel": [0.0]}, "actions": [[1.0], [0.5, 0.5]]},
                {"initial": {"qpos": [0.5, 1.0], "qvel": [0.0]}, "actions": [[1.0]]},
                {"initial": {"qpos": [0.5], "qvel": [0.0]}, "actions": [[1.0], [0.0]]}
            ]}"#,
        )
        .unwrap();
        let out = replay(&input).unwrap();
        assert_eq!(out.episodes[0].rewards.len(), 1);
        let e0 = out.episodes[0].error.as_deref().unwrap();
        assert!(
            e0.contains("step 1") && e0.contains("2 values, expected 1"),
            "{e0}"
        );
        let e1 = out.episodes[1].error.as_deref().unwrap();
        assert!(e1.contains("2 qpos"), "{e1}");
        assert_eq!(out.episodes[2].error, None);
        assert_eq!(out.episodes[2].observations.len(), 3);
        assert_eq!(out.episodes[0].rewards[0], out.episodes[2].rewards[0]);

        let unknown = ReplayInput {
            env: "walker3d".into(),
            ..input
        };
        assert!(replay(&unknown).unwrap_err().contains("dmc-walker-walk"));
    }
}
