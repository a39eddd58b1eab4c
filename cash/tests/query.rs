//! Cache queries: the closest policy is chosen, an adversarial cache falls back to the online
//! policy, and malformed queries are refused by field.

use std::collections::HashMap;

use cash::cache::Cache;
use cash::policy::{CachedPolicy, NetworkKind};
use cash::query::{Query, QueryError, ONLINE_ID};
use cash::store::{Entry, Store};
use cash::CacheConfig;
use cash_model::{Device, Tensor};
use cash_proto::config::TdmpcFormulation;
use cash_proto::ParamsHeader;

const STATES: usize = 2;
const ACTIONS: usize = 5;
const KIND: NetworkKind = NetworkKind::Tabular {
    states: STATES,
    actions: ACTIONS,
};

fn cache_with(tables: &[(&str, [f32; STATES * ACTIONS])]) -> (tempfile::TempDir, Cache) {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, _) = Store::open(dir.path()).unwrap();
    let layout_hash = CachedPolicy::untrained(&KIND).unwrap().layout().hash();
    for (name, values) in tables {
        let t = Tensor::from_slice(values, (STATES, ACTIONS), &Device::Cpu).unwrap();
        let entry = Entry::new(name, "grid", "test", KIND, layout_hash);
        store
            .insert(entry, HashMap::from([("q".to_owned(), t)]))
            .unwrap();
    }
    let cache = Cache::new(store, KIND, CacheConfig::default()).unwrap();
    (dir, cache)
}

fn set_online(cache: &mut Cache, values: [f32; STATES * ACTIONS]) {
    let header = ParamsHeader {
        layout_hash: cache.online.layout().hash(),
        len: values.len() as u32,
        ..Default::default()
    };
    cache.load_online(&header, &values).unwrap();
}

fn all_actions_at(state: f32, estimates: Vec<f64>) -> Query {
    Query {
        state: vec![state],
        candidates: (0..ACTIONS).map(|a| vec![a as f32]).collect(),
        estimates,
    }
}

#[test]
fn the_policy_ranking_the_candidates_as_the_rollouts_do_is_chosen() {
    // State 1's true values order the actions 3 > 1 > 4 > 0 > 2.
    let truth = [0., 0., 0., 0., 0., 2., 4., 1., 5., 3.];
    let related = [0., 0., 0., 0., 0., 2., 5., 1., 4., 3.]; // two neighbours swapped: one pair
    let negated = truth.map(|x| -x);
    // The same task's values under a scaled and shifted reward: the same ranking.
    let scaled = truth.map(|x| 10.0 * x - 3.0);
    let (_dir, mut cache) = cache_with(&[
        ("related", related),
        ("adversarial", negated),
        ("scaled", scaled),
    ]);
    set_online(&mut cache, [0., 0., 0., 0., 0., 0., 1., 2., 3., 4.]);
    let answer = cache
        .query(&all_actions_at(1.0, vec![2.0, 4.0, 1.0, 5.0, 3.0]))
        .unwrap();
    let order: Vec<_> = answer.ranking.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(order, ["scaled", "related", "online", "adversarial"]);
    assert_eq!(answer.chosen, 3);
    let d: Vec<_> = answer.ranking.iter().map(|r| r.distance).collect();
    assert_eq!(d, [0.0, 1.0, 4.0, 10.0], "adversarial: all K(K−1)/2 pairs");
    assert_eq!(answer.gap, 1.0);
    // ε is the mean absolute error: the scaled table ranks perfectly but is far in value.
    let scaled_eps = answer.ranking[0].epsilon;
    assert!(
        (scaled_eps - (9.0 * 15.0 - 15.0) / 5.0).abs() < 1e-9,
        "{scaled_eps}"
    );
}

#[test]
fn an_adversarial_cache_falls_back_to_the_online_policy() {
    let truth = [1., 2., 3., 4., 5., 0., 0., 0., 0., 0.];
    let (_dir, mut cache) = cache_with(&[("negated", truth.map(|x| -x)), ("flat", [0.; 10])]);
    set_online(&mut cache, truth);
    let answer = cache
        .query(&all_actions_at(0.0, vec![1., 2., 3., 4., 5.]))
        .unwrap();
    assert_eq!(answer.chosen, ONLINE_ID);
    assert_eq!(answer.ranking[0].distance, 0.0);
    // All ties in the flat table: every pair tied in one ranking only, ½ each.
    let flat = answer.ranking.iter().find(|r| r.name == "flat").unwrap();
    assert_eq!(flat.distance, 5.0);
    // A cache as good as the online policy does not displace it.
    let (_dir, mut cache) = cache_with(&[("copy", truth)]);
    set_online(&mut cache, truth);
    let answer = cache
        .query(&all_actions_at(0.0, vec![1., 2., 3., 4., 5.]))
        .unwrap();
    assert_eq!((answer.chosen, answer.gap), (ONLINE_ID, 0.0));
}

#[test]
fn malformed_queries_are_refused_by_field() {
    let (_dir, mut cache) = cache_with(&[]);
    let good = all_actions_at(0.0, vec![1., 2., 3., 4., 5.]);
    assert!(cache.query(&good).is_ok());
    let field = |q: Query| match cache_with(&[]).1.query(&q) {
        Err(QueryError::Invalid { field, message }) => format!("{field}: {message}"),
        other => panic!("{other:?}"),
    };
    let mut q = good.clone();
    q.estimates[2] = f64::NAN;
    assert!(field(q).starts_with("estimates: value NaN at 2"));
    let mut q = good.clone();
    q.estimates.pop();
    assert!(field(q).starts_with("estimates: 4 given for 5"));
    let mut q = good.clone();
    q.state = vec![0.0, 1.0];
    assert!(field(q).starts_with("state: 2 values"));
    let mut q = good.clone();
    q.state = vec![2.0];
    assert!(field(q).starts_with("state: 2 is not an index below 2"));
    let mut q = good.clone();
    q.candidates[1] = vec![0.5];
    assert!(field(q).starts_with("candidates: 0.5 is not an index"));
    let mut q = good.clone();
    q.candidates[4] = vec![1.0, 2.0];
    assert!(field(q).starts_with("candidates: candidate 4 has 2 values"));
    let q = Query {
        candidates: vec![vec![0.0]],
        estimates: vec![1.0],
        ..good.clone()
    };
    assert!(field(q).starts_with("candidates: 1 given; ranking needs at least 2"));
    let many = CacheConfig::default().max_candidates + 1;
    let q = Query {
        candidates: vec![vec![0.0]; many],
        estimates: vec![0.0; many],
        ..good
    };
    assert!(field(q).contains("at most 256 (cache.max_candidates)"));
}

#[test]
fn a_world_model_ranks_itself_at_distance_zero_and_its_negation_last() {
    use cash_proto::config::TdmpcCritic::{BatchRenorm, Ensemble};
    for (formulation, critic) in [
        (TdmpcFormulation::TdMpc2, Ensemble),
        (TdmpcFormulation::TdMpc, Ensemble),
        (TdmpcFormulation::TdMpc2, BatchRenorm),
    ] {
        world_model_and_its_negation(formulation, critic);
    }
}

fn world_model_and_its_negation(
    formulation: TdmpcFormulation,
    critic: cash_proto::config::TdmpcCritic,
) {
    let config = cash_proto::config::TdmpcConfig {
        latent_dim: 16,
        enc_dim: 32,
        mlp_dim: 32,
        formulation,
        critic,
        critic_dim: 32,
        ..Default::default()
    };
    let kind = NetworkKind::Tdmpc {
        obs_dim: 4,
        act_dim: 2,
        config: Box::new(config),
    };
    let dir = tempfile::tempdir().unwrap();
    let (mut store, _) = Store::open(dir.path()).unwrap();
    // Random but finite parameters: the untrained model's heads are zero, so perturb them all.
    let mut model = CachedPolicy::untrained(&kind).unwrap();
    let len = model.layout().len();
    let mut params: Vec<f32> = (0..len)
        .map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * 0.3)
        .collect();
    // A renormalised critic's running variances must stay variances.
    let mut at = 0;
    for (name, shape) in model.layout().entries() {
        let n: usize = shape.iter().product();
        if name.ends_with("running_var") {
            params[at..at + n]
                .iter_mut()
                .for_each(|v| *v = v.abs() + 0.5);
        }
        at += n;
    }
    let header = ParamsHeader {
        layout_hash: model.layout().hash(),
        len: len as u32,
        ..Default::default()
    };
    model.load_published(&header, &params).unwrap();
    let tensors: HashMap<_, _> = model.named_tensors().into_iter().collect();
    let entry = Entry::new("walker", "t", "test", kind.clone(), header.layout_hash);
    let id = store.insert(entry.clone(), tensors).unwrap();
    let negated = model.q_negated_tensors().unwrap();
    let adversary = store
        .insert(
            Entry {
                name: "adversary".into(),
                ..entry
            },
            negated,
        )
        .unwrap();
    drop(store);
    let (store, skipped) = Store::open(dir.path()).unwrap();
    assert!(skipped.is_empty(), "{skipped:?}");

    let state = query_state();
    let candidates: Vec<Vec<f32>> = (0..8)
        .map(|k| vec![k as f32 / 8.0 - 0.5, 0.3 - k as f32 / 10.0])
        .collect();
    let flat: Vec<f32> = candidates.concat();
    let mut estimates = Vec::new();
    model
        .q_values(&state, &flat, 8, 0.0, &mut estimates)
        .unwrap();
    assert!(estimates.iter().all(|q| q.is_finite()));
    assert!(
        estimates.windows(2).any(|w| w[0] != w[1]),
        "distinct values: {estimates:?}"
    );
    let estimates_again = estimates.clone();
    let mut cache = Cache::new(store, kind.clone(), CacheConfig::default()).unwrap();
    let answer = cache
        .query(&Query {
            state,
            candidates,
            estimates,
        })
        .unwrap();
    assert_eq!(answer.chosen, id, "{answer:?}");
    assert_eq!(answer.ranking[0].distance, 0.0);
    assert!(answer.ranking[0].epsilon < 1e-6);
    // The untrained online model's zero heads (TD-MPC2) tie every pair: it ranks behind; the
    // negated copy reverses every pair, the largest distance there is.
    let last = answer.ranking.last().unwrap();
    assert_eq!((last.id, last.distance), (adversary, 28.0), "{answer:?}");
    let (_, stored) = cache.store.get(adversary).unwrap();
    let mut negated = Vec::new();
    stored
        .q_values(&query_state(), &flat, 8, 0.0, &mut negated)
        .unwrap();
    for (q, n) in estimates_again.iter().zip(&negated) {
        assert!((q + n).abs() <= 1e-4 * q.abs().max(1.0), "{q} vs {n}");
    }
    // The acting adversary: π's mean negated exactly, its Q the original's.
    let tensors = model.acts_negated_tensors().unwrap();
    let acting = CachedPolicy::build(&kind, header.layout_hash, &tensors).unwrap();
    let states = [query_state(), vec![-0.4, 0.2, 0.0, 0.7]].concat();
    let (ours, theirs) = (
        model.act_rows(&states, 2).unwrap(),
        acting.act_rows(&states, 2).unwrap(),
    );
    assert!(ours.iter().any(|a| *a != 0.0), "{ours:?}");
    assert_eq!(theirs, ours.iter().map(|a| -a).collect::<Vec<_>>());
    let mut same = Vec::new();
    acting
        .q_values(&query_state(), &flat, 8, 0.0, &mut same)
        .unwrap();
    assert_eq!(same, estimates_again, "its Q is the original's");
}

fn query_state() -> Vec<f32> {
    vec![0.1, -0.2, 0.3, 0.05]
}
