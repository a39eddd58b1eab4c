//! Replays Gymnasium Walker2d-v5 trajectories (sim/fixtures/walker2d-v5.json, written by
//! scripts/walker2d_fixture.py with the same MuJoCo 3.17.0) from the same state after reset with
//! the same actions, and requires bit-identical float64 states and observations, rewards and flags.

use cash_sim::{Env, Walker2d};
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    mujoco: String,
    episodes: Vec<Episode>,
}

#[derive(Deserialize)]
struct Initial {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}

#[derive(Deserialize)]
struct Episode {
    seed: u64,
    initial: Initial,
    actions: Vec<Vec<f32>>,
    observations: Vec<Vec<f64>>,
    states: Vec<Vec<f64>>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

#[test]
fn walker2d_matches_gymnasium_bit_for_bit() {
    let fixture: Fixture =
        serde_json::from_str(include_str!("../fixtures/walker2d-v5.json")).unwrap();
    assert_eq!(fixture.mujoco, "3.17.0");
    assert_eq!(fixture.episodes.len(), 5);
    for ep in &fixture.episodes {
        let mut env = Walker2d::new().unwrap();
        let mut obs = vec![0.0f32; env.spec().obs_dim];
        let mut state = ep.initial.qpos.clone();
        state.extend(&ep.initial.qvel);
        state.push(0.0);
        env.restore(&state, &mut obs).unwrap();
        assert_eq!(
            env.observation_f64(),
            ep.observations[0],
            "seed {} reset",
            ep.seed
        );
        for (t, action) in ep.actions.iter().enumerate() {
            let out = env.step(action, &mut obs).unwrap();
            let at = format!("seed {} step {t}", ep.seed);
            let snap = env.snapshot();
            assert_eq!(
                &snap[..snap.len() - 1],
                ep.states[t].as_slice(),
                "{at} state"
            );
            assert_eq!(env.observation_f64(), ep.observations[t + 1], "{at} obs");
            let as_f32: Vec<f32> = ep.observations[t + 1].iter().map(|&v| v as f32).collect();
            assert_eq!(obs, as_f32, "{at} f32 obs");
            assert_eq!(
                out.reward.to_bits(),
                ep.rewards[t].to_bits(),
                "{at} reward {} vs {}",
                out.reward,
                ep.rewards[t]
            );
            assert_eq!(
                (out.terminated, out.truncated),
                (ep.terminated[t], ep.truncated[t]),
                "{at} flags"
            );
        }
    }
}
