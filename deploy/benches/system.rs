//! `deploy/cash bench system`: the whole system's agent steps/s at the official TD-MPC2's work —
//! one update per agent step (batch 256, horizon 3), 512 sampled and 24 policy trajectories over 6
//! iterations with 64 elites per plan — on dm_control walker-walk, for both model presets: a real
//! short training run under the supervisor (actor, planner and learner processes), its agent
//! steps/s read from the run's metrics.csv after the seed phase. The reference is the same work
//! as TD-MPC2's own training loop does it, one plan and one update after the other in one
//! PyTorch process (`scripts/bench_tdmpc_reference.py agent`, eager and with `torch.compile`).

use std::path::{Path, PathBuf};
use std::process::Command;

#[path = "../../learner/benches/common/pytorch.rs"]
mod pytorch;
use pytorch::{print_vs_modes, pytorch_reference_modes};

/// Random agent steps before the first update (the shipped 5 000 env steps would only lengthen
/// the bench: the seed phase is not what it measures).
const SEED_ENV_STEPS: u64 = 1_000;
const ACTION_REPEAT: u64 = 2;
/// Seconds of each PyTorch loop.
const REFERENCE_SECONDS: f64 = 30.0;

/// The run config of `preset` at the official work, measured over `agent_steps` after the seed
/// phase, its run under `dir`.
fn config(dir: &Path, preset: &str, agent_steps: u64) -> PathBuf {
    let path = dir.join(format!("system-{preset}.toml"));
    let total = SEED_ENV_STEPS + agent_steps * ACTION_REPEAT;
    let text = format!(
        r#"
[run]
name = "bench-system-{preset}"
seed = 1
total_env_steps = {total}
runs_dir = "{runs}"
[env]
id = "dmc-walker-walk"
action_repeat = {ACTION_REPEAT}
[actor]
count = 1
envs = 1
seed_steps = {SEED_ENV_STEPS}
publish_batch = 16
eval_every = {never}
eval_episodes = 1
mode = "planner"
[learner]
algorithm = "tdmpc"
batch_size = 256
updates_per_transition = 1.0
publish_every = 50
checkpoint_every = {never}
metrics_every = 10
threads = 1
[tdmpc]
preset = "{preset}"
horizon = 3
[planner]
samples = 512
iterations = 6
elites = 64
policy_trajectories = 24
"#,
        runs = dir.join("runs").display(),
        never = total * 10,
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// Agent steps/s of a finished run between its first and its last training record (the seed
/// phase is over at the first: it is written after the first updates).
fn agent_steps_per_second(metrics: &Path) -> f64 {
    let text = std::fs::read_to_string(metrics).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = |name| header.iter().position(|h| *h == name).unwrap();
    let (wall, kind, env_steps) = (column("wall_s"), column("kind"), column("env_steps"));
    let train: Vec<(f64, f64)> = lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[kind] == "train")
        .map(|f| (f[wall].parse().unwrap(), f[env_steps].parse().unwrap()))
        .collect();
    let (first, last) = (train.first().unwrap(), train.last().unwrap());
    assert!(
        last.0 > first.0,
        "too few training records in {}",
        metrics.display()
    );
    (last.1 - first.1) / ACTION_REPEAT as f64 / (last.0 - first.0)
}

fn ours(dir: &Path, preset: &str, agent_steps: u64) -> f64 {
    let run_id = format!("bench-system-{preset}-{}", std::process::id());
    let status = Command::new(env!("CARGO_BIN_EXE_cash-supervisor"))
        .args(["run", "--config"])
        .arg(config(dir, preset, agent_steps))
        .args(["--run-id", &run_id])
        .status()
        .unwrap();
    assert!(status.success(), "the {preset} run failed");
    agent_steps_per_second(&dir.join("runs").join(&run_id).join("metrics.csv"))
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let dir = std::env::temp_dir().join(format!("cash-bench-system-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let only_ours = std::env::var_os("CASH_BENCH_OURS_ONLY").is_some();
    // About 90 s after the seed phase for each preset on this 2-core machine.
    for (preset, agent_steps) in [("cpu", 400), ("paper", 150)] {
        let rate = ours(&dir, preset, agent_steps);
        let refs = match only_ours {
            true => [f64::NAN; 2],
            false => pytorch_reference_modes(&["agent", preset, &REFERENCE_SECONDS.to_string()]),
        };
        let line = format!("system_{preset}_agent_steps_vs_pytorch_loop");
        print_vs_modes(&line, rate, refs, "agent_steps/s", 3);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
