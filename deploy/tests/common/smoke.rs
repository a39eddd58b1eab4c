//! The tiny TD-MPC run that the whole-run tests of the TD-MPC path share.

use std::path::Path;

/// The smoke run's config (tiny TD-MPC on Pendulum, two actors, planner and cache-server), in
/// `mode` for `total_env_steps` with `extra` lines after `[cache]`, its runs under `tmp`/runs.
pub(crate) fn smoke_config(
    tmp: &Path,
    mode: &str,
    total_env_steps: u64,
    extra: &str,
) -> std::path::PathBuf {
    let config = tmp.join(format!("tdmpc-{mode}.toml"));
    std::fs::write(
        &config,
        format!(
            r#"
[run]
name = "tdmpc-smoke"
seed = 2
total_env_steps = {total_env_steps}
runs_dir = "{}"
[env]
id = "pendulum-v1"
[actor]
count = 2
envs = 2
seed_steps = 300
publish_batch = 8
eval_every = 400
eval_episodes = 3
mode = "{mode}"
[learner]
algorithm = "tdmpc"
batch_size = 32
publish_every = 20
checkpoint_every = 100
metrics_every = 20
[tdmpc]
latent_dim = 16
enc_dim = 32
mlp_dim = 32
bins = 21
[planner]
samples = 32
iterations = 2
horizon = 3
elites = 8
policy_trajectories = 4
[cache]
serve = true
http_addr = "127.0.0.1:0"
{extra}"#,
            tmp.join("runs").display()
        ),
    )
    .unwrap();
    config
}
