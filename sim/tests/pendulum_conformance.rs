//! Replays Gymnasium Pendulum-v1 trajectories (sim/fixtures/pendulum-v1.json, written by
//! scripts/pendulum_fixture.py) from the same initial state with the same actions and requires
//! bit-identical observations, rewards and flags.

use cash_sim::{Env, Pendulum};
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    gymnasium: String,
    episodes: Vec<Episode>,
}

#[derive(Deserialize)]
struct Episode {
    seed: u64,
    initial_state: Vec<f64>,
    actions: Vec<Vec<f32>>,
    observations: Vec<Vec<f32>>,
    states: Vec<Vec<f64>>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

#[test]
fn pendulum_matches_gymnasium_bit_for_bit() {
    let text = include_str!("../fixtures/pendulum-v1.json");
    let fixture: Fixture = serde_json::from_str(text).expect("fixture parses");
    assert!(
        fixture.gymnasium.starts_with('1'),
        "fixture from Gymnasium {}",
        fixture.gymnasium
    );
    assert_eq!(fixture.episodes.len(), 5);
    for ep in &fixture.episodes {
        let mut env = Pendulum::new();
        let mut obs = [0.0f32; 3];
        env.restore(&[ep.initial_state[0], ep.initial_state[1], 0.0], &mut obs)
            .unwrap();
        assert_eq!(
            obs.as_slice(),
            ep.observations[0].as_slice(),
            "seed {} reset",
            ep.seed
        );
        assert_eq!(ep.actions.len(), 200, "Gymnasium truncates at 200 steps");
        for (t, action) in ep.actions.iter().enumerate() {
            let out = env.step(action, &mut obs).unwrap();
            let at = format!("seed {} step {t}", ep.seed);
            assert_eq!(
                &env.snapshot()[..2],
                ep.states[t + 1].as_slice(),
                "{at} state"
            );
            assert_eq!(
                obs.as_slice(),
                ep.observations[t + 1].as_slice(),
                "{at} obs"
            );
            assert_eq!(
                out.reward.to_bits(),
                ep.rewards[t].to_bits(),
                "{at} reward {} vs {}",
                out.reward,
                ep.rewards[t]
            );
            assert_eq!(out.terminated, ep.terminated[t], "{at} terminated");
            assert_eq!(out.truncated, ep.truncated[t], "{at} truncated");
        }
    }
}
