//! Reliability of a whole run, with real processes: the supervisor binary starts a real learner
//! and real actors that talk over iceoryx2; the tests kill them with SIGKILL, stop the run with
//! SIGTERM, run two runs side by side, and check what is left in /dev/shm and the iceoryx2 root.

use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::{Duration, Instant};

use cash_proto::process::LEARNING_FINISHED;
use cash_proto::RunScope;

#[path = "common/procs.rs"]
mod procs;
#[path = "common/tensorboard.rs"]
mod tensorboard;
use procs::{
    all_pids, gone, kill, learner_summary, log_fields, log_of, pid_of, process_binary,
    supervisor_command, wait_for, wait_until_gone,
};
use tensorboard::assert_tensorboard_matches_metrics;

/// A small, fast run: 64-wide networks, short seed phase, frequent checkpoints.
fn small_config(dir: &Path, total_env_steps: u64) -> PathBuf {
    let text = format!(
        r#"
[run]
name = "test"
seed = 3
total_env_steps = {total_env_steps}
runs_dir = "{runs}"
[actor]
count = 1
envs = 2
seed_steps = 400
publish_batch = 32
eval_every = 0
[learner]
batch_size = 64
publish_every = 20
checkpoint_every = 200
keep_checkpoints = 2
metrics_every = 50
[sac]
hidden = [32, 32]
[supervisor]
restart_backoff_ms = 100
stop_timeout_ms = 5000
plot_every_s = 1
"#,
        runs = dir.join("runs").display()
    );
    let path = dir.join("small.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn unique_id(tag: &str) -> String {
    format!("t{tag}{}", std::process::id())
}

fn supervisor(config: &Path, run_id: &str) -> Child {
    supervisor_with(config, run_id, &[])
}

/// [`supervisor`] leading a process group of its own, as a shell's foreground job does.
fn supervisor_in_own_group(config: &Path, run_id: &str) -> Child {
    use std::os::unix::process::CommandExt;
    supervisor_command(config, run_id)
        .process_group(0)
        .spawn()
        .unwrap()
}

/// [`supervisor`] with more arguments of `cash-supervisor run`.
fn supervisor_with(config: &Path, run_id: &str, extra: &[&str]) -> Child {
    supervisor_command(config, run_id)
        .args(extra)
        .spawn()
        .unwrap()
}

fn run_dir(config_dir: &Path, run_id: &str) -> PathBuf {
    config_dir.join("runs").join(run_id)
}

/// Updates the learner reported so far (from metrics.csv train rows).
fn reported_updates(dir: &Path) -> u64 {
    let Ok(text) = std::fs::read_to_string(dir.join("metrics.csv")) else {
        return 0;
    };
    text.lines()
        .filter(|l| l.split(',').nth(1) == Some("train"))
        .filter_map(|l| l.split(',').nth(4)?.parse().ok())
        .max()
        .unwrap_or(0)
}

fn finish(child: Child) -> (bool, String) {
    let out = child.wait_with_output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

fn assert_nothing_left(run_id: &str) {
    let left = RunScope::new(run_id).unwrap().leftovers();
    assert!(
        left.is_empty(),
        "run {run_id} left iceoryx2 files: {left:?}"
    );
}

/// SIGKILLs `process` (the `what` of the messages) of the run in `dir` and waits until the
/// supervisor has started another.
fn kill_and_await_restart(dir: &Path, process: &str, what: &str) {
    let first = pid_of(dir, process).unwrap_or_else(|| panic!("{what} pid listed"));
    kill(first, libc::SIGKILL);
    wait_for(30, &format!("a restarted {what}"), || {
        pid_of(dir, process).is_some_and(|p| p != first)
    });
}

#[test]
fn killed_actor_is_restarted_and_learning_goes_on() {
    let tmp = tempfile::tempdir().unwrap();
    let config = small_config(tmp.path(), 12_000);
    let id = unique_id("actor");
    let dir = run_dir(tmp.path(), &id);
    let child = supervisor(&config, &id);
    wait_for(60, "learner updates", || reported_updates(&dir) >= 100);
    kill_and_await_restart(&dir, "actor-0", "actor");
    let at_restart = reported_updates(&dir);
    let (ok, out) = finish(child);
    assert!(ok, "supervisor failed: {out}");
    assert!(
        reported_updates(&dir) > at_restart,
        "learner kept learning after the actor restart"
    );
    assert!(log_of(&dir, "supervisor").contains("restarting"));
    assert!(
        log_of(&dir, "actor-0").contains("resuming after a restart"),
        "the new actor resumed its step count"
    );
    assert!(out.contains("1 restarts"), "{out}");
    assert_nothing_left(&id);
}

#[test]
fn killed_learner_resumes_from_its_latest_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let config = small_config(tmp.path(), 12_000);
    let id = unique_id("learner");
    let dir = run_dir(tmp.path(), &id);
    let child = supervisor(&config, &id);
    wait_for(90, "two checkpoints", || cash_model_checkpoints(&dir) >= 2);
    kill_and_await_restart(&dir, "learner", "learner");
    wait_for(30, "the resume message", || {
        log_of(&dir, "learner").contains("resumed from checkpoint")
    });
    let (ok, out) = finish(child);
    assert!(ok, "supervisor failed: {out}");
    let log = log_of(&dir, "learner");
    let resumed = log
        .lines()
        .find(|l| l.contains("resumed from checkpoint"))
        .unwrap();
    let v: serde_json::Value = serde_json::from_str(resumed).unwrap();
    assert!(v["fields"]["updates"].as_u64().unwrap() >= 200, "{resumed}");
    assert!(!dir.join("checkpoints").read_dir().unwrap().any(|e| e
        .unwrap()
        .path()
        .extension()
        .is_some_and(|x| x == "tmp")));
    assert_nothing_left(&id);
}

fn cash_model_checkpoints(dir: &Path) -> usize {
    std::fs::read_dir(dir.join("checkpoints"))
        .map(|d| {
            d.flatten()
                .filter(|e| e.path().extension().is_some_and(|x| x == "safetensors"))
                .count()
        })
        .unwrap_or(0)
}

#[test]
fn corrupt_newest_checkpoint_is_reported_and_the_previous_one_used() {
    let tmp = tempfile::tempdir().unwrap();
    let config = small_config(tmp.path(), 1500);
    let id = unique_id("corrupt");
    let dir = run_dir(tmp.path(), &id);
    let (ok, out) = finish(supervisor(&config, &id));
    assert!(ok, "{out}");
    let mut ckpts: Vec<PathBuf> = std::fs::read_dir(dir.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    ckpts.sort();
    assert!(ckpts.len() >= 2, "{ckpts:?}");
    let newest = ckpts.last().unwrap().clone();
    let bytes = std::fs::read(&newest).unwrap();
    std::fs::write(&newest, &bytes[..bytes.len() - 100]).unwrap();
    // Same run id again, past its finish marker: the learner resumes, skipping the damaged file.
    std::fs::remove_file(dir.join("finished.json")).unwrap();
    let (ok, out) = finish(supervisor(&config, &id));
    assert!(ok, "{out}");
    let log = log_of(&dir, "learner");
    assert!(
        log.contains("checkpoint skipped")
            && log.contains(&*newest.file_name().unwrap().to_string_lossy()),
        "{log}"
    );
    assert!(log.contains("resumed from checkpoint"));
}

#[test]
fn sigterm_stops_the_run_cleanly_and_two_runs_do_not_interfere() {
    let tmp_a = tempfile::tempdir().unwrap();
    let tmp_b = tempfile::tempdir().unwrap();
    let (id_a, id_b) = (unique_id("a"), unique_id("b"));
    let a = supervisor(&small_config(tmp_a.path(), 200_000), &id_a);
    // b also checks `--seed`: it overrides the config's seed (3) in the run's resolved config.
    let b = supervisor_with(&small_config(tmp_b.path(), 2000), &id_b, &["--seed", "11"]);
    let (dir_a, dir_b) = (run_dir(tmp_a.path(), &id_a), run_dir(tmp_b.path(), &id_b));
    let (ok_b, out_b) = finish(b);
    assert!(ok_b, "{out_b}");
    assert!(out_b.contains("finished: 2000 env steps"), "{out_b}");
    assert_nothing_left(&id_b);
    // Run a went on undisturbed while b started, ran and cleaned up.
    wait_for(60, "run a learning", || reported_updates(&dir_a) >= 200);
    assert!(pid_of(&dir_a, "learner").is_some());
    kill(a.id(), libc::SIGTERM);
    let started = Instant::now();
    let (ok_a, out_a) = finish(a);
    assert!(ok_a, "{out_a}");
    assert!(out_a.contains("stopped"), "{out_a}");
    assert!(started.elapsed() < Duration::from_secs(15));
    assert!(log_of(&dir_a, "learner").contains("checkpoint written"));
    assert_nothing_left(&id_a);
    assert!(std::fs::metadata(dir_b.join("curves.png")).unwrap().len() > 0);
    let seeds = |dir: &Path| {
        let text = std::fs::read_to_string(dir.join("config.toml")).unwrap();
        text.lines()
            .filter(|l| l.starts_with("seed ="))
            .map(str::to_owned)
            .collect::<Vec<_>>()
    };
    assert_eq!(seeds(&dir_a), ["seed = 3"]);
    assert_eq!(seeds(&dir_b), ["seed = 11"]);
}

#[test]
fn bad_config_gets_a_clear_error_naming_file_line_and_field() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("bad.toml");
    std::fs::write(&path, "[run]\nname = \"x\"\n[learner]\nbatch_size = -3\n").unwrap();
    let (ok, out) = finish(supervisor(&path, &unique_id("bad")));
    assert!(!ok);
    assert!(
        out.contains("bad.toml:4:") && out.contains("batch_size"),
        "{out}"
    );
    assert!(!out.contains("panicked"), "{out}");
    std::fs::write(&path, "[run]\nname = \"x\"\n[actor]\ncount = 0\n").unwrap();
    let (ok, out) = finish(supervisor(&path, &unique_id("bad2")));
    assert!(
        !ok && out.contains("actor.count") && !out.contains("panicked"),
        "{out}"
    );
}

/// Updates the small config's ratio asks for at `env_steps`: one per transition after the seed
/// phase of 400 (action repeat 1).
fn due_updates(env_steps: u64) -> u64 {
    env_steps - 400
}

#[test]
fn a_stopped_and_resumed_run_reaches_the_uninterrupted_counts_with_its_replay_restored() {
    let tmp = tempfile::tempdir().unwrap();
    const TOTAL: u64 = 20_000;
    let config = small_config(tmp.path(), TOTAL);
    let whole = unique_id("whole");
    let (ok, out) = finish(supervisor(&config, &whole));
    assert!(ok, "{out}");
    let uninterrupted = learner_summary(&run_dir(tmp.path(), &whole));

    let id = unique_id("resumed");
    let dir = run_dir(tmp.path(), &id);
    let child = supervisor(&config, &id);
    wait_for(60, "learner updates", || reported_updates(&dir) >= 1000);
    kill(child.id(), libc::SIGTERM);
    let (ok, out) = finish(child);
    assert!(ok && out.contains("stopped"), "{out}");
    let stopped = learner_summary(&dir);
    assert_nothing_left(&id);
    let (ok, out) = finish(supervisor(&config, &id));
    assert!(
        ok && out.contains(&format!("finished: {TOTAL} env steps")),
        "{out}"
    );
    let resumed = learner_summary(&dir);

    let restored = log_fields(&dir, "learner", "replay restored from its log")
        .into_iter()
        .next()
        .expect("the replay was restored");
    assert_eq!(
        restored["transitions"], stopped["replay"],
        "{restored} / {stopped}"
    );
    assert_eq!(restored["env_steps"], stopped["env_steps"]);
    for s in [&uninterrupted, &resumed] {
        assert_eq!(s["env_steps"], TOTAL, "{s}");
        assert_eq!(s["replay"], TOTAL, "every transition once: {s}");
        assert_eq!(
            (s["lost"].as_u64(), s["taken_twice"].as_u64()),
            (Some(0), Some(0)),
            "{s}"
        );
    }
    // Both made exactly the updates the ratio asks for: the learner ends the run, not SIGTERM.
    assert_eq!(uninterrupted["updates"], due_updates(TOTAL));
    assert_eq!(resumed["updates"], due_updates(TOTAL));
    // TensorBoard reads both starts' event files as the one metrics.csv.
    let event_files = std::fs::read_dir(dir.join("tb")).unwrap().count();
    assert_eq!(event_files, 2, "one event file per start");
    assert_tensorboard_matches_metrics(&dir);
    // metrics.csv's clock counts the run's seconds on across the restart, never back.
    let metrics = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let walls: Vec<f64> = metrics
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert!(walls.windows(2).all(|w| w[0] <= w[1]), "{metrics}");
}

/// The env steps of metrics.csv's rows of `kind` (`episode`, `eval`), in the file's order.
fn row_steps(dir: &Path, kind: &str) -> Vec<u64> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap_or_default();
    text.lines()
        .filter(|l| l.split(',').nth(1) == Some(kind))
        .filter_map(|l| l.split(',').nth(3)?.parse().ok())
        .collect()
}

/// The fields of actor 0's `n`-th "resuming after a restart" line.
fn actor_resumed(dir: &Path, n: usize) -> serde_json::Value {
    log_fields(dir, "actor-0", "resuming after a restart")
        .into_iter()
        .nth(n)
        .unwrap_or_else(|| panic!("actor 0 resumed fewer than {} times", n + 1))
}

#[test]
fn a_restarted_or_resumed_actor_makes_no_evaluation_twice() {
    let tmp = tempfile::tempdir().unwrap();
    const TOTAL: u64 = 6_000;
    let config = small_config(tmp.path(), TOTAL);
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(&config, text.replace("eval_every = 0", "eval_every = 1000")).unwrap();
    let id = unique_id("evals");
    let dir = run_dir(tmp.path(), &id);
    // Actor 0 killed after its first evaluation: the supervisor restarts it in the run.
    let child = supervisor(&config, &id);
    wait_for(90, "a first evaluation", || {
        !row_steps(&dir, "eval").is_empty()
    });
    kill_and_await_restart(&dir, "actor-0", "actor");
    wait_for(30, "the restart's resume line", || {
        log_of(&dir, "actor-0").contains("resuming after a restart")
    });
    // Pendulum is fast: actor 0 may have made another evaluation before the kill landed, so the
    // one it was told of is any evaluation in metrics.csv, and the next is the multiple after it.
    let restarted = actor_resumed(&dir, 0);
    let told = restarted["evaluated_through"].as_u64().unwrap();
    assert!(row_steps(&dir, "eval").contains(&told), "{restarted}");
    assert_eq!(restarted["next_evaluation"], told + 1000, "{restarted}");
    // The run stopped after its second, then resumed by another supervisor.
    wait_for(90, "a second evaluation", || {
        row_steps(&dir, "eval").len() >= 2
    });
    kill(child.id(), libc::SIGTERM);
    let (ok, out) = finish(child);
    assert!(ok && out.contains("stopped"), "{out}");
    let last = *row_steps(&dir, "eval").last().unwrap();
    let (ok, out) = finish(supervisor(&config, &id));
    assert!(
        ok && out.contains(&format!("finished: {TOTAL} env steps")),
        "{out}"
    );
    let resumed = actor_resumed(&dir, 1);
    assert_eq!(resumed["evaluated_through"], last, "{resumed}");
    assert_eq!(resumed["next_evaluation"], last + 1000, "{resumed}");
    // Every multiple of eval_every short of the end evaluated, each once.
    let steps = row_steps(&dir, "eval");
    assert_eq!(&steps[..5], &[1000, 2000, 3000, 4000, 5000], "{steps:?}");
    assert!(steps.len() <= 6, "{steps:?}");
}

#[test]
fn a_resumed_run_s_actor_waits_for_its_learner_rather_than_starting_over() {
    let tmp = tempfile::tempdir().unwrap();
    // Long enough that no start finishes it: each is stopped by SIGTERM.
    let config = small_config(tmp.path(), 200_000);
    let id = unique_id("await");
    let dir = run_dir(tmp.path(), &id);
    let child = supervisor(&config, &id);
    wait_for(60, "learner updates", || reported_updates(&dir) >= 600);
    kill(child.id(), libc::SIGTERM);
    let (ok, out) = finish(child);
    assert!(ok && out.contains("stopped"), "{out}");
    let stopped = learner_summary(&dir);
    let before = row_steps(&dir, "episode");
    assert!(!before.is_empty());

    // A learner that cannot start (its log file is a directory) for several seconds, longer
    // than a fresh actor waits before its seed phase: 1 + 2 + 4 s of backoff, then given up.
    let log = dir.join("logs").join("learner.jsonl");
    let kept = dir.join("logs").join("learner.jsonl.kept");
    std::fs::rename(&log, &kept).unwrap();
    std::fs::create_dir(&log).unwrap();
    let text = std::fs::read_to_string(&config).unwrap().replace(
        "[supervisor]\nrestart_backoff_ms = 100",
        "[supervisor]\nrestart_backoff_ms = 1000\nmax_restarts = 2",
    );
    std::fs::write(&config, text).unwrap();
    let (ok, out) = finish(supervisor(&config, &id));
    assert!(!ok && out.contains("learner"), "{out}");
    assert_eq!(
        row_steps(&dir, "episode"),
        before,
        "no episode while the learner was down"
    );
    assert!(
        log_of(&dir, "actor-0").contains("waiting for the learner's parameters"),
        "the actor said it waits"
    );

    // The learner back, the run goes on from where it stopped, every transition taken once.
    std::fs::remove_dir(&log).unwrap();
    std::fs::rename(&kept, &log).unwrap();
    let child = supervisor(&config, &id);
    let at_stop = stopped["updates"].as_u64().unwrap();
    wait_for(60, "updates past the stop", || {
        reported_updates(&dir) >= at_stop + 600
    });
    kill(child.id(), libc::SIGTERM);
    let (ok, out) = finish(child);
    assert!(ok && out.contains("stopped"), "{out}");
    let resumed = learner_summary(&dir);
    assert!(
        resumed["env_steps"].as_u64() > stopped["env_steps"].as_u64(),
        "{resumed} after {stopped}"
    );
    assert_eq!(resumed["replay"], resumed["env_steps"], "{resumed}");
    assert_eq!(
        (resumed["lost"].as_u64(), resumed["taken_twice"].as_u64()),
        (Some(0), Some(0)),
        "{resumed}"
    );
    let steps = row_steps(&dir, "episode");
    assert!(
        steps.windows(2).all(|w| w[0] <= w[1]),
        "episodes never start over from env step 0: {steps:?}"
    );
    assert_nothing_left(&id);
}

/// `child`'s exit status and output; SIGTERM and a failed test if it runs past `secs` seconds.
fn finish_within(secs: u64, mut child: Child, what: &str) -> (bool, String) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while child.try_wait().unwrap().is_none() {
        if Instant::now() >= deadline {
            kill(child.id(), libc::SIGTERM);
            let (_, out) = finish(child);
            panic!("{what} did not end within {secs} s: {out}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    finish(child)
}

/// Actor `index` of the run in `dir` started by hand, with the arguments the supervisor gives a
/// resumed run's actor (`--await-learner`), its output piped, ready to spawn.
fn resumed_actor_command(dir: &Path, run_id: &str, index: usize) -> std::process::Command {
    let mut command = std::process::Command::new(process_binary("cash-actor"));
    command
        .arg("--config")
        .arg(dir.join("config.toml"))
        .args(["--run-id", run_id, "--run-dir"])
        .arg(dir)
        .arg("--log")
        .arg(dir.join("logs").join(format!("actor-{index}.jsonl")))
        .args(["--index", &index.to_string(), "--await-learner"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    command
}

#[test]
fn a_resumed_run_whose_learning_is_over_ends_without_its_actor_waiting_forever() {
    let tmp = tempfile::tempdir().unwrap();
    let config = small_config(tmp.path(), 1000);
    let id = unique_id("over");
    let dir = run_dir(tmp.path(), &id);
    let (ok, out) = finish(supervisor(&config, &id));
    assert!(ok && out.contains("finished: 1000 env steps"), "{out}");
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join(LEARNING_FINISHED)).unwrap()).unwrap();
    assert_eq!(record["env_steps"], 1000, "{record}");

    // An actor started again with no learner left to publish (whether a resumed run's learner
    // finishes before its actor subscribes is a race; here there is none at all) ends at once.
    let actor = resumed_actor_command(&dir, &id, 0).spawn().unwrap();
    let (ok, out) = finish_within(30, actor, "an actor of a run whose learning is over");
    assert!(ok, "{out}");
    assert!(
        log_of(&dir, "actor-0").contains("the run's learning finished before this actor heard"),
        "the actor said why it ended"
    );

    // As if the supervisor had died after its learner finished, before its actor did: the run
    // started again ends, however that race goes.
    std::fs::remove_file(dir.join("finished.json")).unwrap();
    let (ok, out) = finish_within(60, supervisor(&config, &id), "the resumed run");
    assert!(ok && out.contains("finished"), "{out}");
    let resumed = learner_summary(&dir);
    assert_eq!(
        (resumed["replay"].as_u64(), resumed["taken_twice"].as_u64()),
        (Some(1000), Some(0)),
        "{resumed}"
    );
    assert_nothing_left(&id);
}

#[test]
fn a_learner_killed_again_and_again_makes_every_update_its_ratio_asks_for() {
    let tmp = tempfile::tempdir().unwrap();
    const TOTAL: u64 = 24_000;
    let config = small_config(tmp.path(), TOTAL);
    let id = unique_id("chaos");
    let dir = run_dir(tmp.path(), &id);
    let child = supervisor(&config, &id);
    for round in 1..=4u64 {
        wait_for(60, "learner progress", || {
            reported_updates(&dir) >= 1000 * round
        });
        kill_and_await_restart(&dir, "learner", "learner");
    }
    let (ok, out) = finish(child);
    assert!(ok && out.contains("4 restarts"), "{out}");
    assert!(
        out.contains("learner at") && out.contains("SIGKILL"),
        "causes named: {out}"
    );
    let restarts = std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .filter(|l| l.split(',').nth(1) == Some("restart"))
        .count();
    assert_eq!(restarts, 4, "metrics.csv has a row for every restart");
    let s = learner_summary(&dir);
    assert_eq!(s["env_steps"], TOTAL, "{s}");
    assert_eq!(s["replay"], TOTAL, "no transition lost or taken twice: {s}");
    assert_eq!(
        (s["lost"].as_u64(), s["taken_twice"].as_u64()),
        (Some(0), Some(0)),
        "{s}"
    );
    assert_eq!(s["updates"], due_updates(TOTAL), "{s}");
    assert_nothing_left(&id);
}

#[test]
fn a_finished_run_says_so_and_another_config_is_refused_by_its_field() {
    let tmp = tempfile::tempdir().unwrap();
    let config = small_config(tmp.path(), 1000);
    let id = unique_id("again");
    let (ok, out) = finish(supervisor(&config, &id));
    assert!(ok, "{out}");
    let (ok, out) = finish(supervisor(&config, &id));
    assert!(
        ok && out.contains("had already finished; nothing to do"),
        "{out}"
    );
    assert!(out.contains("1000 env steps"), "{out}");
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(&config, text.replace("batch_size = 64", "batch_size = 32")).unwrap();
    let (ok, out) = finish(supervisor(&config, &id));
    assert!(!ok, "{out}");
    assert!(
        out.contains("`learner.batch_size` is 64") && out.contains("32"),
        "{out}"
    );
    assert!(!out.contains("panicked"), "{out}");
}

#[test]
fn the_children_die_with_a_killed_supervisor_and_the_run_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    const TOTAL: u64 = 16_000;
    let config = small_config(tmp.path(), TOTAL);
    let id = unique_id("orphan");
    let dir = run_dir(tmp.path(), &id);
    let child = supervisor(&config, &id);
    wait_for(60, "learner updates", || reported_updates(&dir) >= 300);
    let children = all_pids(&dir);
    assert_eq!(children.len(), 2, "learner and actor");
    kill(child.id(), libc::SIGKILL);
    let _ = finish(child);
    wait_until_gone(20, &children);
    assert!(
        log_of(&dir, "learner").contains("checkpoint written"),
        "a clean stop"
    );
    let (ok, out) = finish(supervisor(&config, &id));
    assert!(
        ok && out.contains(&format!("finished: {TOTAL} env steps")),
        "{out}"
    );
    let s = learner_summary(&dir);
    assert_eq!(
        (s["replay"].as_u64(), s["lost"].as_u64()),
        (Some(TOTAL), Some(0)),
        "{s}"
    );
    assert_nothing_left(&id);
}

#[test]
fn a_hang_up_of_the_process_group_is_a_clean_stop() {
    let tmp = tempfile::tempdir().unwrap();
    let config = small_config(tmp.path(), 200_000);
    let id = unique_id("hup");
    let dir = run_dir(tmp.path(), &id);
    let child = supervisor_in_own_group(&config, &id);
    wait_for(60, "learner updates", || reported_updates(&dir) >= 200);
    let pids = all_pids(&dir);
    // The whole group, as when the terminal of a foreground run closes.
    kill_group(child.id(), libc::SIGHUP);
    let (ok, out) = finish(child);
    assert!(ok && out.contains("stopped"), "{out}");
    assert!(pids.iter().all(|&p| gone(p)));
    assert!(
        log_of(&dir, "learner").contains("checkpoint written"),
        "final checkpoint"
    );
    assert_nothing_left(&id);
}

#[test]
fn restarts_are_bounded_within_a_window_not_over_the_whole_run() {
    let tmp = tempfile::tempdir().unwrap();
    let config = small_config(tmp.path(), 200_000);
    let text = std::fs::read_to_string(&config).unwrap();
    let text = text.replace(
        "[supervisor]",
        "[supervisor]\nmax_restarts = 1\nrestart_window_s = 3",
    );
    std::fs::write(&config, text).unwrap();
    let id = unique_id("window");
    let dir = run_dir(tmp.path(), &id);
    let child = supervisor(&config, &id);
    wait_for(60, "learner updates", || reported_updates(&dir) >= 100);
    kill_and_await_restart(&dir, "actor-0", "actor");
    // Past the window the first restart is forgotten: a second one is allowed.
    std::thread::sleep(Duration::from_secs(4));
    kill_and_await_restart(&dir, "actor-0", "actor");
    // A third within the window is one too many.
    let actor = pid_of(&dir, "actor-0").unwrap();
    kill(actor, libc::SIGKILL);
    let (ok, out) = finish(child);
    assert!(!ok, "{out}");
    assert!(out.contains("supervisor.restart_window_s = 3"), "{out}");
    assert_nothing_left(&id);
}

fn kill_group(pgid: u32, sig: i32) {
    // SAFETY: kill(2) has no memory effects.
    unsafe {
        libc::kill(-(pgid as i32), sig);
    }
}
