//! `deploy/cash bench planner`: MPPI plans on one thread, ours (`mppi::plan`) against
//! `scripts/bench_tdmpc_reference.py plan` (PyTorch, the same computation; eager and with its
//! networks through `torch.compile`), for both model presets
//! and batches of 1 and 16 environments, on dm_control walker's dimensions (obs 24, act 6) with the
//! default `[planner]` (512 samples, 24 policy trajectories, 6 iterations, horizon 3, 64 elites).
//! Figures are environment plans per second (a batch of 16 counts 16).
//!
//! Then the planner service (cpu preset): the real `cash-planner` process answering 2 actor
//! processes of 8 environments each (this binary re-run with `--actor`), decisions/s against the
//! same 16 environments planned as one batch in this process (the ceiling a perfect batcher would
//! reach, so the ratio is the service's efficiency), and the mean requests per batch the planner
//! formed (from its log) against the 2 a perfect batcher forms.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[path = "../../learner/benches/common/peak.rs"]
mod peak;
#[path = "../../learner/benches/common/pytorch.rs"]
mod pytorch;
use peak::print_fraction_of_peak;
use pytorch::{print_vs_modes, pytorch_reference_modes};

use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::{blas, flat};
use cash_model::{Device, Tensor};
use cash_planner::mppi::{plan, PlanStep};
use cash_planner::sampling::WarmStart;
use cash_proto::config::{PlannerConfig, TdmpcConfig};
use cash_proto::messages::PlanPurpose;
use cash_proto::services::{self, ParamsOut, PlanClient, Sizing};
use cash_proto::{ParamsHeader, RunScope};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

const ROUNDS: usize = 3;
const SECONDS: f64 = 3.0;
const OBS: usize = 24;
const ACT: usize = 6;
/// The service figure: this many actor processes with this many environments each.
const ACTORS: usize = 2;
const ACTOR_ENVS: usize = 8;
const SERVICE_SECONDS: f64 = 10.0;

/// A model with every parameter drawn from N(0, 0.02) (zero-initialised heads would score every
/// sequence the same), as the reference does.
fn model(config: &TdmpcConfig) -> WorldModel {
    let shape = TdmpcShape {
        obs_dim: OBS,
        act_dim: ACT,
        config: config.clone(),
    };
    let m = WorldModel::new(&shape, 0, &Device::Cpu).unwrap();
    let mut rng = StdRng::seed_from_u64(1);
    let normal = Normal::new(0.0f32, 0.02).unwrap();
    for var in m.layout_vars() {
        let v: Vec<f32> = (0..var.elem_count())
            .map(|_| normal.sample(&mut rng))
            .collect();
        var.set(&Tensor::from_vec(v, var.dims(), &Device::Cpu).unwrap())
            .unwrap();
    }
    m
}

/// Environment plans/s of `mppi::plan` for `batch` environments, and the product FLOPs of one
/// environment's plan.
fn ours(m: &WorldModel, batch: usize, seconds: f64) -> (f64, f64) {
    let config = PlannerConfig::default();
    let horizon = TdmpcConfig::default().horizon;
    let mut rng = StdRng::seed_from_u64(2);
    let obs: Vec<f32> = (0..batch * OBS)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let obs = Tensor::from_vec(obs, (batch, OBS), &Device::Cpu).unwrap();
    let mut warm: Vec<WarmStart> = (0..batch)
        .map(|e| WarmStart::new(horizon, ACT, e as u64))
        .collect();
    let step = PlanStep {
        horizon,
        min_std: config.min_std,
        discount: 0.99,
        explore: true,
    };
    let run = |warm: &mut [WarmStart], rng: &mut StdRng| {
        plan(m, &obs, warm, &config, step, rng).unwrap();
    };
    for _ in 0..2 {
        run(&mut warm, &mut rng);
    }
    let (start, flops, mut n) = (Instant::now(), blas::product_flops(), 0usize);
    while start.elapsed().as_secs_f64() < seconds {
        run(&mut warm, &mut rng);
        n += 1;
    }
    let plans = (n * batch) as f64;
    let work = (blas::product_flops() - flops) as f64 / plans;
    (plans / start.elapsed().as_secs_f64(), work)
}

/// One actor process of the service figure: plan requests for its 8 environments back to back
/// for `seconds`; prints the decisions (environments answered) it got.
fn actor_process(index: u32, run_id: &str, seconds: f64) {
    let scope = RunScope::new(run_id).unwrap();
    let node = services::node(&scope, &format!("bench-actor-{index}")).unwrap();
    let sizing = Sizing { actors: ACTORS };
    let client = PlanClient::open(&node, sizing, index, (OBS, ACT, ACTOR_ENVS)).unwrap();
    let mut rng = StdRng::seed_from_u64(u64::from(index));
    let obs: Vec<f32> = (0..ACTOR_ENVS * OBS)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mut actions = vec![0.0f32; ACTOR_ENVS * ACT];
    let (start, mut decisions) = (Instant::now(), 0usize);
    while start.elapsed().as_secs_f64() < seconds {
        let timeout = Duration::from_secs(60);
        if client
            .plan(&obs, 0, PlanPurpose::Train, 0, &mut actions, timeout)
            .is_ok()
        {
            decisions += ACTOR_ENVS;
        }
    }
    println!("{}", decisions as f64 / start.elapsed().as_secs_f64());
}

/// The real `cash-planner` process serving [`ACTORS`] actor processes: their decisions/s and
/// the mean requests per batch from the planner's own log.
fn service(model: &WorldModel) -> (f64, f64) {
    let tmp = tempfile::tempdir().unwrap();
    let run_id = format!("bplan{}", std::process::id());
    let config = tmp.path().join("config.toml");
    let text = format!(
        "[run]\nname = \"bench-planner\"\nruns_dir = \"{}\"\n[env]\nid = \"dmc-walker-walk\"\n\
         [actor]\ncount = {ACTORS}\nenvs = {ACTOR_ENVS}\nmode = \"planner\"\n\
         [learner]\nalgorithm = \"tdmpc\"\n",
        tmp.path().display()
    );
    std::fs::write(&config, text).unwrap();
    let log = tmp.path().join("planner.jsonl");
    let mut planner = Command::new(env!("CARGO_BIN_EXE_cash-planner"))
        .args(["--config", config.to_str().unwrap(), "--run-id", &run_id])
        .args(["--run-dir", tmp.path().to_str().unwrap()])
        .arg("--log")
        .arg(&log)
        .env("RAYON_NUM_THREADS", "1")
        .spawn()
        .unwrap();
    let scope = RunScope::new(&run_id).unwrap();
    let node = services::node(&scope, "bench-learner").unwrap();
    let sizing = Sizing { actors: ACTORS };
    let mut values = Vec::new();
    flat::export(model.layout_vars(), &mut values).unwrap();
    let params = ParamsOut::open(&node, sizing, values.len()).unwrap();
    let header = ParamsHeader {
        len: values.len() as u32,
        layout_hash: model.layout().hash(),
        version: 1,
        ..ParamsHeader::default()
    };
    // Publish until the planner has loaded the parameters (its first answer).
    let probe = PlanClient::open(&node, sizing, 0, (OBS, ACT, ACTOR_ENVS)).unwrap();
    let (obs, mut actions) = (
        vec![0.1f32; ACTOR_ENVS * OBS],
        vec![0.0f32; ACTOR_ENVS * ACT],
    );
    let ready = (0..600).any(|_| {
        params.send(header, &values).unwrap();
        let answered = probe.plan(
            &obs,
            0,
            PlanPurpose::Train,
            0,
            &mut actions,
            Duration::from_secs(30),
        );
        answered.is_ok() || {
            std::thread::sleep(Duration::from_millis(100));
            false
        }
    });
    assert!(ready, "the planner never answered");
    drop(probe);
    let exe = std::env::current_exe().unwrap();
    let actors: Vec<_> = (0..ACTORS)
        .map(|i| {
            Command::new(&exe)
                .args(["--actor", &(i + 1).to_string(), &run_id])
                .arg(SERVICE_SECONDS.to_string())
                .stdout(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let decisions: f64 = actors
        .into_iter()
        .map(|a| {
            let out = a.wait_with_output().unwrap();
            String::from_utf8_lossy(&out.stdout)
                .trim()
                .parse::<f64>()
                .unwrap()
        })
        .sum();
    // SIGTERM: the planner stops through its wait set and logs its summary.
    // SAFETY: signalling a child process this function started and still owns.
    unsafe { libc::kill(planner.id() as libc::pid_t, libc::SIGTERM) };
    planner.wait().unwrap();
    let mean_batch = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .rev()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find_map(|v| v["fields"]["mean_batch"].as_f64())
        .unwrap_or(f64::NAN);
    drop(params);
    drop(node);
    scope.remove_resources().unwrap();
    (decisions, mean_batch)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == "--list") {
        return;
    }
    if let Some(i) = args.iter().position(|a| a == "--actor") {
        let seconds = args[i + 3].parse().unwrap();
        actor_process(args[i + 1].parse().unwrap(), &args[i + 2], seconds);
        return;
    }
    // As the planner and learner processes run.
    cash_proto::process::retain_freed_memory();
    let only_ours = std::env::var_os("CASH_BENCH_OURS_ONLY").is_some();
    let mut cpu_batch16 = 0.0;
    // The peak is measured beside every round, and the best kept, as the figures are.
    let mut peak = 0.0f64;
    for (name, config) in [("cpu", TdmpcConfig::cpu()), ("paper", TdmpcConfig::paper())] {
        let m = model(&config);
        for batch in [1, 16] {
            let (mut best_ours, mut work) = (0.0f64, 0.0f64);
            let mut best_refs = [0.0f64; 2];
            for _ in 0..ROUNDS {
                let (rate, flops) = ours(&m, batch, SECONDS);
                best_ours = best_ours.max(rate);
                work = flops;
                peak = peak.max(blas::measured_peak_gflops(2048, 2));
                if !only_ours {
                    let (batch, seconds) = (batch.to_string(), SECONDS.to_string());
                    let refs = pytorch_reference_modes(&["plan", name, &batch, &seconds]);
                    for (best, rate) in best_refs.iter_mut().zip(refs) {
                        *best = best.max(rate);
                    }
                }
            }
            let line = format!("plan_{name}_batch{batch}_vs_pytorch");
            print_vs_modes(&line, best_ours, best_refs, "env_plans/s", 2);
            print_fraction_of_peak(&format!("plan_{name}_batch{batch}"), work, best_ours, peak);
            if (name, batch) == ("cpu", 16) {
                cpu_batch16 = best_ours;
            }
        }
    }
    let (decisions, mean_batch) = service(&model(&TdmpcConfig::cpu()));
    println!(
        "BENCH planner_service_2x8_vs_one_batch_of_16 ours={decisions:.2} ref={cpu_batch16:.2} ratio={:.3} unit=decisions/s",
        decisions / cpu_batch16
    );
    println!(
        "BENCH planner_service_mean_batch ours={mean_batch:.2} ref={ACTORS} ratio={:.3} unit=requests/batch",
        mean_batch / ACTORS as f64
    );
}
