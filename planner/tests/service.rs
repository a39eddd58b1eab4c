//! The planner as a real process: actors (here threads of the test, each with its own iceoryx2
//! node) send plan requests over `cash/plan`; the planner refuses them until parameters arrive,
//! refuses malformed ones, plans concurrent requests and answers each with its own actions, and
//! plans with newer parameters as they are published.

use std::process::{Child, Command};
use std::time::Duration;

use cash_model::flat;
use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::Device;
use cash_proto::messages::PlanPurpose;
use cash_proto::services::{self, ParamsOut, PlanClient, Sizing};
use cash_proto::{ParamsHeader, RunConfig, RunScope};

const ENVS: usize = 8;
const OBS: usize = 3;
const ACT: usize = 1;

fn config(runs: &std::path::Path) -> String {
    format!(
        r#"
[run]
name = "planner-test"
seed = 3
runs_dir = "{}"
[env]
id = "pendulum-v1"
[actor]
count = 2
envs = {ENVS}
mode = "planner"
[learner]
algorithm = "tdmpc"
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
# One thread for evaluations too, so that their plans and a rollout's are computed alike.
eval_threads = 1
"#,
        runs.display()
    )
}

struct Planner(Child);

impl Drop for Planner {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The observations of a request's `ENVS` environments, distinct and set by `value`.
fn observations(value: f32) -> Vec<f32> {
    (0..ENVS * OBS).map(|i| value + i as f32 * 0.01).collect()
}

fn request(client: &PlanClient, value: f32, actions: &mut [f32]) -> Result<u64, String> {
    let obs = observations(value);
    client
        .plan(
            &obs,
            0b1,
            PlanPurpose::Train,
            0,
            actions,
            Duration::from_secs(20),
        )
        .map(|a| a.params_version)
        .map_err(|e| e.to_string())
}

#[test]
fn the_planner_answers_concurrent_actors_and_refuses_bad_requests() {
    let tmp = tempfile::tempdir().unwrap();
    let run_id = format!("tplan{}", std::process::id());
    let path = tmp.path().join("config.toml");
    std::fs::write(&path, config(&tmp.path().join("runs"))).unwrap();
    let cfg = RunConfig::load(&path).unwrap();
    let scope = RunScope::new(&run_id).unwrap();
    let sizing = Sizing { actors: 2 };
    let node = services::node(&scope, "test-learner").unwrap();
    let planner = Planner(
        Command::new(env!("CARGO_BIN_EXE_cash-planner"))
            .args(["--config", path.to_str().unwrap(), "--run-id", &run_id])
            .args(["--run-dir", tmp.path().to_str().unwrap()])
            .arg("--log")
            .arg(tmp.path().join("planner.jsonl"))
            .spawn()
            .unwrap(),
    );
    let client = PlanClient::open(&node, sizing, 0, (OBS, ACT, ENVS)).unwrap();
    let mut actions = vec![0.0f32; ENVS * ACT];

    // 1. No parameters yet: refused, and the refusal says so.
    let mut early = Err(String::new());
    for _ in 0..100 {
        early = request(&client, 0.1, &mut actions);
        if early.as_ref().is_err_and(|e| e.contains("NoParameters")) {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(early.unwrap_err().contains("NoParameters"));

    // 2. The learner publishes a world model of the run's shape.
    let shape = TdmpcShape {
        obs_dim: OBS,
        act_dim: ACT,
        config: cfg.tdmpc.clone(),
    };
    let model = WorldModel::new(&shape, 11, &Device::Cpu).unwrap();
    let layout = model.layout();
    let mut values = Vec::new();
    flat::export(model.layout_vars(), &mut values).unwrap();
    let params = ParamsOut::open(&node, sizing, values.len()).unwrap();
    let header = ParamsHeader {
        len: values.len() as u32,
        layout_hash: layout.hash(),
        version: 7,
        ..ParamsHeader::default()
    };
    let mut version = 0;
    for _ in 0..100 {
        params.send(header, &values).unwrap();
        if let Ok(v) = request(&client, 0.1, &mut actions) {
            version = v;
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(version, 7, "planned with the published parameters");
    assert!(
        actions.iter().all(|a| (-1.0..=1.0).contains(a)),
        "{actions:?}"
    );

    // 3. Two actors at once, each answered with its own batch.
    let threads: Vec<_> = (0..2u32)
        .map(|actor| {
            let run_id = run_id.clone();
            std::thread::spawn(move || {
                let scope = RunScope::new(&run_id).unwrap();
                let node = services::node(&scope, &format!("test-actor-{actor}")).unwrap();
                let client = PlanClient::open(&node, sizing, actor + 1, (OBS, ACT, ENVS)).unwrap();
                let mut actions = vec![0.0f32; ENVS * ACT];
                for round in 0..20 {
                    request(&client, actor as f32 + round as f32 * 0.1, &mut actions).unwrap();
                    assert!(actions.iter().all(|a| (-1.0..=1.0).contains(a)));
                }
            })
        })
        .collect();
    for t in threads {
        t.join().unwrap();
    }

    // 4. New parameters are loaded as they arrive: the answers name the new version.
    let newer = ParamsHeader {
        version: 8,
        ..header
    };
    let mut reloaded = 0;
    for _ in 0..100 {
        params.send(newer, &values).unwrap();
        reloaded = request(&client, 0.2, &mut actions).unwrap();
        if reloaded == 8 {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(
        reloaded, 8,
        "the planner kept planning with version {reloaded}"
    );

    // 5. A NaN observation is refused by name; the client is still usable afterwards.
    let mut obs = vec![0.5f32; ENVS * OBS];
    obs[4] = f32::NAN;
    let err = client
        .plan(
            &obs,
            0,
            PlanPurpose::Train,
            0,
            &mut actions,
            Duration::from_secs(20),
        )
        .unwrap_err()
        .to_string();
    assert!(err.contains("NonFinite"), "{err}");
    assert!(request(&client, 0.3, &mut actions).is_ok());

    // 6. Each purpose plans from warm starts of its own: rollout plans interleaved with an
    // evaluation's are the evaluation's exactly (no exploration noise; a first plan of either
    // starts from a fresh warm start with the same seed), and neither moves the other.
    let plan = |purpose: PlanPurpose, value: f32| -> Vec<f32> {
        let obs = observations(value);
        let mut actions = vec![0.0f32; ENVS * ACT];
        client
            .plan(&obs, 0, purpose, 0, &mut actions, Duration::from_secs(20))
            .unwrap();
        actions
    };
    let (evaluate, rollout) = (PlanPurpose::Evaluate, PlanPurpose::Rollout);
    let first = (plan(evaluate, 0.4), plan(rollout, 0.4));
    assert_eq!(first.0, first.1, "a rollout plans as an evaluation does");
    let second = (plan(evaluate, 0.5), plan(rollout, 0.5));
    assert_eq!(second.0, second.1, "and from a warm start of its own");
    assert_ne!(first.0, second.0, "the plans follow the observations");
    drop(params);
    drop(client);
    drop(node);
    drop(planner);
    scope.remove_resources().unwrap();
}
