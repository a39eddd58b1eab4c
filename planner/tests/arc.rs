//! LOOP's ARC planner: batching does not change a plan, the warm start is the chosen sequence
//! shifted (its last action repeated), every action stays within the bounds, SAC's actor
//! sequences enter the population (and win when they are best), and imagined terminal states
//! stop a sequence's return.

use cash_model::loop_sac::LoopNetworks;
use cash_model::{standard_normal, Device, Tensor, Var};
use cash_planner::arc::{plan, ArcStep};
use cash_planner::sampling::WarmStart;
use cash_proto::config::{LoopConfig, SacConfig};
use rand::rngs::StdRng;
use rand::SeedableRng;

const OBS: usize = 3;
const ACT: usize = 2;

fn config(horizon: usize) -> LoopConfig {
    LoopConfig {
        ensemble_size: 3,
        elites: 2,
        model_hidden: vec![16, 16],
        horizon,
        population: 32,
        actor_trajectories: 3,
        particles: 2,
        iterations: 3,
        ..LoopConfig::cpu()
    }
}

fn nets(config: &LoopConfig) -> LoopNetworks {
    let sac = SacConfig {
        hidden: vec![16, 16],
        ..SacConfig::default()
    };
    let nets = LoopNetworks::from_config(OBS, ACT, &sac, config, &Device::Cpu).unwrap();
    // Random weights everywhere (the readers' networks start as an initialisation with seed 0),
    // from a seeded generator so that every run tests the same networks.
    let mut rng = StdRng::seed_from_u64(11);
    for var in nets.layout_vars() {
        let noise = (standard_normal(&mut rng, var.as_tensor().dims()).unwrap() * 0.3).unwrap();
        var.set(&noise).unwrap();
    }
    nets.ensemble.set_elites(&[0, 2]).unwrap();
    set(&nets, "ensemble.max_logvar", -1.0);
    set(&nets, "ensemble.min_logvar", -8.0);
    set(&nets, "ensemble.input_std", 1.0);
    set(&nets, "ensemble.target_std", 0.5);
    nets
}

fn var<'a>(nets: &'a LoopNetworks, name: &str) -> &'a Var {
    nets.policy
        .named_vars()
        .chain(nets.q1.named_vars())
        .chain(nets.ensemble.named_vars())
        .find(|(n, _)| *n == name)
        .unwrap_or_else(|| panic!("no tensor {name}"))
        .1
}

/// Sets every value of tensor `name` to `value`.
fn set(nets: &LoopNetworks, name: &str, value: f32) {
    let v = var(nets, name);
    v.set(&Tensor::full(value, v.as_tensor().dims(), &Device::Cpu).unwrap())
        .unwrap();
}

/// Sets tensor `name` from row-major `values`.
fn set_values(nets: &LoopNetworks, name: &str, values: Vec<f32>) {
    let v = var(nets, name);
    v.set(&Tensor::from_vec(values, v.as_tensor().dims(), &Device::Cpu).unwrap())
        .unwrap();
}

/// A policy whose mean action is `action` everywhere, a Q₁ equal to `2 + a₀` (increasing in the
/// first action dimension), and an ensemble that predicts a constant reward with negligible
/// noise: the best sequence is the one whose last action has the largest first component.
fn shaped(config: &LoopConfig, action: [f32; ACT]) -> LoopNetworks {
    let nets = nets(config);
    for l in 0..3 {
        set(&nets, &format!("policy.l{l}.weight"), 0.0);
        set(&nets, &format!("policy.l{l}.bias"), 0.0);
    }
    let bias: Vec<f32> = action.iter().map(|a| a.atanh()).chain([0.0; ACT]).collect();
    set_values(&nets, "policy.l2.bias", bias);
    // Q₁: hidden unit 0 of each layer carries a₀ + 2 (always positive, so ReLU passes it).
    let mut w0 = vec![0.0f32; 16 * (OBS + ACT)];
    w0[OBS] = 1.0;
    set_values(&nets, "q1.l0.weight", w0);
    let mut b0 = vec![0.0f32; 16];
    b0[0] = 2.0;
    set_values(&nets, "q1.l0.bias", b0);
    let mut w1 = vec![0.0f32; 16 * 16];
    w1[0] = 1.0;
    set_values(&nets, "q1.l1.weight", w1);
    set(&nets, "q1.l1.bias", 0.0);
    let mut w2 = vec![0.0f32; 16];
    w2[0] = 1.0;
    set_values(&nets, "q1.l2.weight", w2);
    set(&nets, "q1.l2.bias", 0.0);
    for e in 0..config.ensemble_size {
        for l in 0..3 {
            set(&nets, &format!("ensemble.m{e}.l{l}.weight"), 0.0);
            set(&nets, &format!("ensemble.m{e}.l{l}.bias"), 0.0);
        }
    }
    set(&nets, "ensemble.max_logvar", -20.0);
    set(&nets, "ensemble.min_logvar", -30.0);
    nets
}

fn warm(n: usize, horizon: usize, seed: u64) -> Vec<WarmStart> {
    (0..n)
        .map(|e| WarmStart::new(horizon, ACT, seed + e as u64))
        .collect()
}

fn step(explore: bool) -> ArcStep {
    ArcStep {
        discount: 0.99,
        explore,
        terminal: None,
    }
}

const OBS_ROWS: [[f32; OBS]; 3] = [[0.1, -0.2, 0.3], [1.0, 0.5, -0.5], [-0.7, 0.0, 0.2]];

#[test]
fn batching_does_not_change_a_plan() {
    let c = config(3);
    let nets = nets(&c).frozen().unwrap();
    let together_obs: Vec<f32> = OBS_ROWS.iter().flatten().copied().collect();
    let mut together = warm(3, 3, 10);
    let all = plan(&nets, &together_obs, &mut together, &c, step(true));
    for e in 0..3 {
        let mut alone = vec![WarmStart::new(3, ACT, 10 + e as u64)];
        let one = plan(&nets, &OBS_ROWS[e], &mut alone, &c, step(true));
        // The same draws; the matrix products may sum in another order for another row count.
        let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(a, b)| (a - b).abs() < 1e-5);
        assert!(
            close(&one.actions, &all.actions[e * ACT..(e + 1) * ACT]),
            "env {e}"
        );
        assert!(close(&alone[0].mean, &together[e].mean), "env {e}");
    }
}

#[test]
fn the_warm_start_is_the_chosen_sequence_shifted_with_its_last_action_repeated() {
    let c = config(3);
    let nets = nets(&c).frozen().unwrap();
    for explore in [false, true] {
        let mut w = warm(2, 3, 3);
        let obs: Vec<f32> = OBS_ROWS[..2].iter().flatten().copied().collect();
        let p = plan(&nets, &obs, &mut w, &c, step(explore));
        let plans = p
            .sequences
            .chunks_exact(3 * ACT)
            .zip(p.actions.chunks_exact(ACT));
        for (warm_e, (seq, action)) in w.iter().zip(plans) {
            let expected: Vec<f32> = [&seq[ACT..], &seq[2 * ACT..]].concat();
            assert_eq!(warm_e.mean, expected, "explore {explore}");
            assert_eq!(action, &seq[..ACT]);
        }
        // A reset forgets the plan.
        w[0].reset();
        assert!(w[0].mean.iter().all(|&m| m == 0.0));
    }
}

#[test]
fn every_action_stays_within_the_bounds() {
    let c = LoopConfig {
        init_std: 5.0,
        exploration_noise: 3.0,
        ..config(3)
    };
    let nets = nets(&c).frozen().unwrap();
    let mut w = warm(3, 3, 4);
    // Warm starts at and beyond the bounds: the narrowed variance keeps samples inside.
    w[0].mean.fill(1.0);
    w[1].mean.fill(-1.0);
    w[2].mean
        .iter_mut()
        .enumerate()
        .for_each(|(i, m)| *m = if i % 2 == 0 { 0.99 } else { -0.99 });
    let obs: Vec<f32> = OBS_ROWS.iter().flatten().copied().collect();
    for round in 0..5 {
        let p = plan(&nets, &obs, &mut w, &c, step(round % 2 == 0));
        assert!(
            p.actions.iter().all(|a| (-1.0..=1.0).contains(a)),
            "{:?}",
            p.actions
        );
        assert!(p.sequences.iter().all(|a| (-1.0..=1.0).contains(a)));
        assert!(p.actions.iter().all(|a| a.is_finite()));
    }
}

#[test]
fn the_actors_sequences_join_the_population_and_win_when_best() {
    // Horizon 1: the return is Q₁(s, a₀) = 2 + a₀[0]. The actor proposes 0.8; the population
    // samples around 0 with std 0.01, so only the prior can bring the plan to 0.8 (from where
    // the later iterations' samples may climb a little higher).
    let with_actor = LoopConfig {
        init_std: 0.01,
        kappa: 1000.0,
        ..config(1)
    };
    let without = LoopConfig {
        actor_trajectories: 0,
        ..with_actor.clone()
    };
    let nets = shaped(&with_actor, [0.8, -0.3]).frozen().unwrap();
    let mut w = warm(1, 1, 5);
    let p = plan(&nets, &OBS_ROWS[0], &mut w, &with_actor, step(false));
    assert!((0.799..0.85).contains(&p.actions[0]), "{:?}", p.actions);
    assert!((p.actions[1] + 0.3).abs() < 0.02, "{:?}", p.actions);
    let mut w = warm(1, 1, 5);
    let p = plan(&nets, &OBS_ROWS[0], &mut w, &without, step(false));
    assert!(p.actions[0].abs() < 0.1, "{:?}", p.actions);
}

#[test]
fn an_imagined_terminal_state_stops_the_return() {
    // Horizon 2: the return is r₀ + γ·Q₁(s₁, a₁) with a constant r₀, so the population climbs
    // towards large a₁[0]. If s₁ is terminal, Q₁ does not count and every sequence scores the
    // same: the plan stays the population's plain average, near the warm start's 0.
    let c = LoopConfig {
        init_std: 0.3,
        kappa: 1000.0,
        actor_trajectories: 0,
        ..config(2)
    };
    let nets = shaped(&c, [0.8, -0.3]).frozen().unwrap();
    let mut w = warm(1, 2, 6);
    let p = plan(&nets, &OBS_ROWS[0], &mut w, &c, step(false));
    assert!(p.sequences[ACT] > 0.4, "{:?}", p.sequences);
    fn always(_: &[f32]) -> bool {
        true
    }
    let terminal = ArcStep {
        terminal: Some(always),
        ..step(false)
    };
    let mut w = warm(1, 2, 6);
    let p = plan(&nets, &OBS_ROWS[0], &mut w, &c, terminal);
    assert!(p.sequences[ACT].abs() < 0.2, "{:?}", p.sequences);
}
