//! A learner rebuilt from its replay log holds the same replay, record for record, as the one
//! that wrote the log: tested by feeding one learner samples as the services would (resends,
//! a gap, a non-finite record among them), restoring a second from the log alone, and drawing
//! the same batches and updates from both.

use std::time::Instant;

use cash_proto::config::Algorithm as AlgorithmId;
use cash_proto::{RecordTags, RunConfig};

use super::*;

fn config(algorithm: AlgorithmId) -> RunConfig {
    let mut c = RunConfig::default();
    c.env.id = cash_proto::config::EnvId::PendulumV1;
    c.actor.count = 2;
    c.actor.envs = 2;
    c.learner.algorithm = algorithm;
    c.learner.batch_size = 16;
    c.sac.hidden = vec![16];
    c.tdmpc.latent_dim = 8;
    c.tdmpc.enc_dim = 16;
    c.tdmpc.mlp_dim = 16;
    c.tdmpc.bins = 11;
    c.tdmpc.horizon = 3;
    c.validate().unwrap();
    c
}

/// `n` records of `envs` interleaved Pendulum streams starting at agent step `t0`; every
/// fifth episode step ends an episode (terminated) so that sequences have boundaries.
fn records(layout: TransitionLayout, t0: u64, n: u64, envs: u64, nan_at: Option<u64>) -> Vec<f32> {
    let mut out = Vec::new();
    for k in t0..t0 + n {
        let (t, env) = (k / envs, k % envs);
        let obs = [t as f32, env as f32, 0.5];
        let next = [(t + 1) as f32, env as f32, 0.5];
        let reward = if nan_at == Some(k) {
            f32::NAN
        } else {
            -(t as f32)
        };
        layout.push(
            &mut out,
            &obs,
            &[0.25],
            reward,
            &next,
            RecordTags {
                terminated: (t + 1) % 5 == 0,
                truncated: false,
                env: env as usize,
                cached: false,
            },
        );
    }
    out
}

fn head(actor: u32, actor_env_steps: u64) -> SampleHead {
    SampleHead {
        actor,
        skipped: 0,
        actor_env_steps,
    }
}

fn one_update(learner: &mut Learner<'_>) -> [f32; TRAIN_VALUES] {
    let mut rng = update_rng(learner.config.run.seed, 0);
    learner
        .algorithm
        .update(learner.config.learner.batch_size, &mut rng)
        .unwrap()
        .expect("a batch")
}

fn same_replay_after_restore(algorithm: AlgorithmId) {
    let tmp = tempfile::tempdir().unwrap();
    let config = config(algorithm);
    let mut live = Learner::new(&config).unwrap();
    live.restore_replay(tmp.path()).unwrap();
    let layout = live.layout;
    let now = Some(Instant::now());
    for actor in 0..2u32 {
        let mut at = 0;
        for batch in 0..12 {
            let nan = (actor == 1 && batch == 3).then_some(at + 2);
            let r = records(layout, at, 8, 2, nan);
            at += 8;
            live.accept(head(actor, at), &r, now).unwrap();
            // Every other sample is resent: dropped, not taken twice.
            if batch % 2 == 0 {
                live.accept(head(actor, at), &r, now).unwrap();
            }
        }
        // A sample past a gap waits (and is not logged), a position report at the count is a
        // no-op.
        live.accept(
            head(actor, at + 16),
            &records(layout, at + 8, 8, 2, None),
            now,
        )
        .unwrap();
        live.accept(head(actor, at), &[], now).unwrap();
    }
    assert_eq!(live.counters.actor_env_steps, [96, 96]);
    assert_eq!((live.resends_dropped, live.refused, live.lost), (12, 1, 0));
    let held = live.algorithm.replay_len();
    assert_eq!(held, 2 * 96 - 1, "every record once, the NaN one refused");
    let checkpoints = tmp.path().join("checkpoints");
    std::fs::create_dir_all(&checkpoints).unwrap();
    live.checkpoint(&checkpoints).unwrap();

    let mut restored = Learner::new(&config).unwrap();
    restored.restore_replay(tmp.path()).unwrap();
    assert_eq!(
        restored.counters.actor_env_steps,
        live.counters.actor_env_steps
    );
    assert_eq!(restored.algorithm.replay_len(), held);
    assert_eq!(restored.refused, live.refused);
    // Same networks (same seed), same replay, same generator: the same update, bit for bit.
    let (a, b) = (one_update(&mut live), one_update(&mut restored));
    assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits));
}

#[test]
fn a_sac_replay_is_restored_record_for_record() {
    same_replay_after_restore(AlgorithmId::Sac);
}

#[test]
fn a_tdmpc_replay_and_its_streams_are_restored_record_for_record() {
    same_replay_after_restore(AlgorithmId::Tdmpc);
}

#[test]
fn a_checkpoint_names_a_durable_log_position() {
    let tmp = tempfile::tempdir().unwrap();
    let config = config(AlgorithmId::Sac);
    let mut live = Learner::new(&config).unwrap();
    live.restore_replay(tmp.path()).unwrap();
    let r = records(live.layout, 0, 8, 2, None);
    live.accept(head(0, 8), &r, Some(Instant::now())).unwrap();
    let dir = tmp.path().join("checkpoints");
    std::fs::create_dir_all(&dir).unwrap();
    live.checkpoint(&dir).unwrap();
    assert_eq!(live.counters.replay_log.entries, 1);
    // Taken after the checkpoint, before a kill: counted on the restore, not lost.
    live.accept(
        head(0, 16),
        &records(live.layout, 8, 8, 2, None),
        Some(Instant::now()),
    )
    .unwrap();
    let mut restored = Learner::new(&config).unwrap();
    restored.resume(&dir).unwrap().expect("a checkpoint");
    restored.restore_replay(tmp.path()).unwrap();
    assert_eq!(restored.counters.actor_env_steps, [16, 0]);
    assert_eq!((restored.algorithm.replay_len(), restored.lost), (16, 0));
}

/// `records` with every action set to `action`.
fn with_action(layout: TransitionLayout, mut records: Vec<f32>, action: f32) -> Vec<f32> {
    for record in records.chunks_exact_mut(layout.stride()) {
        record[layout.action()] = action;
    }
    records
}

#[test]
fn a_log_of_the_first_format_is_restored_with_its_actions_in_units() {
    let config = config(AlgorithmId::Sac);
    let layout = Learner::new(&config).unwrap().layout;
    // Pendulum's torque bounds are [-2, 2]: 1.0 there is 0.5 in [-1, 1].
    let (units, bounds) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (mut log, _) = ReplayLog::open(units.path(), layout, |_| {}).unwrap();
    let r = with_action(layout, records(layout, 0, 16, 2, None), 0.5);
    log.append(head(0, 16), &r).unwrap();
    log.sync().unwrap();
    // What an actor of the first format and its learner left.
    let r = with_action(layout, records(layout, 0, 16, 2, None), 1.0);
    let bytes = crate::replay_log::earlier_segment(
        layout,
        crate::replay_log::Format::EnvBounds,
        &[(head(0, 16), &r)],
    );
    std::fs::write(bounds.path().join("segment-000000.log"), bytes).unwrap();

    let mut from_units = Learner::new(&config).unwrap();
    from_units.restore_replay(units.path()).unwrap();
    let mut from_bounds = Learner::new(&config).unwrap();
    from_bounds.restore_replay(bounds.path()).unwrap();
    assert_eq!(from_bounds.algorithm.replay_len(), 16);
    // The same replay: the same update, bit for bit.
    let (a, b) = (one_update(&mut from_units), one_update(&mut from_bounds));
    assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits));
}

/// The published parameters, recovered from a checkpoint's tensors, equal what the learner
/// publishes: what `cash-video` loads checkpoints by (by name; LOOP's folded Q₁ rebuilt).
fn published_from_checkpoint(config: &RunConfig) {
    let learner = Learner::new(config).unwrap();
    let tensors = learner.algorithm.state_tensors().unwrap();
    let mut seen = std::collections::HashSet::new();
    let twice: Vec<&String> = tensors
        .iter()
        .map(|(n, _)| n)
        .filter(|n| !seen.insert(*n))
        .collect();
    assert!(twice.is_empty(), "names held twice: {twice:?}");
    let checkpoint = cash_model::checkpoint::Checkpoint {
        tensors: tensors.into_iter().collect(),
        counters: serde_json::Value::Null,
    };
    let mut published = Vec::new();
    learner.algorithm.export(&mut published).unwrap();
    let recovered = match config.learner.algorithm {
        AlgorithmId::Loop => {
            let (o, a) = (learner.layout.obs_dim, learner.layout.act_dim);
            let nets = cash_model::loop_sac::LoopNetworks::from_config(
                o,
                a,
                &config.sac,
                &config.loop_sac,
                &cash_model::Device::Cpu,
            )
            .unwrap();
            let shape = cash_model::sac::SacShape::from_config(o, a, &config.sac);
            cash_model::loop_sac::published_from_checkpoint(&checkpoint, &nets, &shape, &config.sac)
                .unwrap()
        }
        _ => checkpoint.flat(&learner.algorithm.layout()).unwrap(),
    };
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert!(
        bits(&recovered) == bits(&published),
        "{:?} ({:?}): the checkpoint does not give the published parameters",
        config.learner.algorithm,
        config.sac.critic
    );
}

#[test]
fn every_algorithms_published_parameters_are_in_its_checkpoint() {
    for algorithm in [AlgorithmId::Sac, AlgorithmId::Tdmpc, AlgorithmId::Loop] {
        published_from_checkpoint(&config(algorithm));
    }
    let mut crossq_loop = config(AlgorithmId::Loop);
    crossq_loop.sac.critic = cash_proto::config::SacCritic::BatchRenorm;
    published_from_checkpoint(&crossq_loop);
}
