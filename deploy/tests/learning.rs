//! Quick learning checks of the whole system on Pendulum-v1, each a shipped config with a smaller
//! budget run through the supervisor, whose deterministic evaluation must rise far above a random
//! policy's (about −1 200 to −1 600):
//! - SAC (deploy/configs/sac-pendulum.toml) after 5 000 env steps — the full 20 000-step run
//!   reaches about −150;
//! - TD-MPC in planner mode (deploy/configs/tdmpc-pendulum.toml) after 6 000 env steps — the full
//!   10 000-step run reached −139.8 at 6 000 (docs/results.md);
//!
//! and CASH (deploy/configs/cash-pendulum.toml) with that trained TD-MPC policy and an adversarial
//! copy of it (its Q negated) in the store, beside an online policy that learns too slowly to
//! matter (one update per 20 transitions: its Q stays near TD-MPC2's zero start, which ties every
//! candidate): the trained policy must act most of the time, the adversary almost never, and the
//! training episodes must show it.

use std::path::Path;

use cash_cache_server::store::{Entry, Store};

mod common;

/// Runs shipped config `name` with `edits` (each `(from, to)` must apply), its runs in
/// `tmp`/runs, and returns the last evaluation return the supervisor reported.
fn last_evaluation(tmp: &Path, name: &str, edits: &[(&str, &str)], run_id: &str) -> (f64, String) {
    let config = tmp.join(format!("{run_id}.toml"));
    let path = format!("{}/configs/{name}", env!("CARGO_MANIFEST_DIR"));
    let mut text = std::fs::read_to_string(path).unwrap();
    let runs_dir = format!("runs_dir = \"{}\"", tmp.join("runs").display());
    for (from, to) in edits
        .iter()
        .copied()
        .chain([("runs_dir = \"runs\"", &*runs_dir)])
    {
        assert!(text.contains(from), "{name} no longer holds `{from}`");
        text = text.replace(from, to);
    }
    std::fs::write(&config, text).unwrap();
    let stdout = common::run_to_end(&config, run_id);
    let eval: f64 = stdout
        .split("last evaluation return ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no evaluation in {stdout}"));
    (eval, stdout)
}

#[test]
fn sac_learns_pendulum_through_the_supervisor() {
    let tmp = tempfile::tempdir().unwrap();
    let (eval, stdout) = last_evaluation(
        tmp.path(),
        "sac-pendulum.toml",
        &[
            ("total_env_steps = 20000", "total_env_steps = 5000"),
            ("eval_every = 2000", "eval_every = 5000"),
        ],
        &format!("tlearn{}", std::process::id()),
    );
    assert!(
        eval > -700.0,
        "evaluation return {eval} after 5000 steps: {stdout}"
    );
}

#[test]
fn tdmpc_learns_pendulum_and_cash_follows_it_from_the_cache() {
    let tmp = tempfile::tempdir().unwrap();
    let tdmpc_id = format!("ttdlearn{}", std::process::id());
    let (eval, stdout) = last_evaluation(
        tmp.path(),
        "tdmpc-pendulum.toml",
        &[
            ("total_env_steps = 10000", "total_env_steps = 6000"),
            ("eval_every = 2000", "eval_every = 6000"),
        ],
        &tdmpc_id,
    );
    assert!(
        eval > -700.0,
        "evaluation return {eval} after 6000 steps: {stdout}"
    );

    // The store: the trained policy, and an adversary whose Q is the trained one's negated.
    let store_dir = tmp.path().join("store");
    let mut store = Store::open(&store_dir).unwrap().0;
    let run = tmp.path().join("runs").join(&tdmpc_id);
    let (trained, _) = store
        .insert_from_run(&run, None, "pendulum-tdmpc", None)
        .unwrap();
    let (entry, policy) = store.get(trained).unwrap();
    let entry = Entry {
        name: "adversary".into(),
        ..entry.clone()
    };
    let tensors = policy.q_negated_tensors().unwrap();
    let adversary = store.insert(entry, tensors).unwrap();

    let cash_id = format!("tcashlearn{}", std::process::id());
    let store_line = format!("dir = \"{}\"", store_dir.display());
    let (_, stdout) = last_evaluation(
        tmp.path(),
        "cash-pendulum.toml",
        &[
            ("total_env_steps = 10000", "total_env_steps = 2000"),
            ("seed_steps = 1000", "seed_steps = 200"),
            (
                "updates_per_transition = 1.0",
                "updates_per_transition = 0.05",
            ),
            ("online = \"planner\"", "online = \"policy\""),
            ("dir = \"cache\"", &store_line),
        ],
        &cash_id,
    );
    let cash_run = tmp.path().join("runs").join(&cash_id);
    let log = std::fs::read_to_string(cash_run.join("cash-decisions-0.csv")).unwrap();
    let mut rows = log.lines();
    assert_eq!(rows.next(), Some(cash_actor::DECISION_LOG_HEADER));
    let chosen: Vec<u64> = rows
        .map(|r| r.split(',').nth(2).unwrap().parse().unwrap())
        .collect();
    let share = |id: u64| chosen.iter().filter(|&&c| c == id).count() as f64 / chosen.len() as f64;
    assert!(chosen.len() >= 50, "{} decisions: {stdout}", chosen.len());
    eprintln!(
        "CASH on Pendulum: trained {:.2}, adversary {:.2}, online {:.2} of {} decisions",
        share(trained),
        share(adversary),
        share(0),
        chosen.len()
    );
    assert!(
        share(trained) > 0.5 && share(adversary) < 0.1,
        "trained {:.2}, adversary {:.2}, online {:.2} of {} decisions",
        share(trained),
        share(adversary),
        share(0),
        chosen.len()
    );
    // Training episodes after the random first one: the trained policy's, far above random.
    let metrics = std::fs::read_to_string(cash_run.join("metrics.csv")).unwrap();
    let returns: Vec<f64> = metrics
        .lines()
        .filter(|l| l.split(',').nth(1) == Some("episode"))
        .skip(1)
        .map(|l| l.split(',').nth(5).unwrap().parse().unwrap())
        .collect();
    let mean = returns.iter().sum::<f64>() / returns.len() as f64;
    assert!(
        returns.len() >= 8 && mean > -700.0,
        "training returns under CASH {returns:?}"
    );
}
