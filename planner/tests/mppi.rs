//! The batched MPPI planner: batching does not change a plan (episodic mode included), the warm
//! start is the shifted mean, a reset forgets it, a trajectory that the termination head ends
//! scores nothing after it, and planning beats the policy's own actions on a model trained to know
//! the best action.

use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::{standard_normal, Device, Tensor};
use cash_planner::method::plan_in_shares;
use cash_planner::mppi::{draw_q_pair, estimate_value, plan, plan_with_pair, PlanStep, Scoring};
use cash_planner::sampling::WarmStart;
use cash_proto::config::{PlannerConfig, TdmpcConfig};
use rand::rngs::StdRng;
use rand::SeedableRng;

const H: usize = 3;

fn model(seed: u64) -> WorldModel {
    model_of(fresh_model(seed, false), seed)
}

/// [`model`] in episodic mode: its termination head (randomly initialised, logits around 0) ends
/// some of the imagined trajectories and not others.
fn episodic_model(seed: u64) -> WorldModel {
    model_of(fresh_model(seed, true), seed)
}

fn model_of(model: WorldModel, seed: u64) -> WorldModel {
    // TD-MPC2's heads start at zero, which would make every sequence score the same: give the
    // reward and Q heads weights so that the scores differ — from a seeded generator, so that
    // every run tests the same model (candle's `randn` is unseeded).
    let mut rng = StdRng::seed_from_u64(seed ^ 0xbeef);
    for (name, var) in model.named_vars() {
        if name.starts_with("reward.") || name.starts_with('q') {
            let noise = (standard_normal(&mut rng, var.as_tensor().dims()).unwrap() * 0.3).unwrap();
            var.set(&(var.as_tensor() + noise).unwrap()).unwrap();
        }
    }
    model.update_targets(1.0).unwrap();
    model
}

/// A freshly initialised model (reward and Q heads zero).
fn fresh_model(seed: u64, episodic: bool) -> WorldModel {
    model_with(seed, |c| c.episodic = Some(episodic))
}

/// A small model with its config changed by `change`.
fn model_with(seed: u64, change: impl FnOnce(&mut TdmpcConfig)) -> WorldModel {
    let mut config = TdmpcConfig {
        latent_dim: 16,
        enc_dim: 32,
        mlp_dim: 32,
        bins: 21,
        ..TdmpcConfig::cpu()
    };
    change(&mut config);
    let shape = TdmpcShape {
        obs_dim: 4,
        act_dim: 2,
        config,
    };
    WorldModel::new(&shape, seed, &Device::Cpu).unwrap()
}

fn config() -> PlannerConfig {
    PlannerConfig {
        samples: 64,
        iterations: 4,
        elites: 8,
        policy_trajectories: 4,
        temperature: 0.5,
        min_std: 0.05,
        max_std: 2.0,
        ..PlannerConfig::default()
    }
}

fn obs(rows: &[[f32; 4]]) -> Tensor {
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    Tensor::from_vec(flat, (rows.len(), 4), &Device::Cpu).unwrap()
}

const STEP: PlanStep = PlanStep {
    horizon: H,
    min_std: 0.05,
    discount: 0.99,
    explore: true,
};

#[test]
fn a_plan_does_not_depend_on_the_batch_it_is_in() {
    batching_never_changes_a_plan(&model(1));
}

#[test]
fn a_plan_over_a_renormalised_critic_does_not_depend_on_the_batch_it_is_in() {
    // CrossQ's Qs (`tdmpc.critic = "batch_renorm"`) give the terminal value in inference mode,
    // a per-feature map of each row: no batch statistic reaches a plan.
    let fresh = model_with(1, |c| {
        c.critic = cash_proto::config::TdmpcCritic::BatchRenorm;
        c.critic_dim = 32;
        c.num_q = 2;
    });
    assert!(fresh.renorm_critic());
    batching_never_changes_a_plan(&model_of(fresh, 1));
}

#[test]
fn planning_in_shares_on_threads_plans_what_one_call_does() {
    let m = model(3);
    let states: Vec<f32> = (0..5)
        .flat_map(|e| [0.2 * e as f32, -0.1, 0.3 - 0.1 * e as f32, 0.5])
        .collect();
    let pair = draw_q_pair(&m, &mut StdRng::seed_from_u64(9));
    let plan_rows = |obs: &[f32], warm: &mut [WarmStart]| {
        let obs = Tensor::from_slice(obs, (warm.len(), 4), &Device::Cpu)?;
        Ok(plan_with_pair(&m, &obs, warm, &config(), STEP, pair)?.0)
    };
    let fresh = || {
        (0..5)
            .map(|e| WarmStart::new(H, 2, 40 + e))
            .collect::<Vec<_>>()
    };
    let mut one_call = fresh();
    let expected = plan_in_shares(1, (&states, 4), &mut one_call, plan_rows).unwrap();
    assert_eq!(expected.len(), 5 * 2);
    // 2 threads: shares of 3 and 2 rows; 3: 2, 2 and 1; 8: one row each.
    for threads in [2, 3, 8] {
        let mut warm = fresh();
        let actions = plan_in_shares(threads, (&states, 4), &mut warm, plan_rows).unwrap();
        assert_eq!(actions.len(), expected.len());
        for (x, y) in actions.iter().zip(&expected) {
            assert!(
                (x - y).abs() < 1e-4,
                "{threads} threads: {actions:?} vs {expected:?}"
            );
        }
        for (w, v) in warm.iter().zip(&one_call) {
            for (x, y) in w.mean.iter().zip(&v.mean) {
                assert!(
                    (x - y).abs() < 1e-4,
                    "{threads} threads: warm starts differ"
                );
            }
        }
    }
}

#[test]
fn an_episodic_plan_does_not_depend_on_the_batch_it_is_in() {
    // A batch of one row and a batch of three go through different matrix-product kernels, whose
    // roundings differ in the last bits; MPPI's elites are a sort of the scores, so two scores
    // closer than that may swap, and the later steps of the elites' mean (free noise once the
    // trajectories end) then differ wholesale. With the random termination head, and with one
    // that ends every trajectory after its first step, they did on this project's AVX2 machine.
    // So the head here keeps every trajectory going (its bias at −100): what is
    // tested is that the episodic path — the mask computed from the head and applied to rewards
    // and value — does not depend on the batch. What the mask does is tested on its own below.
    batching_never_changes_a_plan(&with_termination_bias(-100.0));
}

fn batching_never_changes_a_plan(m: &WorldModel) {
    let states = [
        [0.1, -0.2, 0.3, 0.0],
        [1.0, 0.5, -0.5, 0.2],
        [-0.3, 0.0, 0.8, -1.0],
    ];
    let mut together: Vec<WarmStart> = (0..3).map(|e| WarmStart::new(H, 2, 100 + e)).collect();
    let (batched, batched_mean) = plan(
        m,
        &obs(&states),
        &mut together,
        &config(),
        STEP,
        &mut StdRng::seed_from_u64(7),
    )
    .unwrap();
    for (e, state) in states.iter().enumerate() {
        let mut alone = [WarmStart::new(H, 2, 100 + e as u64)];
        let (single, mean) = plan(
            m,
            &obs(&[*state]),
            &mut alone,
            &config(),
            STEP,
            &mut StdRng::seed_from_u64(7),
        )
        .unwrap();
        for (x, y) in single.iter().zip(&batched[e * 2..(e + 1) * 2]) {
            assert!((x - y).abs() < 1e-4, "env {e}: {single:?} vs {batched:?}");
        }
        for (x, y) in mean.iter().zip(&batched_mean[e * H * 2..(e + 1) * H * 2]) {
            assert!((x - y).abs() < 1e-4, "env {e} mean: {x} vs {y}");
        }
        assert!(single.iter().all(|a| (-1.0..=1.0).contains(a)));
    }
}

#[test]
fn the_warm_start_is_the_shifted_mean_and_a_reset_forgets_it() {
    let m = model(2);
    let mut warm = vec![WarmStart::new(H, 2, 5)];
    let mut q_rng = StdRng::seed_from_u64(3);
    let state = obs(&[[0.2, 0.2, -0.1, 0.4]]);
    let (_, mean) = plan(&m, &state, &mut warm, &config(), STEP, &mut q_rng).unwrap();
    assert_eq!(&warm[0].mean[..(H - 1) * 2], &mean[2..]);
    assert_eq!(&warm[0].mean[(H - 1) * 2..], &[0.0, 0.0]);
    assert!(mean.iter().any(|&x| x != 0.0));
    // The next plan starts from it: planning the same state again moves less than from scratch.
    let shifted = warm[0].mean.clone();
    plan(&m, &state, &mut warm, &config(), STEP, &mut q_rng).unwrap();
    assert_ne!(warm[0].mean, shifted);
    warm[0].reset();
    assert!(warm[0].mean.iter().all(|&x| x == 0.0));
}

#[test]
fn planning_finds_the_action_the_model_rewards() {
    // A model whose reward is high only for actions near (0.6, −0.4): fit its reward head on
    // random latents and actions (its Qs stay zero), then plan without exploration.
    let m = fresh_model(4, false);
    let target = [0.6f32, -0.4];
    let reward_vars: Vec<_> = m
        .named_vars()
        .into_iter()
        .filter(|(n, _)| n.starts_with("reward."))
        .map(|(_, v)| v.clone())
        .collect();
    let mut opt = cash_model::adam::Adam::new(reward_vars, 3e-3).unwrap();
    let states = Tensor::randn(0f32, 1.0, (256, 4), &Device::Cpu).unwrap();
    let z = m.encode(&states).unwrap().detach();
    for _ in 0..600 {
        let a = Tensor::rand(-1f32, 1.0, (256, 2), &Device::Cpu).unwrap();
        let t = Tensor::new(&target, &Device::Cpu).unwrap();
        let r = (a
            .broadcast_sub(&t)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_keepdim(1)
            .unwrap()
            * -3.0)
            .unwrap();
        let loss = m
            .two_hot()
            .loss(&m.reward_logits(&z, &a).unwrap(), &r)
            .unwrap()
            .mean_all()
            .unwrap();
        opt.step(&loss.backward().unwrap()).unwrap();
    }
    let mut warm = vec![WarmStart::new(H, 2, 9)];
    let config = PlannerConfig {
        samples: 256,
        iterations: 6,
        ..config()
    };
    let step = PlanStep {
        explore: false,
        ..STEP
    };
    let (action, _) = plan(
        &m,
        &obs(&[[0.0, 0.3, -0.2, 0.1]]),
        &mut warm,
        &config,
        step,
        &mut StdRng::seed_from_u64(1),
    )
    .unwrap();
    let err = ((action[0] - target[0]).powi(2) + (action[1] - target[1]).powi(2)).sqrt();
    eprintln!("planned {action:?} (error {err:.3})");
    assert!(
        err < 0.15,
        "planned {action:?}, the reward peaks at {target:?}"
    );
}

/// [`episodic_model`] with the termination head's output bias set to `bias` (+100: it fires at
/// every latent, −100: never).
fn with_termination_bias(bias: f32) -> WorldModel {
    let m = episodic_model(3);
    for (name, var) in m.named_vars() {
        if name == "termination.2.bias" {
            var.set(&Tensor::new(&[bias], &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    m
}

/// `rows` random observations and H steps of random actions in (-1, 1) for each, time-major.
fn random_rows(rows: usize, seed: u64) -> (Tensor, Vec<f32>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let observations = standard_normal(&mut rng, &[rows, 4]).unwrap();
    let actions = standard_normal(&mut rng, &[H * rows, 2])
        .unwrap()
        .tanh()
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    (observations, actions)
}

#[test]
fn a_trajectory_that_terminates_at_step_one_scores_its_first_reward_alone() {
    const ROWS: usize = 5;
    let (observations, actions) = random_rows(ROWS, 5);
    let value = |m: &WorldModel| {
        let z0 = m.encode(&observations).unwrap();
        estimate_value(m, &z0, &actions, H, Scoring::tdmpc2(0.99), [0, 1]).unwrap()
    };
    let fires = with_termination_bias(100.0);
    let z0 = fires.encode(&observations).unwrap();
    let first = Tensor::from_vec(actions[..ROWS * 2].to_vec(), (ROWS, 2), &Device::Cpu).unwrap();
    let r0: Vec<f32> = fires
        .two_hot()
        .decode(&fires.reward_logits(&z0, &first).unwrap())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let got = value(&fires);
    for (g, r) in got.iter().zip(&r0) {
        assert!((g - r).abs() < 1e-5, "{got:?} vs the first rewards {r0:?}");
    }
    // A head that never fires changes nothing: the same networks without one score the same.
    let never = value(&with_termination_bias(-100.0));
    assert_eq!(never, value(&model(3)));
    assert!(
        never.iter().zip(&got).any(|(x, y)| (x - y).abs() > 1e-3),
        "the later terms matter"
    );
}

/// The latents z_0 … z_H of `actions` (`[H][rows][2]`, time-major) rolled out by hand from `z0`.
fn rolled_out(m: &WorldModel, z0: &Tensor, actions: &[f32]) -> Vec<Tensor> {
    let rows = z0.dims()[0];
    let mut zs = vec![z0.clone()];
    for t in 0..H {
        let step = &actions[t * rows * 2..(t + 1) * rows * 2];
        let a = Tensor::from_vec(step.to_vec(), (rows, 2), &Device::Cpu).unwrap();
        zs.push(m.next(&zs[t], &a).unwrap());
    }
    zs
}

#[test]
fn pessimism_lowers_a_plan_s_value_by_half_the_pair_s_gap_at_its_end() {
    const ROWS: usize = 6;
    let m = model(4);
    let (observations, actions) = random_rows(ROWS, 8);
    let z0 = m.encode(&observations).unwrap();
    let value = |kappa: f64, pair: [usize; 2]| {
        let scoring = Scoring {
            q_pessimism: kappa,
            ..Scoring::tdmpc2(0.99)
        };
        estimate_value(&m, &z0, &actions, H, scoring, pair).unwrap()
    };
    // The gap, recomputed: the model rolled out by hand to z_H, π's mean there, both Qs.
    let z = rolled_out(&m, &z0, &actions).pop().unwrap();
    let pi = m.pi_mean(&z).unwrap();
    let [q0, q1] = m.q_values(&z, &pi, false, [0, 1]).unwrap();
    let gaps: Vec<f32> = (q0 - q1)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let (mean, min, doubled) = (value(0.0, [0, 1]), value(1.0, [0, 1]), value(2.0, [0, 1]));
    let end_weight = 0.99f32.powi(H as i32);
    for r in 0..ROWS {
        let want = end_weight * 0.5 * gaps[r];
        assert!((mean[r] - min[r] - want).abs() < 1e-4, "row {r}: κ = 1");
        assert!(
            (mean[r] - doubled[r] - 2.0 * want).abs() < 1e-4,
            "row {r}: κ = 2"
        );
    }
    assert!(
        gaps.iter().any(|&g| g > 1e-3),
        "the two Qs differ somewhere"
    );
    // One member twice has no gap to be pessimistic about.
    assert_eq!(value(1.0, [0, 0]), value(0.0, [0, 0]));
}

#[test]
fn the_prior_term_costs_each_step_its_discounted_distance_from_pi_s_mean() {
    const ROWS: usize = 6;
    let m = model(5);
    let (observations, actions) = random_rows(ROWS, 9);
    let z0 = m.encode(&observations).unwrap();
    let value = |lambda: f64, actions: &[f32]| {
        let scoring = Scoring {
            prior_coef: lambda,
            ..Scoring::tdmpc2(0.99)
        };
        estimate_value(&m, &z0, actions, H, scoring, [0, 1]).unwrap()
    };
    // The penalty recomputed: Σ_t γ^t mean_j (a_t − π̄(z_t))_j² along the rolled-out latents.
    let zs = rolled_out(&m, &z0, &actions);
    let mut penalty = [0.0f32; ROWS];
    for (t, z) in zs.iter().enumerate().take(H) {
        let pi: Vec<f32> = m
            .pi_mean(z)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (r, p) in penalty.iter_mut().enumerate() {
            let at = t * ROWS * 2 + r * 2;
            let apart: f32 = (0..2)
                .map(|j| (actions[at + j] - pi[r * 2 + j]).powi(2))
                .sum();
            *p += 0.99f32.powi(t as i32) * apart / 2.0;
        }
    }
    let (free, costed) = (value(0.0, &actions), value(3.0, &actions));
    for r in 0..ROWS {
        let want = 3.0 * penalty[r];
        assert!((free[r] - costed[r] - want).abs() < 1e-4, "row {r}");
    }
    assert!(
        penalty.iter().all(|&p| p > 1e-3),
        "random actions are away from π"
    );
    // π's own mean, step by step, costs nothing whatever λ.
    let mut z = z0.clone();
    let mut own = vec![0.0f32; H * ROWS * 2];
    for t in 0..H {
        let pi = m.pi_mean(&z).unwrap();
        own[t * ROWS * 2..(t + 1) * ROWS * 2]
            .copy_from_slice(&pi.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        z = m.next(&z, &pi).unwrap();
    }
    let (a, b) = (value(0.0, &own), value(100.0, &own));
    for r in 0..ROWS {
        assert!((a[r] - b[r]).abs() < 1e-4, "row {r}: {} vs {}", a[r], b[r]);
    }
}
