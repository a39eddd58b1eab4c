//! The real learner binary, fed by this test over the real transitions service: a sample with the
//! wrong observation size, a record holding NaN and a sample from an unknown actor are refused with
//! clear errors, a resend of a sample already taken is dropped, a gap in an actor's step counter
//! that no resend fills is waited out and reported, and SIGTERM stops the learner cleanly with a
//! checkpoint and the replay log it belongs to.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use cash_proto::services::{self, Sizing, TransitionsOut};
use cash_proto::{RecordTags, RunScope, TransitionLayout};

/// Runs `between` every 50 ms until the learner's log satisfies `done`, failing after `secs`.
fn wait_for_log(
    read_log: &dyn Fn() -> String,
    secs: u64,
    what: &str,
    done: impl Fn(&str) -> bool,
    mut between: impl FnMut(),
) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while !done(&read_log()) {
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}: {}",
            read_log()
        );
        between();
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn wrong_dimensions_and_nan_are_refused_without_a_panic() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("c.toml");
    std::fs::write(&config, "[learner]\nbatch_size = 8\n[sac]\nhidden = [8]\n").unwrap();
    let run_id = format!("tbad{}", std::process::id());
    let log = tmp.path().join("learner.jsonl");
    let mut learner = Command::new(env!("CARGO_BIN_EXE_cash-learner"))
        .arg("--config")
        .arg(&config)
        .args(["--run-id", &run_id, "--run-dir"])
        .arg(tmp.path())
        .arg("--log")
        .arg(&log)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let scope = RunScope::new(&run_id).unwrap();
    let node = services::node(&scope, "test-actor").unwrap();
    let sizing = Sizing { actors: 1 };
    let read_log = || std::fs::read_to_string(&log).unwrap_or_default();

    // A peer that believes observations have 5 values.
    let wrong = TransitionLayout {
        obs_dim: 5,
        act_dim: 1,
    };
    let mut wrong_out = TransitionsOut::open(&node, sizing, wrong, 0, 4).unwrap();
    let mut records = Vec::new();
    wrong.push(
        &mut records,
        &[0.0; 5],
        &[0.0],
        0.0,
        &[0.0; 5],
        RecordTags::default(),
    );
    // The learner subscribes after its start-up; resend until it has seen the sample.
    wait_for_log(
        &read_log,
        20,
        "a refusal",
        |log| log.contains("transitions sample refused"),
        || {
            wrong_out.send(&records, 0, 1).unwrap();
        },
    );
    assert!(read_log().contains("obs_dim"), "{}", read_log());

    // The right layout, one record with a NaN reward among good ones.
    let right = TransitionLayout {
        obs_dim: 3,
        act_dim: 1,
    };
    let mut out = TransitionsOut::open(&node, sizing, right, 0, 4).unwrap();
    // One Pendulum-shaped record with the given reward.
    let push_record = |out: &mut Vec<f32>, reward: f32| {
        right.push(
            out,
            &[1.0, 0.0, 0.5],
            &[0.3],
            reward,
            &[1.0, 0.1, 0.4],
            RecordTags::default(),
        );
    };
    let mut records = Vec::new();
    push_record(&mut records, -1.0);
    push_record(&mut records, f32::NAN);
    out.send(&records, 0, 2).unwrap();
    wait_for_log(
        &read_log,
        10,
        "the NaN refusal",
        |log| log.contains("transition refused"),
        || {},
    );
    assert!(
        read_log().contains("non-finite value NaN"),
        "{}",
        read_log()
    );

    // A jump in the actor's step counter beyond the records sent: the sample waits for the
    // steps before it, and after intake's patience (10 s) the gap is taken as lost, reported.
    let mut one = Vec::new();
    push_record(&mut one, -1.0);
    let sent = Instant::now();
    // An actor index beyond actor.count (1 here) is refused.
    let mut stranger = TransitionsOut::open(&node, sizing, right, 5, 4).unwrap();
    stranger.send(&one, 0, 1).unwrap();
    wait_for_log(
        &read_log,
        30,
        "the gap and the stranger",
        |log| {
            log.contains("gap or overlap in the transitions stream")
                && log.contains("beyond actor.count")
        },
        || out.send(&one, 0, 10).unwrap(),
    );
    assert!(
        sent.elapsed() >= Duration::from_secs(10),
        "the gap was waited out"
    );
    let gap = read_log()
        .lines()
        .find(|l| l.contains("gap or overlap in the transitions stream"))
        .unwrap()
        .to_owned();
    assert!(gap.contains("\"lost\":7"), "{gap}");

    // SAFETY: kill(2) has no memory effects.
    unsafe { libc::kill(learner.id() as i32, libc::SIGTERM) };
    let status = learner.wait().unwrap();
    let mut stderr = String::new();
    std::io::Read::read_to_string(learner.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "learner failed: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(read_log().contains("checkpoint written"));
    // The good record and the one past the gap were logged (the NaN record too, refused again
    // on a restore); the wrong-layout, stranger and resent samples were not.
    let mut samples = Vec::new();
    let layout = cash_proto::TransitionLayout {
        obs_dim: 3,
        act_dim: 1,
    };
    cash_learner::replay_log::ReplayLog::open(&tmp.path().join("replay"), layout, |e| {
        samples.push((e.head.actor_env_steps, e.records.len() / layout.stride()))
    })
    .unwrap();
    assert_eq!(samples, [(2, 2), (10, 1)]);
    // The learner has gone; this test's process is the run's last and removes what is left.
    drop((wrong_out, out, stranger, node));
    services::remove_run_files_if_last(&scope).unwrap();
    let left = scope.leftovers();
    assert!(left.is_empty(), "iceoryx2 files left: {left:?}");
}
