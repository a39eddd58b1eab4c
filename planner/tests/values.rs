//! `cash-values` end to end: a TD-MPC run directory (fresh networks of small shapes, episodic on
//! Walker2d-v5, whose episodes end at a fall) is rolled out and every state's record is checked:
//! its step counts, its return-to-go against the recursion over the recorded rewards, the
//! model's outputs finite and its probabilities in [0, 1].

use std::process::Command;

use cash_proto::config::{Algorithm, EnvId};

mod common;
use common::{run_dir, run_tool};

/// The CSV's rows as (column name → value) maps.
fn rows(text: &str) -> Vec<std::collections::HashMap<String, String>> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines
        .map(|l| {
            header
                .iter()
                .map(|h| h.to_string())
                .zip(l.split(',').map(str::to_owned))
                .collect()
        })
        .collect()
}

#[test]
fn every_state_of_a_tdmpc_rollout_is_set_beside_what_followed() {
    let (states, stdout) = states_of(&[]);
    let f = |r: &std::collections::HashMap<String, String>, k: &str| -> f64 {
        r[k].parse().unwrap_or_else(|_| panic!("{k}: {:?}", r[k]))
    };
    // Each episode: steps counted from 0, steps_to_end down to 0, G_t = r_t + γ·G_{t+1}
    // (γ = 0.99, the default tdmpc.discount), and the model's outputs finite, p in [0, 1].
    for episode in ["0", "1"] {
        let ep: Vec<_> = states.iter().filter(|r| r["episode"] == episode).collect();
        assert!(
            !ep.is_empty() && ep.len() <= 40,
            "episode {episode}: {}",
            ep.len()
        );
        for (t, r) in ep.iter().enumerate() {
            assert_eq!(f(r, "step") as usize, t);
            assert_eq!(f(r, "steps_to_end") as usize, ep.len() - 1 - t);
            let next = ep.get(t + 1).map_or(0.0, |n| f(n, "return_to_go"));
            let g = f(r, "reward") + 0.99 * next;
            assert!(
                (f(r, "return_to_go") - g).abs() < 1e-6 * g.abs().max(1.0),
                "{r:?}"
            );
            for k in ["q_action", "q_policy", "action_gap", "reward_predicted"] {
                assert!(f(r, k).is_finite(), "{k}: {r:?}");
            }
            for k in ["fall_probability", "fall_probability_seen"] {
                assert!((0.0..=1.0).contains(&f(r, k)), "{k}: {r:?}");
            }
        }
        // An episode shorter than the 40 steps asked for ended in a fall.
        let fell = ep[0]["fell"] == "true";
        assert_eq!(fell, ep.len() < 40, "episode {episode}");
    }
    assert!(stdout.contains("| steps before the fall |"), "{stdout}");
    assert!(stdout.contains("episodes: "), "{stdout}");
}

/// `cash-values` on a fresh TD-MPC run of Walker2d-v5 (2 episodes of at most 40 steps), its
/// `extra` arguments added: the states' CSV and the markdown report.
fn states_of(extra: &[&str]) -> (Vec<std::collections::HashMap<String, String>>, String) {
    let tmp = tempfile::tempdir().unwrap();
    run_dir(tmp.path(), EnvId::Walker2dV5, Algorithm::Tdmpc);
    let csv = tmp.path().join("states.csv");
    let result = Command::new(env!("CARGO_BIN_EXE_cash-values"))
        .arg(tmp.path())
        .args(["--episodes", "2", "--max-steps", "40", "--csv"])
        .arg(&csv)
        .args(extra)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&result.stdout).into_owned();
    assert!(
        result.status.success(),
        "{extra:?}: {stdout}{}",
        String::from_utf8_lossy(&result.stderr)
    );
    (rows(&std::fs::read_to_string(&csv).unwrap()), stdout)
}

#[test]
fn with_prior_the_policy_prior_acts_and_without_it_the_planner() {
    // The executed action's distance from π's mean: 0 at every state with the prior acting,
    // and the planner's samples (std ≥ planner.min_std) depart from it.
    let gap =
        |r: &std::collections::HashMap<String, String>| -> f64 { r["action_gap"].parse().unwrap() };
    let (prior, _) = states_of(&["--prior"]);
    assert!(
        !prior.is_empty() && prior.iter().all(|r| gap(r) == 0.0),
        "{prior:?}"
    );
    let (planned, _) = states_of(&[]);
    assert!(planned.iter().all(|r| gap(r) > 0.0), "{planned:?}");
}

#[test]
fn a_run_that_plans_without_tdmpc_s_model_is_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    run_dir(tmp.path(), EnvId::Walker2dV5, Algorithm::Sac);
    let (ok, stderr) = run_tool(env!("CARGO_BIN_EXE_cash-values"), tmp.path(), &[]);
    assert!(
        !ok && stderr.contains("learner.algorithm is \"sac\""),
        "{stderr}"
    );
}

#[test]
fn no_episodes_or_no_steps_are_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    run_dir(tmp.path(), EnvId::Walker2dV5, Algorithm::Tdmpc);
    for flag in ["--episodes", "--max-steps"] {
        let (ok, stderr) = run_tool(env!("CARGO_BIN_EXE_cash-values"), tmp.path(), &[flag, "0"]);
        assert!(
            !ok && stderr.contains(&format!("{flag} must be at least 1")),
            "{flag}: {stderr}"
        );
    }
}
