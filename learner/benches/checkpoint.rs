//! `deploy/cash bench checkpoint`: the learner's time to checkpoint with 1M Walker2d-v5
//! transitions (obs 17, act 6) in the replay, ours (the replay log: fsync what was appended since
//! the last checkpoint, 5 000 transitions at the walker configs' cadence, plus the networks)
//! against a snapshot of the whole replay at every checkpoint (the replay's columns written out
//! and fsynced, plus the same networks: the O(replay) shape of a table checkpoint), on the same
//! disk in one run. Also prints the log's disk use, the append cost and the restore (read-back)
//! time at 1M.

use std::io::Write;
use std::time::Instant;

use cash_learner::replay_log::{ReplayLog, SampleHead};
use cash_learner::tdmpc::Tdmpc;
use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::Device;
use cash_proto::config::TdmpcConfig;
use cash_proto::TransitionLayout;

const TRANSITIONS: usize = 1_000_000;
const PER_SAMPLE: usize = 16;
const SINCE_LAST: usize = 5_000;
const LAYOUT: TransitionLayout = TransitionLayout {
    obs_dim: 17,
    act_dim: 6,
};

fn disk_use(dir: &std::path::Path) -> u64 {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.metadata().unwrap().len())
        .sum()
}

fn main() {
    // On the project's disk, not a tmpfs: an fsync must reach the device.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/bench-checkpoint");
    let _ = std::fs::remove_dir_all(&root);
    let (log_dir, snapshot) = (root.join("replay"), root.join("snapshot.bin"));
    std::fs::create_dir_all(&root).unwrap();
    let record: Vec<f32> = (0..PER_SAMPLE * LAYOUT.stride())
        .map(|i| (i as f32 * 0.37).sin())
        .collect();
    let shape = TdmpcShape {
        obs_dim: LAYOUT.obs_dim,
        act_dim: LAYOUT.act_dim,
        config: TdmpcConfig::default(),
    };
    let model = Tdmpc::new(
        WorldModel::new(&shape, 0, &Device::Cpu).unwrap(),
        &shape.config,
    )
    .unwrap();
    let tensors = model.state_tensors().unwrap();
    let counters = serde_json::json!({});
    let networks = |path: &std::path::Path| {
        cash_model::checkpoint::save(path, &tensors, &counters).unwrap();
    };

    let (mut log, _) = ReplayLog::open(&log_dir, LAYOUT, |_| {}).unwrap();
    let samples = TRANSITIONS / PER_SAMPLE;
    let started = Instant::now();
    for i in 0..samples {
        let head = SampleHead {
            actor: 0,
            skipped: 0,
            actor_env_steps: ((i + 1) * PER_SAMPLE) as u64,
        };
        log.append(head, &record).unwrap();
        if i == samples - SINCE_LAST / PER_SAMPLE {
            // The previous checkpoint: everything before is durable already.
            log.sync().unwrap();
        }
    }
    let append_us = started.elapsed().as_secs_f64() * 1e6 / TRANSITIONS as f64;

    let t = Instant::now();
    log.sync().unwrap();
    networks(&root.join("ours.safetensors"));
    let ours = t.elapsed().as_secs_f64();

    let replay_bytes: Vec<u8> = (0..samples)
        .flat_map(|_| record.iter().flat_map(|x| x.to_le_bytes()))
        .collect();
    let t = Instant::now();
    let mut file = std::fs::File::create(&snapshot).unwrap();
    file.write_all(&replay_bytes).unwrap();
    file.sync_all().unwrap();
    networks(&root.join("ref.safetensors"));
    let reference = t.elapsed().as_secs_f64();

    drop(log);
    let t = Instant::now();
    let mut read = 0usize;
    let (_, recovery) = ReplayLog::open(&log_dir, LAYOUT, |e| read += e.records.len()).unwrap();
    let restore = t.elapsed().as_secs_f64();
    assert_eq!(recovery.records as usize, TRANSITIONS);

    println!(
        "replay log at {TRANSITIONS} Walker2d transitions: {:.0} MB on disk, append {append_us:.2} µs/transition, read back in {restore:.2} s",
        disk_use(&log_dir) as f64 / 1e6
    );
    println!(
        "BENCH checkpoint_1m_walker2d ours={ours:.3} ref={reference:.3} ratio={:.1} unit=s",
        reference / ours
    );
    std::fs::remove_dir_all(&root).unwrap();
}
