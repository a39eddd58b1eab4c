//! Replays the reference trajectories in sim/fixtures (written by scripts/reference_fixtures.py
//! from Gymnasium 1.2.3 and dm_control 1.0.50 on MuJoCo 3.17.0) through `cash_sim::replay` — the
//! same code as the `cash-replay` command — from the reference's state after reset with its
//! actions, and requires the same observations, joint states, rewards and flags.
//!
//! Everything is bit-identical except dm_control's rewards: dm_control computes their Gaussian
//! fall-off with NumPy's `exp`, which on CPUs with AVX-512 is NumPy's own vectorised routine and
//! differs from the C library's `exp` (ours, and NumPy's own on other CPUs) by one unit in the last
//! place for about 5 % of arguments. Those rewards (in [0, 1]) may differ by 2 ulps of 1 (1 seen).

use cash_sim::replay::{replay, ReplayInput};
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    env: String,
    reference: String,
    mujoco: String,
    episodes: Vec<Expected>,
}

#[derive(Deserialize)]
struct Expected {
    seed: u64,
    observations: Vec<Vec<f64>>,
    states: Vec<Vec<f64>>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

/// Replays fixture `name`; rewards may differ by `reward_tolerance` (absolute). Returns the
/// largest reward difference seen and the number of steps.
fn conform(name: &str, reward_tolerance: f64) -> (f64, usize) {
    let path = format!("{}/fixtures/{name}.json", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let fixture: Fixture = serde_json::from_str(&text).unwrap();
    let input: ReplayInput = serde_json::from_str(&text).unwrap();
    assert_eq!(
        (fixture.env.as_str(), fixture.mujoco.as_str()),
        (name, "3.17.0")
    );
    let ours = replay(&input).unwrap();
    assert_eq!(ours.episodes.len(), fixture.episodes.len());
    let (mut worst, mut steps) = (0.0f64, 0);
    for (want, got) in fixture.episodes.iter().zip(&ours.episodes) {
        let at = format!("{name} seed {} ({})", want.seed, fixture.reference);
        assert_eq!(got.error, None, "{at}");
        assert_eq!(
            got.rewards.len(),
            want.rewards.len(),
            "{at}: episode length"
        );
        assert_eq!(
            got.observations[0], want.observations[0],
            "{at}: reset observation"
        );
        for t in 0..want.rewards.len() {
            assert_eq!(got.states[t], want.states[t], "{at} step {t}: qpos ++ qvel");
            assert_eq!(
                got.observations[t + 1],
                want.observations[t + 1],
                "{at} step {t}: observation"
            );
            let diff = (got.rewards[t] - want.rewards[t]).abs();
            assert!(
                diff <= reward_tolerance,
                "{at} step {t}: reward {} vs {} (difference {diff:e})",
                got.rewards[t],
                want.rewards[t]
            );
            worst = worst.max(diff);
            let flags = (got.terminated[t], got.truncated[t]);
            assert_eq!(
                flags,
                (want.terminated[t], want.truncated[t]),
                "{at} step {t}: flags"
            );
        }
        steps += want.rewards.len();
    }
    (worst, steps)
}

#[test]
fn pendulum_v1_matches_gymnasium_bit_for_bit() {
    assert_eq!(conform("pendulum-v1", 0.0), (0.0, 1000));
}

#[test]
fn walker2d_v5_matches_gymnasium_bit_for_bit() {
    assert_eq!(conform("walker2d-v5", 0.0).0, 0.0);
}

#[test]
fn humanoid_v5_matches_gymnasium_bit_for_bit() {
    assert_eq!(conform("humanoid-v5", 0.0).0, 0.0);
}

/// See the module comment: NumPy's AVX-512 `exp` against the C library's.
const DMC_REWARD_TOLERANCE: f64 = 2.0 * f64::EPSILON;

#[test]
fn dmc_walker_stand_matches_dm_control() {
    let (worst, steps) = conform("dmc-walker-stand", DMC_REWARD_TOLERANCE);
    assert_eq!(steps, 2000, "two full 1000-step episodes");
    eprintln!("dmc-walker-stand: largest reward difference {worst:e}");
}

#[test]
fn dmc_walker_walk_matches_dm_control() {
    let (worst, steps) = conform("dmc-walker-walk", DMC_REWARD_TOLERANCE);
    assert_eq!(steps, 1000);
    eprintln!("dmc-walker-walk: largest reward difference {worst:e}");
}

#[test]
fn dmc_walker_run_matches_dm_control() {
    let (worst, steps) = conform("dmc-walker-run", DMC_REWARD_TOLERANCE);
    assert_eq!(steps, 1000);
    eprintln!("dmc-walker-run: largest reward difference {worst:e}");
}
