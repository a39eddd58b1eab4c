//! TD-MPC's learner against known answers: what each loss learns, what the mask keeps out,
//! the n-step targets by hand, and exact resume.

use super::*;
use cash_model::tdmpc::TdmpcShape;
use cash_proto::config::TdmpcFormulation;
use rand::{Rng, SeedableRng};

fn shape(formulation: TdmpcFormulation) -> TdmpcShape {
    TdmpcShape {
        obs_dim: 5,
        act_dim: 2,
        config: TdmpcConfig {
            formulation,
            latent_dim: 16,
            enc_dim: 32,
            mlp_dim: 32,
            bins: 21,
            ..TdmpcConfig::cpu()
        },
    }
}

/// A batch from a fixed linear system: s' = 0.9 s + B a, r = −|s|² (learnable, not trivial).
fn batch(rng: &mut StdRng, horizon: usize, b: usize) -> SubTrajectories {
    let (o, a) = (5, 2);
    let mut obs = vec![0.0f32; (horizon + 1) * b * o];
    let mut actions = vec![0.0f32; horizon * b * a];
    let mut rewards = vec![0.0f32; horizon * b];
    for i in 0..b {
        let mut s: Vec<f32> = (0..o).map(|_| rng.random_range(-1.0..1.0)).collect();
        for t in 0..=horizon {
            obs[(t * b + i) * o..(t * b + i + 1) * o].copy_from_slice(&s);
            if t == horizon {
                break;
            }
            let act: Vec<f32> = (0..a).map(|_| rng.random_range(-1.0..1.0)).collect();
            actions[(t * b + i) * a..(t * b + i + 1) * a].copy_from_slice(&act);
            rewards[t * b + i] = -s.iter().map(|x| x * x).sum::<f32>();
            s = s
                .iter()
                .enumerate()
                .map(|(k, x)| 0.9 * x + 0.3 * act[k % a])
                .collect();
        }
    }
    let d = &Device::Cpu;
    SubTrajectories {
        obs: Tensor::from_vec(obs, (horizon + 1, b, o), d).unwrap(),
        actions: Tensor::from_vec(actions, (horizon, b, a), d).unwrap(),
        rewards: Tensor::from_vec(rewards, (horizon, b, 1), d).unwrap(),
        terminated: Tensor::zeros((horizon, b, 1), cash_model::DType::F32, d).unwrap(),
        cached: Tensor::zeros((horizon, b, 1), cash_model::DType::F32, d).unwrap(),
        valid: None,
    }
}

fn episodic(shape: &TdmpcShape) -> TdmpcShape {
    let mut s = shape.clone();
    s.config.episodic = Some(true);
    s
}

/// [`batch`] where step t terminates exactly when s_{t+1}'s first value exceeds 0.3: a rule of
/// the next state, which the head sees through the predicted next latent.
fn terminating_batch(rng: &mut StdRng, horizon: usize, b: usize) -> SubTrajectories {
    let mut data = batch(rng, horizon, b);
    let first = data
        .obs
        .narrow(0, 1, horizon)
        .unwrap()
        .narrow(2, 0, 1)
        .unwrap();
    data.terminated = first
        .gt(0.3)
        .unwrap()
        .to_dtype(cash_model::DType::F32)
        .unwrap();
    data
}

#[test]
fn the_termination_head_learns_a_known_rule_from_data() {
    let mut rng = StdRng::seed_from_u64(4);
    let shape = episodic(&shape(TdmpcFormulation::TdMpc2));
    let model = WorldModel::new(&shape, 5, &Device::Cpu).unwrap();
    let mut learner = Tdmpc::new(model, &shape.config).unwrap();
    let mut first_loss = None;
    for _ in 0..400 {
        let data = terminating_batch(&mut rng, 3, 64);
        let stats = learner.update(&data, &mut rng).unwrap();
        first_loss.get_or_insert(stats.termination);
    }
    // Fresh data: the head's calls on the encoded next states against the rule.
    let data = terminating_batch(&mut rng, 3, 256);
    let z = learner
        .model
        .encode(&data.obs.narrow(0, 1, 3).unwrap())
        .unwrap();
    let logits = learner.model.termination_logit(&z).unwrap().unwrap();
    let called = logits
        .gt(0.0)
        .unwrap()
        .to_dtype(cash_model::DType::F32)
        .unwrap();
    let wrong = (called - &data.terminated)
        .unwrap()
        .abs()
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let rate = data
        .terminated
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!((0.15..0.5).contains(&rate), "both classes present: {rate}");
    assert!(wrong < 0.05, "{:.1} % of calls wrong", wrong * 100.0);
    assert!(first_loss.unwrap() > 0.5, "it started untrained");
}

#[test]
fn a_checkpoint_from_before_the_head_is_refused_by_name() {
    let base = shape(TdmpcFormulation::TdMpc2);
    let old = Tdmpc::new(
        WorldModel::new(&base, 1, &Device::Cpu).unwrap(),
        &base.config,
    )
    .unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("old.safetensors");
    cash_model::checkpoint::save(&path, &old.state_tensors().unwrap(), &serde_json::json!({}))
        .unwrap();
    let ckpt = cash_model::checkpoint::load(&path).unwrap();
    let new_shape = episodic(&base);
    let mut new = Tdmpc::new(
        WorldModel::new(&new_shape, 1, &Device::Cpu).unwrap(),
        &new_shape.config,
    )
    .unwrap();
    let e = new
        .restore(&ckpt, old.optimizer_steps())
        .unwrap_err()
        .to_string();
    assert!(e.contains("termination"), "{e}");
}

#[test]
fn every_parameter_receives_a_gradient() {
    for formulation in [TdmpcFormulation::TdMpc2, TdmpcFormulation::TdMpc] {
        let mut rng = StdRng::seed_from_u64(1);
        let model = WorldModel::new(&shape(formulation), 3, &Device::Cpu).unwrap();
        let mut learner = Tdmpc::new(model, &TdmpcConfig::cpu()).unwrap();
        // TD-MPC2's zero-initialised heads pass no gradient back until their first step.
        let data = batch(&mut rng, 3, 16);
        learner.update(&data, &mut rng).unwrap();
        // The model's losses reach the encoder, dynamics, reward and Qs; the policy loss the policy.
        let z = learner.model.encode(&data.obs.get(0).unwrap()).unwrap();
        let a = data.actions.get(0).unwrap();
        let h = learner.model.two_hot();
        let mut loss = (learner
            .model
            .next(&z, &a)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap()
            + h.loss(
                &learner.model.reward_logits(&z, &a).unwrap(),
                &data.rewards.get(0).unwrap(),
            )
            .unwrap()
            .mean_all()
            .unwrap())
        .unwrap();
        for q in learner.model.q_logits(&z, &a, false, None).unwrap() {
            loss = (loss + q.sqr().unwrap().mean_all().unwrap()).unwrap();
        }
        let model_grads = loss.backward().unwrap();
        let policy_grads = learner
            .policy_loss(
                &z.detach().unsqueeze(0).unwrap(),
                &Tensor::ones(1, cash_model::DType::F32, &Device::Cpu).unwrap(),
                &data.first(1).unwrap(),
                &mut rng,
            )
            .unwrap()
            .backward()
            .unwrap();
        let policy_ids: Vec<_> = learner.model.policy_vars().iter().map(|v| v.id()).collect();
        for (name, var) in learner.model.named_vars() {
            let grads = if policy_ids.contains(&var.id()) {
                &policy_grads
            } else {
                &model_grads
            };
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{formulation:?}: {name} has no gradient"));
            let norm = g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(norm > 0.0, "{formulation:?}: {name} has a zero gradient");
        }
    }
}

#[test]
fn the_behaviour_term_pulls_the_policy_to_the_replay_s_actions() {
    // The replay's actions are one fixed action everywhere; with the behaviour term the
    // policy's mean goes to it, without it the policy follows Q alone and stays away. With
    // `behaviour_on = "cached"` only the steps marked as a cached policy's pull: all of them
    // marked is the term on every action, none marked is no term.
    let target = [0.5f32, -0.3];
    let distance_after = |coef: f64, on: BehaviourOn, marked: f32| {
        let mut rng = StdRng::seed_from_u64(11);
        let s = shape(TdmpcFormulation::TdMpc2);
        let config = TdmpcConfig {
            behaviour_coef: coef,
            behaviour_on: on,
            ..s.config.clone()
        };
        let model = WorldModel::new(&s, 3, &Device::Cpu).unwrap();
        let mut learner = Tdmpc::new(model, &config).unwrap();
        let mut data = batch(&mut rng, 3, 64);
        data.actions = Tensor::from_vec(target.repeat(3 * 64), (3, 64, 2), &Device::Cpu).unwrap();
        data.cached = (data.cached + f64::from(marked)).unwrap();
        for _ in 0..150 {
            learner.update(&data, &mut rng).unwrap();
        }
        let z = learner.model.encode(&data.obs.get(0).unwrap()).unwrap();
        let mean = learner.model.pi_mean(&z).unwrap();
        let want = Tensor::from_vec(target.repeat(64), (64, 2), &Device::Cpu).unwrap();
        (mean - want)
            .unwrap()
            .sqr()
            .unwrap()
            .sum(1)
            .unwrap()
            .sqrt()
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let with = distance_after(10.0, BehaviourOn::Executed, 0.0);
    let without = distance_after(0.0, BehaviourOn::Executed, 0.0);
    assert!(with < 0.1, "with the term: {with}");
    assert!(without > 3.0 * with, "without it: {without}, with: {with}");
    let all_cached = distance_after(10.0, BehaviourOn::Cached, 1.0);
    let none_cached = distance_after(10.0, BehaviourOn::Cached, 0.0);
    assert!(
        (all_cached - with).abs() < 1e-5,
        "all marked: {all_cached}, with: {with}"
    );
    assert!(
        (none_cached - without).abs() < 1e-5,
        "none marked: {none_cached}, without: {without}"
    );
}

/// Sub-trajectories of fresh random states (nothing to predict from one step to the next),
/// the step index written into the last observation value, every one ending in a fall at
/// its last step: reward 1 before it, −5 on it. As in a replay where windows never cross an
/// episode's end, the states just before a fall occur only after a window's first step.
fn falling_batch(rng: &mut StdRng, horizon: usize, b: usize) -> SubTrajectories {
    let (o, a) = (5, 2);
    let obs: Vec<f32> = (0..=horizon)
        .flat_map(|t| (0..b).map(move |_| t))
        .flat_map(|t| {
            let mut s: Vec<f32> = (0..o - 1).map(|_| rng.random_range(-1.0..1.0)).collect();
            s.push(t as f32);
            s
        })
        .collect();
    let actions: Vec<f32> = (0..horizon * b * a)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let d = &Device::Cpu;
    // `at` on the last step, `before` on the others, for every sub-trajectory.
    let per_step = |at: f32, before: f32| {
        let column: Vec<f32> = (1..=horizon)
            .map(|t| if t == horizon { at } else { before })
            .collect();
        Tensor::from_vec(column, (horizon, 1, 1), d)
            .and_then(|t| t.broadcast_as((horizon, b, 1))?.contiguous())
            .unwrap()
    };
    SubTrajectories {
        obs: Tensor::from_vec(obs, (horizon + 1, b, o), d).unwrap(),
        actions: Tensor::from_vec(actions, (horizon, b, a), d).unwrap(),
        rewards: per_step(-5.0, 1.0),
        terminated: per_step(1.0, 0.0),
        cached: per_step(0.0, 0.0),
        valid: None,
    }
}

#[test]
fn the_encoded_term_teaches_q_the_states_before_a_fall() {
    // Q's mean error at the encoded state of the fall's own step (TD target −5), after the
    // same updates with and without `encoded_coef`.
    let error_after = |coef: f64| {
        let mut rng = StdRng::seed_from_u64(12);
        let s = episodic(&shape(TdmpcFormulation::TdMpc2));
        let config = TdmpcConfig {
            encoded_coef: coef,
            lr: 3e-3,
            ..s.config.clone()
        };
        let model = WorldModel::new(&s, 3, &Device::Cpu).unwrap();
        let mut learner = Tdmpc::new(model, &config).unwrap();
        for _ in 0..400 {
            let data = falling_batch(&mut rng, 3, 64);
            learner.update(&data, &mut rng).unwrap();
        }
        let data = falling_batch(&mut rng, 3, 256);
        let z = learner.model.encode(&data.obs.get(2).unwrap()).unwrap();
        let q = learner
            .model
            .q_mean(&z, &data.actions.get(2).unwrap())
            .unwrap();
        let error = (q + 5.0).unwrap().abs().unwrap().mean_all().unwrap();
        error.to_scalar::<f32>().unwrap()
    };
    let (with, without) = (error_after(1.0), error_after(0.0));
    // Without the term Q reads the states before a fall like any other (~3, climbing toward
    // the never-falling value) as Walker2d's Q did; with it, −5 (seen: 0.02 and 5.8 apart).
    assert!(with < 0.5, "with the term: {with}");
    assert!(without > 2.0, "without it: {without}, with: {with}");
}

/// [`batch`] (`[H + 1, B, 5]` observations, 2-d actions) where window b ends early after
/// `len(b)` steps, terminal there, and its padding is filled with `fill`; `masked` false
/// leaves out the mask, as if the padding were real steps.
fn ending_early(
    data: &SubTrajectories,
    len: impl Fn(usize) -> usize,
    fill: f32,
    masked: bool,
) -> SubTrajectories {
    let values = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    let (mut obs, mut actions) = (values(&data.obs), values(&data.actions));
    let (mut rewards, mut terminated) = (values(&data.rewards), values(&data.terminated));
    let (h, b) = (data.actions.dims()[0], data.actions.dims()[1]);
    let mut valid = vec![1.0f32; h * b];
    for w in 0..b {
        let len = len(w);
        terminated[(len - 1) * b + w] = 1.0;
        for t in len..h {
            valid[t * b + w] = 0.0;
            rewards[t * b + w] = fill;
            terminated[t * b + w] = 1.0;
            actions[(t * b + w) * 2..(t * b + w + 1) * 2].fill(fill);
            obs[((t + 1) * b + w) * 5..((t + 1) * b + w + 1) * 5].fill(fill);
        }
    }
    let d = &Device::Cpu;
    SubTrajectories {
        obs: Tensor::from_vec(obs, data.obs.dims(), d).unwrap(),
        actions: Tensor::from_vec(actions, data.actions.dims(), d).unwrap(),
        rewards: Tensor::from_vec(rewards, data.rewards.dims(), d).unwrap(),
        terminated: Tensor::from_vec(terminated, data.terminated.dims(), d).unwrap(),
        cached: data.cached.clone(),
        valid: masked.then(|| Tensor::from_vec(valid, (h, b, 1), d).unwrap()),
    }
}

#[test]
fn the_padding_after_an_early_end_reaches_no_loss_and_no_gradient() {
    // Windows end after 1, 2 or 3 steps; two batches differ only in their padding's values.
    // Every loss and every learnt tensor (networks, optimiser moments, Q scale) must come
    // out bit-identical; without the mask the padding would change them.
    let s = episodic(&shape(TdmpcFormulation::TdMpc2));
    let config = TdmpcConfig {
        encoded_coef: 1.0,
        behaviour_coef: 1.0,
        ..s.config.clone()
    };
    let data = batch(&mut StdRng::seed_from_u64(12), 3, 48);
    let run = |fill: f32, masked: bool| {
        let model = WorldModel::new(&s, 7, &Device::Cpu).unwrap();
        let mut learner = Tdmpc::new(model, &config).unwrap();
        let data = ending_early(&data, |w| 1 + w % 3, fill, masked);
        let mut rng = StdRng::seed_from_u64(13);
        let stats: Vec<[f32; 5]> = (0..4)
            .map(|_| {
                let st = learner.update(&data, &mut rng).unwrap();
                [
                    st.consistency,
                    st.reward,
                    st.value,
                    st.policy,
                    st.termination,
                ]
            })
            .collect();
        let state: Vec<Vec<f32>> = learner
            .state_tensors()
            .unwrap()
            .iter()
            .map(|(_, t)| t.flatten_all().unwrap().to_vec1().unwrap())
            .collect();
        (stats, state)
    };
    let (a, b) = (run(0.5, true), run(-3.0, true));
    assert_eq!(a.0, b.0, "the padding changed a loss");
    assert!(a.1 == b.1, "the padding changed a learnt tensor");
    let (c, d) = (run(0.5, false), run(-3.0, false));
    assert_ne!(c.0, d.0, "unmasked, the padding would count");
    assert_ne!(a.0, c.0, "the mask changes nothing");
}

/// [`shape`] with CrossQ's critic, 64 wide, and its two Qs.
fn renormalised(shape: &TdmpcShape) -> TdmpcShape {
    let mut s = shape.clone();
    s.config.critic = cash_proto::config::TdmpcCritic::BatchRenorm;
    s.config.critic_dim = 64;
    s.config.num_q = 2;
    // Every step of the window, so that tests see the critic at each depth before a fall.
    s.config.critic_steps = 3;
    s
}

#[test]
fn a_restored_checkpoint_continues_exactly() {
    let mut first_step_only = renormalised(&shape(TdmpcFormulation::TdMpc2));
    first_step_only.config.critic_steps = 1;
    for s in [
        shape(TdmpcFormulation::TdMpc2),
        renormalised(&shape(TdmpcFormulation::TdMpc2)),
        first_step_only,
    ] {
        let mut rng = StdRng::seed_from_u64(5);
        let config = TdmpcConfig {
            // Past the warm-up, so the renormalisation's corrections read the statistics.
            renorm_warmup: 3,
            ..s.config.clone()
        };
        let new = || {
            let model = WorldModel::new(&s, 6, &Device::Cpu).unwrap();
            Tdmpc::new(model, &config).unwrap()
        };
        let mut a = new();
        let data = batch(&mut rng, 3, 32);
        for _ in 0..5 {
            a.update(&data, &mut rng).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("learner.safetensors");
        let meta = serde_json::json!({});
        cash_model::checkpoint::save(&path, &a.state_tensors().unwrap(), &meta).unwrap();
        let mut b = new();
        b.restore(
            &cash_model::checkpoint::load(&path).unwrap(),
            a.optimizer_steps(),
        )
        .unwrap();
        let (mut ra, mut rb) = (StdRng::seed_from_u64(9), StdRng::seed_from_u64(9));
        for _ in 0..3 {
            let (sa, sb) = (
                a.update(&data, &mut ra).unwrap(),
                b.update(&data, &mut rb).unwrap(),
            );
            assert_eq!(
                (sa.consistency, sa.reward, sa.value, sa.policy),
                (sb.consistency, sb.reward, sb.value, sb.policy),
                "{:?}, {} steps",
                s.config.critic,
                s.config.critic_steps
            );
        }
        let mut names = vec!["q0.0.weight"];
        if a.model.renorm_critic() {
            names = vec!["q0.l0.weight", "q1.bn2.running_var", "adam.critic.m0"];
        }
        for name in names {
            let mut broken = cash_model::checkpoint::load(&path).unwrap();
            assert!(broken.tensors.remove(name).is_some(), "{name} is saved");
            let err = new().restore(&broken, a.optimizer_steps()).unwrap_err();
            assert!(err.to_string().contains(name), "{err}");
        }
    }
}

#[test]
fn a_renormalised_critic_learns_the_values_before_a_fall() {
    // Windows of three steps whose states carry their step t; rewards 1, 2, −5 (so that the
    // model's reward loss makes the latent tell the steps apart: the critic's gradient does
    // not reach it) and the third step a fall, so the values are known: Q(s_2) = −5,
    // Q(s_1) = 2 + γ·(−5), Q(s_0) = 1 + γ·Q(s_1). Q(s_0) and Q(s_1) are reached only
    // through the critic's own bootstrap at (h(s_{t+1}), π), taken in its training pass.
    let mut rng = StdRng::seed_from_u64(12);
    let mut s = renormalised(&episodic(&shape(TdmpcFormulation::TdMpc2)));
    // Running statistics that follow within ~10 updates: at CrossQ's 0.01 they lag a critic
    // (and an encoder) that changes this fast on 400 updates, and inference mode reads them.
    s.config.renorm_momentum = 0.1;
    // The replay's actions are uniform and the value does not depend on them; the behaviour
    // term holds π inside them, so that the bootstrap reads Q where it was trained (a free
    // π finds the actions where an untrained Q extrapolates high).
    s.config.behaviour_coef = 10.0;
    let model = WorldModel::new(&s, 3, &Device::Cpu).unwrap();
    let mut learner = Tdmpc::new(model, &s.config).unwrap();
    let before: Vec<Vec<f32>> = learner
        .model
        .renorm_critic_vars()
        .iter()
        .map(|v| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
        .collect();
    let rewards = |b: usize| {
        let column = Tensor::new(&[1f32, 2.0, -5.0], &Device::Cpu).unwrap();
        column
            .reshape((3, 1, 1))
            .unwrap()
            .repeat((1, b, 1))
            .unwrap()
    };
    let falling = |rng: &mut StdRng, b: usize| SubTrajectories {
        rewards: rewards(b),
        ..falling_batch(rng, 3, b)
    };
    for _ in 0..800 {
        let stats = learner.update(&falling(&mut rng, 64), &mut rng).unwrap();
        assert!(stats.value.is_finite());
    }
    let after = learner.model.renorm_critic_vars();
    for (b, a) in before.iter().zip(&after) {
        let a: Vec<f32> = a.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert_ne!(b, &a, "every parameter of the critic is trained");
    }
    let gamma = s.config.discount as f32;
    let q1 = 2.0 + gamma * -5.0;
    let data = falling(&mut rng, 256);
    for (t, want) in [(2, -5.0), (1, q1), (0, 1.0 + gamma * q1)] {
        let z = learner.model.encode(&data.obs.get(t).unwrap()).unwrap();
        let q = learner
            .model
            .q_mean(&z, &data.actions.get(t).unwrap())
            .unwrap();
        let error = scalar(
            &(q - f64::from(want))
                .unwrap()
                .abs()
                .unwrap()
                .mean_all()
                .unwrap(),
        )
        .unwrap();
        assert!(error < 0.5, "step {t}: Q is off by {error} from {want}");
    }
}

#[test]
fn updates_fit_a_fixed_batch() {
    for formulation in [TdmpcFormulation::TdMpc2, TdmpcFormulation::TdMpc] {
        let mut rng = StdRng::seed_from_u64(2);
        let model = WorldModel::new(&shape(formulation), 4, &Device::Cpu).unwrap();
        let config = TdmpcConfig {
            lr: 3e-3,
            ..TdmpcConfig::cpu()
        };
        let mut learner = Tdmpc::new(model, &config).unwrap();
        let data = batch(&mut rng, 3, 64);
        let first = learner.update(&data, &mut rng).unwrap();
        let mut last = first;
        for _ in 0..150 {
            last = learner.update(&data, &mut rng).unwrap();
        }
        assert!(
            last.reward < 0.5 * first.reward && last.consistency.is_finite(),
            "{formulation:?}: reward loss {} → {}",
            first.reward,
            last.reward
        );
    }
}

#[test]
fn the_pessimistic_q_is_the_members_mean_less_beta_deviations() {
    let mut rng = StdRng::seed_from_u64(6);
    let s = shape(TdmpcFormulation::TdMpc2);
    let model = WorldModel::new(&s, 4, &Device::Cpu).unwrap();
    let config = TdmpcConfig {
        lr: 3e-3,
        ..s.config.clone()
    };
    // TD-MPC2's Q heads start at zero, where every member agrees; training parts them.
    let mut learner = Tdmpc::new(model, &config).unwrap();
    for _ in 0..20 {
        let data = batch(&mut rng, 3, 32);
        learner.update(&data, &mut rng).unwrap();
    }
    let m = &learner.model;
    let data = batch(&mut rng, 3, 16);
    let z = m.encode(&data.obs.get(0).unwrap()).unwrap();
    let a = data.actions.get(0).unwrap();
    let members: Vec<Vec<f32>> = m
        .q_logits(&z, &a, false, None)
        .unwrap()
        .iter()
        .map(|l| {
            m.two_hot()
                .decode(l)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        })
        .collect();
    let column = |beta: f64| -> Vec<f32> {
        m.q_lower(&z, &a, beta)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    let mean = m
        .q_mean(&z, &a)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(column(0.0), mean, "β = 0 is the mean, exactly");
    let lowered = column(2.5);
    let n = members.len() as f64;
    let mut spread = 0.0f64;
    for (i, &got) in lowered.iter().enumerate() {
        let values: Vec<f64> = members.iter().map(|q| f64::from(q[i])).collect();
        let mu = values.iter().sum::<f64>() / n;
        let sd = (values.iter().map(|v| (v - mu).powi(2)).sum::<f64>() / n).sqrt();
        spread = spread.max(sd);
        let want = mu - 2.5 * sd;
        assert!(
            (f64::from(got) - want).abs() < 1e-4 * (1.0 + want.abs()),
            "{got} vs {want}"
        );
    }
    assert!(
        spread > 1e-3,
        "the members disagree after training: {spread}"
    );
}

/// `[T, B, 1]` from rows of `B` values per step.
fn steps(rows: &[&[f32]]) -> Tensor {
    let b = rows[0].len();
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.to_vec()).collect();
    Tensor::from_vec(flat, (rows.len(), b, 1), &Device::Cpu).unwrap()
}

#[test]
fn n_step_targets_sum_the_window_s_rewards_until_a_termination_then_bootstrap() {
    // H = 2, n = 3: windows of 4 steps. Element 0 runs on; element 1 ends at step 1.
    let rewards = steps(&[&[1.0, 1.0], &[2.0, 2.0], &[4.0, 5.0], &[8.0, 9.0]]);
    let terminated = steps(&[&[0.0, 0.0], &[0.0, 1.0], &[0.0, 0.0], &[0.0, 0.0]]);
    // V_2 and V_3: the values at s_3 and s_4.
    let bootstrap = steps(&[&[10.0, 20.0], &[30.0, 40.0]]);
    let g = 0.5f64;
    let got = n_step_targets(&rewards, &terminated, &bootstrap, g, 3, 2).unwrap();
    let got: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
    let want = [
        // t = 0: r0 + γ r1 + γ² r2 + γ³ V_2.
        1.0 + 0.5 * 2.0 + 0.25 * 4.0 + 0.125 * 10.0,
        // Element 1 ends at step 1: r0 + γ r1, nothing after.
        1.0 + 0.5 * 2.0,
        // t = 1: r1 + γ r2 + γ² r3 + γ³ V_3.
        2.0 + 0.5 * 4.0 + 0.25 * 8.0 + 0.125 * 30.0,
        2.0,
    ];
    for (got, want) in got.iter().zip(want) {
        assert!((got - want).abs() < 1e-6, "{got} against {want}");
    }
}

#[test]
fn one_step_targets_are_td_mpc2_s_bit_for_bit() {
    let mut rng = StdRng::seed_from_u64(3);
    let d = &Device::Cpu;
    let r = standard_normal(&mut rng, &[3, 8, 1]).unwrap();
    let v = standard_normal(&mut rng, &[3, 8, 1]).unwrap();
    let flags: Vec<f32> = (0..24).map(|i| f32::from(i % 5 == 0)).collect();
    let done = Tensor::from_vec(flags, (3, 8, 1), d).unwrap();
    let td_mpc2 = (&r
        + ((1.0 - &done).unwrap() * &v)
            .unwrap()
            .affine(0.99, 0.0)
            .unwrap())
    .unwrap();
    let ours = n_step_targets(&r, &done, &v, 0.99, 1, 3).unwrap();
    let bits = |t: &Tensor| -> Vec<u32> {
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        v.iter().map(|x| x.to_bits()).collect()
    };
    assert_eq!(bits(&ours), bits(&td_mpc2));
}

#[test]
fn the_steps_after_the_horizon_reach_only_the_value_s_targets() {
    // td_steps = 2: windows of H + 1 = 4 steps. Two windows that differ only in the reward of
    // their last step: the model's losses read the first 3 steps and are equal; the targets of
    // step 2 read the last reward, so the Qs learn differently.
    let config = TdmpcConfig {
        td_steps: 2,
        ..TdmpcConfig::cpu()
    };
    let run = |last_reward: f32| {
        let model = WorldModel::new(&shape(TdmpcFormulation::TdMpc2), 6, &Device::Cpu).unwrap();
        let mut learner = Tdmpc::new(model, &config).unwrap();
        assert_eq!(learner.window_steps(), 4);
        let mut data = batch(&mut StdRng::seed_from_u64(7), 4, 16);
        let mut rewards: Vec<f32> = data.rewards.flatten_all().unwrap().to_vec1().unwrap();
        rewards[3 * 16..].fill(last_reward);
        data.rewards = Tensor::from_vec(rewards, (4, 16, 1), &Device::Cpu).unwrap();
        let stats = learner
            .update(&data, &mut StdRng::seed_from_u64(8))
            .unwrap();
        let q: Vec<Vec<f32>> = learner
            .state_tensors()
            .unwrap()
            .iter()
            .filter(|(name, _)| name.starts_with("q0."))
            .map(|(_, t)| t.flatten_all().unwrap().to_vec1().unwrap())
            .collect();
        assert!(!q.is_empty());
        (stats, q)
    };
    let ((a, qa), (b, qb)) = (run(-1.0), run(5.0));
    // (The Qs' last layers start at zero, TD-MPC2's init, so a first value loss is the same
    // for any target; its gradient is not.)
    assert_eq!(
        (a.consistency, a.reward, a.value),
        (b.consistency, b.reward, b.value)
    );
    assert!(qa != qb, "the extra step's reward reached no target");
}
