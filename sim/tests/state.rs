//! Snapshot/restore, determinism and bad input, for every environment of the sim crate.

use cash_proto::config::EnvId;
use cash_sim::{make, Env, EnvError};

/// A fixed, varied action sequence spanning the control range and beyond.
fn action(t: usize, act_dim: usize, high: f32) -> Vec<f32> {
    (0..act_dim)
        .map(|i| ((t * act_dim + i) as f32 * 0.71).sin() * 1.3 * high)
        .collect()
}

/// Steps `n` times from the current state; stops early at the episode's end.
fn rollout(env: &mut dyn Env, from: usize, n: usize) -> Vec<(Vec<f32>, u64, bool, bool)> {
    let spec = env.spec().clone();
    let mut obs = vec![0.0; spec.obs_dim];
    let mut out = Vec::new();
    for t in from..from + n {
        let s = env
            .step(&action(t, spec.act_dim, spec.action_high[0]), &mut obs)
            .unwrap();
        out.push((obs.clone(), s.reward.to_bits(), s.terminated, s.truncated));
        if s.terminated || s.truncated {
            break;
        }
    }
    out
}

#[test]
fn restore_continues_exactly_and_the_same_seed_gives_the_same_trajectory() {
    for id in EnvId::ALL {
        let mut a = make(id, 1).unwrap();
        let mut obs = vec![0.0; a.spec().obs_dim];
        a.reset(42, &mut obs);
        // Somewhere mid-episode, where contacts and warm starts are in play.
        rollout(a.as_mut(), 0, 7);
        let snapshot = a.snapshot();
        let first = rollout(a.as_mut(), 7, 40);
        assert!(!first.is_empty(), "{id:?}");

        let mut b = make(id, 1).unwrap();
        b.reset(9, &mut obs);
        rollout(b.as_mut(), 100, 3);
        b.restore(&snapshot, &mut obs).unwrap();
        assert_eq!(b.snapshot(), snapshot, "{id:?}: snapshot after restore");
        assert_eq!(
            rollout(b.as_mut(), 7, 40),
            first,
            "{id:?}: rollout after restore"
        );

        let mut c = make(id, 1).unwrap();
        c.reset(42, &mut obs);
        rollout(c.as_mut(), 0, 7);
        assert_eq!(c.snapshot(), snapshot, "{id:?}: same seed, same state");
        let mut other = make(id, 1).unwrap();
        other.reset(43, &mut obs);
        assert_ne!(other.snapshot(), make_reset(id, 42), "{id:?}: seeds differ");
    }
}

fn make_reset(id: EnvId, seed: u64) -> Vec<f64> {
    let mut env = make(id, 1).unwrap();
    let mut obs = vec![0.0; env.spec().obs_dim];
    env.reset(seed, &mut obs);
    env.snapshot()
}

#[test]
fn non_finite_actions_and_states_are_refused_and_change_nothing() {
    for id in EnvId::ALL {
        let mut env = make(id, 1).unwrap();
        let spec = env.spec().clone();
        let mut obs = vec![0.0; spec.obs_dim];
        env.reset(1, &mut obs);
        rollout(env.as_mut(), 0, 3);
        let before = (env.snapshot(), obs.clone());
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut a = vec![0.0; spec.act_dim];
            a[spec.act_dim - 1] = bad;
            let err = env.step(&a, &mut obs).unwrap_err();
            assert!(
                matches!(err, EnvError::NonFiniteAction { index, .. } if index == spec.act_dim - 1),
                "{id:?}: {err}"
            );
        }
        assert!(env.step(&vec![0.0; spec.act_dim + 1], &mut obs).is_err());
        let mut bad_snapshot = before.0.clone();
        bad_snapshot[1] = f64::NAN;
        let err = env.restore(&bad_snapshot, &mut obs).unwrap_err();
        assert!(
            err.to_string().contains("snapshot[1] is NaN"),
            "{id:?}: {err}"
        );
        assert!(env.restore(&before.0[1..], &mut obs).is_err());
        let joints = env.joint_state();
        let err = env.reset_to(&joints, &[], &mut obs).unwrap_err();
        assert!(matches!(err, EnvError::JointState { .. }), "{id:?}: {err}");
        assert_eq!(
            (env.snapshot(), obs.clone()),
            before,
            "{id:?}: state untouched"
        );
    }
}

#[test]
fn actions_beyond_the_bounds_act_as_the_bound() {
    for id in EnvId::ALL {
        let spec = make(id, 1).unwrap().spec().clone();
        let mut wild = make(id, 1).unwrap();
        let mut clipped = make(id, 1).unwrap();
        let (mut o1, mut o2) = (vec![0.0; spec.obs_dim], vec![0.0; spec.obs_dim]);
        wild.reset(5, &mut o1);
        clipped.reset(5, &mut o2);
        for t in 0..5 {
            let a: Vec<f32> = (0..spec.act_dim)
                .map(|i| if (t + i) % 2 == 0 { 50.0 } else { -50.0 })
                .collect();
            let c: Vec<f32> = a
                .iter()
                .zip(spec.action_low.iter().zip(&spec.action_high))
                .map(|(x, (lo, hi))| x.clamp(*lo, *hi))
                .collect();
            let (s1, s2) = (wild.step(&a, &mut o1), clipped.step(&c, &mut o2));
            assert_eq!(o1, o2, "{id:?} step {t}");
            // Gymnasium's control costs use the action as given, so only the physics must agree.
            assert_eq!(s1.unwrap().terminated, s2.unwrap().terminated);
        }
    }
}

#[test]
fn a_diverged_simulation_ends_the_episode_with_an_error_and_reset_recovers() {
    for id in EnvId::ALL.into_iter().filter(|id| *id != EnvId::PendulumV1) {
        let mut env = make(id, 1).unwrap();
        let spec = env.spec().clone();
        let mut obs = vec![0.0; spec.obs_dim];
        env.reset(3, &mut obs);
        // Joint velocities beyond MuJoCo's 1e10 limit: the next step finds a bad state.
        let n_joint = env.joint_state().len();
        let mut snapshot = env.snapshot();
        for v in &mut snapshot[2..2 + n_joint] {
            *v = 1e12;
        }
        env.restore(&snapshot, &mut obs).unwrap();
        let err = env.step(&vec![0.0; spec.act_dim], &mut obs).unwrap_err();
        assert!(
            matches!(err, EnvError::Diverged { step: 1, .. }),
            "{id:?}: {err}"
        );
        assert!(err.to_string().contains("diverged"), "{err}");
        env.reset(3, &mut obs);
        assert!(
            env.step(&vec![0.0; spec.act_dim], &mut obs).is_ok(),
            "{id:?}"
        );
        assert!(obs.iter().all(|x| x.is_finite()));
    }
}
