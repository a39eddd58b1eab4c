//! `deploy/cash bench arc`: ARC plans on one thread, ours (`arc::plan`) against
//! `scripts/bench_arc_reference.py plan` (PyTorch, the same computation), for both `[loop]`
//! presets and batches of 1 and 16 environments, on dm_control walker's dimensions (obs 24,
//! act 6) with SAC's networks 2 × 256. Figures are environment plans per second (a batch of 16
//! counts 16). Each preset and batch also gets a `…_fraction_of_peak` line (see
//! `learner/benches/common/peak.rs`).

use std::time::Instant;

#[path = "../../learner/benches/common/peak.rs"]
mod peak;
#[path = "../../learner/benches/common/pytorch.rs"]
mod pytorch;
use peak::print_fraction_of_peak;
use pytorch::script_values;

use cash_model::loop_sac::{FrozenLoop, LoopNetworks};
use cash_model::{blas, Device, Tensor};
use cash_planner::arc::{plan, ArcStep};
use cash_planner::sampling::WarmStart;
use cash_proto::config::{LoopConfig, SacConfig};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

const ROUNDS: usize = 3;
const SECONDS: f64 = 3.0;
const OBS: usize = 24;
const ACT: usize = 6;

/// Networks with every parameter drawn from N(0, 0.02), the reference's scale, and the
/// ensemble's bounds and scalers at their initial values.
fn nets(config: &LoopConfig) -> LoopNetworks {
    let sac = SacConfig {
        hidden: vec![256, 256],
        ..SacConfig::default()
    };
    let nets = LoopNetworks::from_config(OBS, ACT, &sac, config, &Device::Cpu).unwrap();
    let mut rng = StdRng::seed_from_u64(1);
    let normal = Normal::new(0.0f32, 0.02).unwrap();
    let weights = nets
        .policy
        .named_vars()
        .chain(nets.q1.named_vars())
        .chain(nets.ensemble.named_vars())
        .filter(|(n, _)| n.ends_with(".weight"));
    for (_, var) in weights {
        let v: Vec<f32> = (0..var.elem_count())
            .map(|_| normal.sample(&mut rng))
            .collect();
        var.set(&Tensor::from_vec(v, var.dims(), &Device::Cpu).unwrap())
            .unwrap();
    }
    nets
}

/// Environment plans/s of `arc::plan` for `batch` environments, and the product FLOPs of one
/// environment's plan.
fn ours(nets: &FrozenLoop, config: &LoopConfig, batch: usize, seconds: f64) -> (f64, f64) {
    let mut rng = StdRng::seed_from_u64(2);
    let obs: Vec<f32> = (0..batch * OBS)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mut warm: Vec<WarmStart> = (0..batch)
        .map(|e| WarmStart::new(config.horizon, ACT, e as u64))
        .collect();
    let step = ArcStep {
        discount: 0.99,
        explore: true,
        terminal: None,
    };
    let mut run = || {
        plan(nets, &obs, &mut warm, config, step);
    };
    for _ in 0..2 {
        run();
    }
    let (start, flops, mut n) = (Instant::now(), blas::product_flops(), 0usize);
    while start.elapsed().as_secs_f64() < seconds {
        run();
        n += 1;
    }
    let plans = (n * batch) as f64;
    let work = (blas::product_flops() - flops) as f64 / plans;
    (plans / start.elapsed().as_secs_f64(), work)
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    // As the planner process runs.
    cash_proto::process::retain_freed_memory();
    let only_ours = std::env::var_os("CASH_BENCH_OURS_ONLY").is_some();
    // The peak is measured beside every round, and the best kept, as the figures are.
    let mut peak = 0.0f64;
    for (name, config) in [("cpu", LoopConfig::cpu()), ("paper", LoopConfig::paper())] {
        let n = nets(&config).frozen().unwrap();
        for batch in [1, 16] {
            let (mut best_ours, mut best_ref, mut work) = (0.0f64, 0.0f64, 0.0f64);
            for _ in 0..ROUNDS {
                let (rate, flops) = ours(&n, &config, batch, SECONDS);
                best_ours = best_ours.max(rate);
                work = flops;
                peak = peak.max(blas::measured_peak_gflops(2048, 2));
                if !only_ours {
                    let args = ["plan", name, &batch.to_string(), &SECONDS.to_string()];
                    best_ref = best_ref.max(script_values("bench_arc_reference.py", &args, 1)[0]);
                }
            }
            println!(
                "BENCH arc_{name}_batch{batch}_vs_pytorch ours={best_ours:.2} ref={best_ref:.2} ratio={:.3} unit=env_plans/s",
                best_ours / best_ref
            );
            print_fraction_of_peak(&format!("arc_{name}_batch{batch}"), work, best_ours, peak);
        }
    }
}
