//! `deploy/cash bench learner`: TD-MPC learner updates/s on one thread, ours (candle, the
//! learner's own `Tdmpc::update`) against `scripts/bench_tdmpc_reference.py` (PyTorch, the same
//! computation: same shapes, losses, two-hot regression, optimisers and clipping), eager and with
//! its networks through `torch.compile`, for both presets on dm_control walker's dimensions
//! (obs 24, act 6), batch 256, horizon 3.
//!
//! The two sides alternate over `ROUNDS` rounds and the best round of each counts (this machine
//! is shared and noisy). Each preset also gets a `…_fraction_of_peak` line: the matrix-product
//! work of one update (counted by `cash_model::blas`), the GFLOP/s our update achieves on it,
//! and the same core's sgemm rate at 2048 × 2048 measured beside each round (the best kept).

use std::time::Instant;

#[path = "common/peak.rs"]
mod peak;
#[path = "common/pytorch.rs"]
mod pytorch;
use peak::print_fraction_of_peak;
use pytorch::{print_vs_modes, pytorch_reference_modes};

use cash_learner::tdmpc::{SubTrajectories, Tdmpc};
use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::{blas, DType, Device, Tensor};
use cash_proto::config::TdmpcConfig;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const ROUNDS: usize = 3;
const SECONDS: f64 = 4.0;
const OBS: usize = 24;
const ACT: usize = 6;
const BATCH: usize = 256;

fn batch(rng: &mut StdRng, horizon: usize) -> SubTrajectories {
    let mut draw = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let d = &Device::Cpu;
    SubTrajectories {
        obs: Tensor::from_vec(
            draw((horizon + 1) * BATCH * OBS),
            (horizon + 1, BATCH, OBS),
            d,
        )
        .unwrap(),
        actions: Tensor::from_vec(draw(horizon * BATCH * ACT), (horizon, BATCH, ACT), d).unwrap(),
        rewards: Tensor::from_vec(draw(horizon * BATCH), (horizon, BATCH, 1), d).unwrap(),
        terminated: Tensor::zeros((horizon, BATCH, 1), DType::F32, d).unwrap(),
        cached: Tensor::zeros((horizon, BATCH, 1), DType::F32, d).unwrap(),
        valid: None,
    }
}

/// Updates/s of our learner over `seconds` (after two warm-up updates) and the product
/// FLOPs of one update.
fn ours(config: &TdmpcConfig, seconds: f64) -> (f64, f64) {
    let shape = TdmpcShape {
        obs_dim: OBS,
        act_dim: ACT,
        config: config.clone(),
    };
    let mut rng = StdRng::seed_from_u64(0);
    let mut learner =
        Tdmpc::new(WorldModel::new(&shape, 0, &Device::Cpu).unwrap(), config).unwrap();
    let data = batch(&mut rng, config.horizon);
    for _ in 0..2 {
        learner.update(&data, &mut rng).unwrap();
    }
    let (start, flops, mut n) = (Instant::now(), blas::product_flops(), 0u32);
    while start.elapsed().as_secs_f64() < seconds {
        learner.update(&data, &mut rng).unwrap();
        n += 1;
    }
    let rate = f64::from(n) / start.elapsed().as_secs_f64();
    (rate, (blas::product_flops() - flops) as f64 / f64::from(n))
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    // As the planner and learner processes run.
    cash_proto::process::retain_freed_memory();
    let only_ours = std::env::var_os("CASH_BENCH_OURS_ONLY").is_some();
    // The peak is measured beside every round, and the best kept, as the figures are.
    let mut peak = 0.0f64;
    for (name, config) in [("cpu", TdmpcConfig::cpu()), ("paper", TdmpcConfig::paper())] {
        let (mut best_ours, mut work) = (0.0f64, 0.0f64);
        let mut best_refs = [0.0f64; 2];
        for _ in 0..ROUNDS {
            let (rate, flops) = ours(&config, SECONDS);
            best_ours = best_ours.max(rate);
            work = flops;
            peak = peak.max(blas::measured_peak_gflops(2048, 2));
            if !only_ours {
                let refs = pytorch_reference_modes(&["update", name, &SECONDS.to_string()]);
                for (best, rate) in best_refs.iter_mut().zip(refs) {
                    *best = best.max(rate);
                }
            }
            let [eager, compiled] = best_refs;
            eprintln!(
                "{name}: ours {best_ours:.2} eager {eager:.2} compiled {compiled:.2} updates/s so far"
            );
        }
        let line = format!("learner_update_{name}_vs_pytorch");
        print_vs_modes(&line, best_ours, best_refs, "updates/s", 2);
        print_fraction_of_peak(&format!("learner_update_{name}"), work, best_ours, peak);
    }
}
