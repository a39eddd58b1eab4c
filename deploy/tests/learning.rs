//! A quick learning check of the whole system: SAC on Pendulum-v1 with the default networks for
//! 5 000 env steps must lift the deterministic evaluation return far above a random policy's
//! (about −1 200 to −1 600) — the full 20 000-step run reaches about −150.

mod common;

#[test]
fn sac_learns_pendulum_through_the_supervisor() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("quick.toml");
    let default = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/sac-pendulum.toml"
    ))
    .unwrap();
    let text = default
        .replace("total_env_steps = 20000", "total_env_steps = 5000")
        .replace("eval_every = 2000", "eval_every = 5000")
        .replace(
            "runs_dir = \"runs\"",
            &format!("runs_dir = \"{}\"", tmp.path().join("runs").display()),
        );
    assert!(
        text.contains("total_env_steps = 5000") && text.contains("eval_every = 5000"),
        "default config changed shape"
    );
    std::fs::write(&config, text).unwrap();
    let stdout = common::run_to_end(&config, &format!("tlearn{}", std::process::id()));
    let eval: f64 = stdout
        .split("last evaluation return ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no evaluation in {stdout}"));
    assert!(
        eval > -700.0,
        "evaluation return {eval} after 5000 steps: {stdout}"
    );
}
