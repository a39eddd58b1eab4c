//! `deploy/cash bench env`: env steps/s on one thread, random actions, resets included, for
//! our actor's environment batch against
//! - a bare `mj_step` loop on the same Walker2d-v5 model (controls, four `mj_step`s, the health
//!   check and `mj_resetData` — no observation, no reward: the physical floor of this machine);
//! - the references in Python: Gymnasium (`gym.make`, its wrappers included) for Walker2d-v5 and
//!   Humanoid-v5, dm_control for the walker's walk task.
//!
//! Then the cost of a snapshot + restore pair of a mid-episode state, ours (MuJoCo's integration
//! state through `mj_getState`/`mj_setState`, validated) against copying the whole `mjData` twice
//! with `mj_copyData` into preallocated data, the exact alternative.
//!
//! The ways alternate over `ROUNDS` rounds of `SECONDS` each and the best round of each counts,
//! which is what this shared, noisy machine can give.

use std::process::Command;
use std::time::{Duration, Instant};

use cash_proto::config::EnvId;
use cash_sim::Env;
use mujoco_rs::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const ROUNDS: usize = 5;
const SECONDS: f64 = 1.5;
/// Envs in our actor's batch (the actor steps them one after another on its thread).
const BATCH: usize = 8;

/// A block of random actions in the bounds, drawn before timing starts (the Python side does
/// the same).
fn action_block(low: f32, high: f32, dim: usize) -> Vec<f32> {
    let mut rng = StdRng::seed_from_u64(0);
    (0..4096 * dim)
        .map(|_| rng.random_range(low..high))
        .collect()
}

/// Our actor's way: a batch of boxed environments, contiguous observation buffers, reset when
/// an episode ends.
fn ours(id: EnvId, seconds: f64) -> f64 {
    let mut envs: Vec<Box<dyn Env>> = (0..BATCH).map(|_| cash_sim::make(id, 1).unwrap()).collect();
    let spec = envs[0].spec().clone();
    let (o, a) = (spec.obs_dim, spec.act_dim);
    let actions = action_block(spec.action_low[0], spec.action_high[0], a);
    let mut obs = vec![0.0f32; BATCH * o];
    let mut seed = 0u64;
    for (e, env) in envs.iter_mut().enumerate() {
        env.reset(e as u64, &mut obs[e * o..(e + 1) * o]);
    }
    let (mut steps, mut cursor) = (0u64, 0usize);
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        for _ in 0..64 {
            for (e, env) in envs.iter_mut().enumerate() {
                let action = &actions[cursor * a..(cursor + 1) * a];
                cursor = (cursor + 1) % 4096;
                let next = &mut obs[e * o..(e + 1) * o];
                let out = env.step(action, next).unwrap();
                if out.terminated || out.truncated {
                    seed += 1;
                    env.reset(seed, next);
                }
            }
            steps += BATCH as u64;
        }
    }
    steps as f64 / start.elapsed().as_secs_f64()
}

/// The floor: Walker2d-v5's physics and nothing else.
fn bare_mj_step(seconds: f64) -> f64 {
    let model = MjModel::from_xml_string(include_str!("../assets/walker2d_v5.xml")).unwrap();
    let mut data = MjData::new(Box::new(model));
    let actions = action_block(-1.0, 1.0, 6);
    let (mut steps, mut cursor, mut episode) = (0u64, 0usize, 0u32);
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        for _ in 0..512 {
            data.ctrl_mut()
                .iter_mut()
                .zip(&actions[cursor * 6..(cursor + 1) * 6])
                .for_each(|(c, a)| *c = f64::from(*a));
            cursor = (cursor + 1) % 4096;
            for _ in 0..4 {
                data.step();
            }
            episode += 1;
            let q = data.qpos();
            let healthy = 0.8 < q[1] && q[1] < 2.0 && -1.0 < q[2] && q[2] < 1.0;
            if !healthy || episode == 1000 {
                data.reset();
                data.forward();
                episode = 0;
            }
        }
        steps += 512;
    }
    steps as f64 / start.elapsed().as_secs_f64()
}

fn reference(id: EnvId, seconds: f64) -> f64 {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let out = Command::new(format!("{root}/.venv/bin/python"))
        .arg(format!("{root}/scripts/bench_env_reference.py"))
        .args([id.name(), &seconds.to_string()])
        .output()
        .expect("the reference venv (.venv); run through deploy/cash bench env");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().parse().unwrap()
}

/// Microseconds per snapshot + restore of Walker2d-v5 after 20 steps: (ours, mj_copyData).
fn snapshot_restore() -> (f64, f64) {
    const N: u32 = 20_000;
    let mut env = cash_sim::make(EnvId::Walker2dV5, 1).unwrap();
    let mut obs = vec![0.0f32; 17];
    env.reset(0, &mut obs);
    for t in 0..20 {
        env.step(&[(t as f32 * 0.1).sin(); 6], &mut obs).unwrap();
    }
    let start = Instant::now();
    for _ in 0..N {
        let snapshot = std::hint::black_box(env.snapshot());
        env.restore(&snapshot, &mut obs).unwrap();
    }
    let ours = start.elapsed().as_secs_f64() * 1e6 / f64::from(N);

    let model = MjModel::from_xml_string(include_str!("../assets/walker2d_v5.xml")).unwrap();
    let mut data = MjData::new(Box::new(model.clone()));
    let mut saved = MjData::new(Box::new(model));
    for _ in 0..80 {
        data.step();
    }
    let start = Instant::now();
    for _ in 0..N {
        data.copy_to(&mut saved).unwrap();
        std::hint::black_box(&mut saved).copy_to(&mut data).unwrap();
    }
    (ours, start.elapsed().as_secs_f64() * 1e6 / f64::from(N))
}

fn best(rounds: &[f64]) -> f64 {
    rounds.iter().copied().fold(0.0, f64::max)
}

fn main() {
    let cases = [
        (EnvId::Walker2dV5, "gymnasium"),
        (EnvId::HumanoidV5, "gymnasium"),
        (EnvId::DmcWalkerWalk, "dm_control"),
    ];
    let mut figures = Vec::new();
    for (id, reference_name) in cases {
        let (mut our_rounds, mut ref_rounds, mut bare_rounds) = (vec![], vec![], vec![]);
        for round in 0..ROUNDS {
            our_rounds.push(ours(id, SECONDS));
            ref_rounds.push(reference(id, SECONDS));
            if id == EnvId::Walker2dV5 {
                bare_rounds.push(bare_mj_step(SECONDS));
            }
            println!(
                "{} round {round}: ours {:.0}, {reference_name} {:.0}{} steps/s",
                id.name(),
                our_rounds[round],
                ref_rounds[round],
                bare_rounds
                    .get(round)
                    .map_or(String::new(), |b| format!(", bare mj_step {b:.0}"))
            );
        }
        let name = id.name().replace('-', "_");
        figures.push((
            format!("env_{name}_vs_{reference_name}"),
            best(&our_rounds),
            best(&ref_rounds),
        ));
        if !bare_rounds.is_empty() {
            figures.push((
                format!("env_{name}_vs_bare_mj_step"),
                best(&our_rounds),
                best(&bare_rounds),
            ));
        }
    }
    let pairs: Vec<(f64, f64)> = (0..ROUNDS).map(|_| snapshot_restore()).collect();
    let ours_us = pairs.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    let copy_us = pairs.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    std::thread::sleep(Duration::from_millis(10));
    for (name, ours, reference) in figures {
        println!(
            "BENCH {name} ours={ours:.0} ref={reference:.0} ratio={:.3} unit=env_steps/s",
            ours / reference
        );
    }
    println!(
        "BENCH snapshot_restore_walker2d_v5_vs_mj_copydata ours={ours_us:.3} ref={copy_us:.3} ratio={:.2} unit=us",
        copy_us / ours_us
    );
}
