//! Quick learning checks of the whole system on Pendulum-v1, each a shipped config with a smaller
//! budget run through the supervisor, whose deterministic evaluation must rise far above a random
//! policy's (about −1 200 to −1 600):
//! - SAC (deploy/configs/sac-pendulum.toml) after 5 000 env steps — the full 20 000-step run
//!   reaches about −150;
//! - TD-MPC in planner mode (deploy/configs/tdmpc-pendulum.toml) after 6 000 env steps — the full
//!   10 000-step run reached −139.8 at 6 000 (docs/results.md).

mod common;

/// Runs shipped config `name` with `edits` (each `(from, to)` must apply) and returns the last
/// evaluation return the supervisor reported.
fn last_evaluation(name: &str, edits: &[(&str, &str)], run_id: &str) -> (f64, String) {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("quick.toml");
    let path = format!("{}/configs/{name}", env!("CARGO_MANIFEST_DIR"));
    let mut text = std::fs::read_to_string(path).unwrap();
    let runs_dir = format!("runs_dir = \"{}\"", tmp.path().join("runs").display());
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
    let (eval, stdout) = last_evaluation(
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
fn tdmpc_learns_pendulum_through_the_planner() {
    let (eval, stdout) = last_evaluation(
        "tdmpc-pendulum.toml",
        &[
            ("total_env_steps = 10000", "total_env_steps = 6000"),
            ("eval_every = 2000", "eval_every = 6000"),
        ],
        &format!("ttdlearn{}", std::process::id()),
    );
    assert!(
        eval > -700.0,
        "evaluation return {eval} after 6000 steps: {stdout}"
    );
}
