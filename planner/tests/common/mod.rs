//! A run directory with fresh networks of small shapes saved as its learner's checkpoint, for
//! the tools that roll a run's policy out (`cash-video`, `cash-values`).

use std::path::Path;

use cash_model::sac::{Policy, SacShape};
use cash_model::{Device, Tensor};
use cash_planner::method::Method;
use cash_proto::config::{Algorithm, EnvId};
use cash_proto::RunConfig;

/// A run directory for `algorithm` on `env`, its networks saved as the learner's checkpoint.
pub(crate) fn run_dir(dir: &Path, env: EnvId, algorithm: Algorithm) {
    let mut config = RunConfig::default();
    config.env.id = env;
    config.learner.algorithm = algorithm;
    // As a config file that leaves it out: episodic where the task terminates.
    config.tdmpc.episodic = Some(env.terminates());
    config.sac.hidden = vec![16];
    config.tdmpc = config.tdmpc.with_tiny_networks();
    config.planner.samples = 16;
    config.planner.elites = 4;
    config.planner.iterations = 2;
    config.planner.policy_trajectories = 2;
    config.loop_sac.ensemble_size = 2;
    config.loop_sac.elites = 1;
    config.loop_sac.model_hidden = vec![16];
    config.loop_sac.population = 16;
    config.loop_sac.iterations = 2;
    config.validate().unwrap();
    std::fs::write(dir.join("config.toml"), toml::to_string(&config).unwrap()).unwrap();
    let spec = cash_sim::make(env, 1).unwrap().spec().clone();
    let tensors: Vec<(String, Tensor)> = match algorithm {
        Algorithm::Sac => {
            let shape = SacShape::from_config(spec.obs_dim, spec.act_dim, &config.sac);
            let policy = Policy::new(&shape, 1, &Device::Cpu).unwrap();
            policy
                .named_vars()
                .map(|(n, v)| (n.to_owned(), v.as_tensor().clone()))
                .collect()
        }
        Algorithm::Tdmpc | Algorithm::Loop => {
            let method = Method::new(&config, &spec).unwrap();
            method
                .layout()
                .entries()
                .zip(method.layout_vars())
                .map(|((n, _), v)| (n.to_owned(), v.as_tensor().clone()))
                .collect()
        }
    };
    let checkpoints = dir.join("checkpoints");
    std::fs::create_dir_all(&checkpoints).unwrap();
    let counters = serde_json::json!({"updates": 0, "actor_env_steps": [1000]});
    cash_model::checkpoint::save(
        &checkpoints.join("learner-0.safetensors"),
        &tensors,
        &counters,
    )
    .unwrap();
}

/// Runs the tool `exe` on the run directory `dir` with `args`: whether it succeeded, and what
/// it wrote to stderr.
pub(crate) fn run_tool(exe: &str, dir: &Path, args: &[&str]) -> (bool, String) {
    let out = std::process::Command::new(exe)
        .arg(dir)
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    (out.status.success(), stderr)
}
