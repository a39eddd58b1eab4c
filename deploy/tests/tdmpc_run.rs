//! The TD-MPC path of a whole run, with real processes: the supervisor starts the learner
//! (algorithm `tdmpc`), the planner and two actors in planner mode; the actors plan through
//! `cash/plan`, the learner trains the world model from their sub-trajectories and publishes it,
//! the planner loads it, actor 0 evaluates with the planner (its evaluation episodes outnumber its
//! environments, so the plan requests must be sized for them), the cache-server serves beside
//! them, and the run ends cleanly. A tiny
//! model keeps it to seconds; whether TD-MPC learns is for the runs in docs/results.md.

mod common;

#[test]
fn a_tdmpc_run_plans_trains_and_finishes() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("tdmpc.toml");
    std::fs::write(
        &config,
        format!(
            r#"
[run]
name = "tdmpc-smoke"
seed = 2
total_env_steps = 800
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
mode = "planner"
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
"#,
            tmp.path().join("runs").display()
        ),
    )
    .unwrap();
    let run_id = format!("ttdmpc{}", std::process::id());
    let stdout = common::run_to_end(&config, &run_id);
    let run = tmp.path().join("runs").join(&run_id);
    let planner_log = std::fs::read_to_string(run.join("logs/planner.jsonl")).unwrap();
    let answered: u64 = planner_log
        .rsplit("answered: ")
        .next()
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no planner summary in {planner_log}"));
    // (800 − 300 seed steps) / 2 envs per request, over both actors, plus evaluation steps.
    assert!(answered >= 200, "the planner answered {answered} requests");
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert!(
        csv.lines().any(|l| l.contains(",eval,")),
        "no evaluation in {csv}"
    );
    assert!(
        csv.lines().any(|l| l.contains(",train,")),
        "no learner report in {csv}"
    );
    assert!(
        std::fs::read_dir(run.join("checkpoints")).unwrap().count() > 0,
        "no checkpoint written"
    );
    // Evaluation plans too: its 3 episodes (more than the 2 training environments) go to the
    // planner as one request, with no fallback to the policy network.
    let actor_log = std::fs::read_to_string(run.join("logs/actor-0.jsonl")).unwrap();
    assert!(
        !actor_log.contains("no plan for the evaluation"),
        "the evaluation did not plan: {actor_log}"
    );
    // The cache-server ran beside them (its store empty: it ranked no query here) and stopped
    // with the run.
    let cache_log = std::fs::read_to_string(run.join("logs/cache-server.jsonl")).unwrap();
    assert!(cache_log.contains("cache-server ready"), "{cache_log}");
    assert!(run.join("cache").is_dir(), "the run's policy store");
    assert!(stdout.contains("0 restarts"), "{stdout}");
}
