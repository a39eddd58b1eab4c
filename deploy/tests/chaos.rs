//! Chaos, with real processes: a TD-MPC run in mode `cash` (learner, planner, cache-server, two
//! actors deciding through a store that holds a trained policy; tiny networks on Pendulum) whose
//! processes are killed with SIGKILL at random, 50 times, the supervisor once (the run is then
//! resumed by its id). Afterwards the run has finished with exact counts — every env step's
//! transition in the replay once, every update its ratio asks for — no checkpoint or replay
//! segment is damaged, and no process or iceoryx2 file of the run is left.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Child;
use std::time::Duration;

use cash::store::Store;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

mod common;
#[path = "common/procs.rs"]
mod procs;
#[path = "common/smoke.rs"]
mod smoke;
use procs::{
    all_pids, gone, kill, learner_summary, log_of, pid_of, supervisor_command, wait_for,
    wait_until_gone,
};
use smoke::smoke_config;

const TOTAL: u64 = 12_000;
const KILLS: usize = 50;
/// The supervisor is killed at this kill.
const SUPERVISOR_AT: usize = 25;
/// Kills the processes of the run in `table` may receive.
const KINDS: [&str; 5] = ["learner", "planner", "cache-server", "actor-0", "actor-1"];

fn supervisor(config: &Path, run_id: &str) -> Child {
    supervisor_command(config, run_id).spawn().unwrap()
}

/// The env steps the learner has reported (metrics.csv train rows).
fn reported_env_steps(dir: &Path) -> u64 {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap_or_default()
        .lines()
        .filter(|l| l.split(',').nth(1) == Some("train"))
        .filter_map(|l| l.split(',').nth(3)?.parse().ok())
        .max()
        .unwrap_or(0)
}

#[test]
fn fifty_random_kills_lose_no_transition_and_leave_nothing_behind() {
    let tmp = tempfile::tempdir().unwrap();
    // A trained policy for the store: a smoke run in planner mode.
    let seed_run = format!("tchaosseed{}", std::process::id());
    common::run_to_end(&smoke_config(tmp.path(), "planner", 800, ""), &seed_run);
    let store = tmp.path().join("store");
    Store::open(&store)
        .unwrap()
        .0
        .insert_from_run(
            &tmp.path().join("runs").join(&seed_run),
            None,
            "smoke",
            None,
        )
        .unwrap();
    let extra = format!(
        "dir = \"{}\"\n[cash]\ncandidates = 4\nrollout_steps = 3\ntrust_steps = 5\n\
         [supervisor]\nmax_restarts = 100\nrestart_backoff_ms = 50\nrestart_backoff_max_ms = 200\n",
        store.display()
    );
    let config = smoke_config(tmp.path(), "cash", TOTAL, &extra);
    let id = format!("tchaos{}", std::process::id());
    let dir = tmp.path().join("runs").join(&id);

    let mut rng = StdRng::seed_from_u64(21);
    let mut seen = BTreeSet::new();
    let mut child = supervisor(&config, &id);
    wait_for(60, "the first updates", || reported_env_steps(&dir) > 400);
    for kill_no in 1..=KILLS {
        assert!(
            reported_env_steps(&dir) < TOTAL * 9 / 10,
            "the run neared its end after {kill_no} kills: make TOTAL larger"
        );
        seen.extend(all_pids(&dir));
        if kill_no == SUPERVISOR_AT {
            let children = all_pids(&dir);
            kill(child.id(), libc::SIGKILL);
            let _ = child.wait_with_output();
            wait_until_gone(30, &children);
            child = supervisor(&config, &id);
            wait_for(30, "the resumed run's learner", || {
                pid_of(&dir, "learner").is_some_and(|p| !children.contains(&p))
            });
        } else {
            let kind = KINDS[rng.random_range(0..KINDS.len())];
            let victim = pid_of(&dir, kind).unwrap();
            kill(victim, libc::SIGKILL);
            wait_for(30, &format!("a restarted {kind}"), || {
                pid_of(&dir, kind).is_some_and(|p| p != victim)
            });
        }
        // Most kills land while the run is still recovering from the last (a learner restoring
        // its replay, an actor waiting for a fresh count); every tenth waits until it has
        // recovered: the learner reports new env steps.
        if kill_no % 10 == 0 {
            let at = reported_env_steps(&dir);
            wait_for(60, &format!("progress after kill {kill_no}"), || {
                reported_env_steps(&dir) >= at + 40
            });
        }
        // Paced by the run's progress as well as the clock: a run ahead of its share of the
        // kills (kill k of KILLS by k/KILLS of 80 % of TOTAL) gets the next one at once, so a
        // fast machine cannot outrun the kills (CI's did once, at kill 46 with no such check).
        let pause = Duration::from_millis(rng.random_range(200..900));
        let share = kill_no as u64 * TOTAL * 8 / 10 / KILLS as u64;
        if reported_env_steps(&dir) < share {
            std::thread::sleep(pause);
        }
    }
    eprintln!(
        "{KILLS} kills done at {} of {TOTAL} env steps",
        reported_env_steps(&dir)
    );
    seen.extend(all_pids(&dir));
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains(&format!("finished: {TOTAL} env steps")),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // Exact counts.
    let learner = log_of(&dir, "learner");
    let s = learner_summary(&dir);
    assert_eq!(s["env_steps"], TOTAL, "{s}");
    assert_eq!(
        s["replay"], TOTAL,
        "every transition in the replay once: {s}"
    );
    assert_eq!(
        (s["lost"].as_u64(), s["taken_twice"].as_u64()),
        (Some(0), Some(0)),
        "{s}"
    );
    assert_eq!(
        s["updates"],
        TOTAL - 300,
        "one update per transition after 300: {s}"
    );
    // Nothing damaged.
    assert!(
        !learner.contains("replay log damaged"),
        "a damaged replay segment"
    );
    assert!(
        !learner.contains("checkpoint skipped"),
        "a damaged checkpoint"
    );
    let (newest, skipped) =
        cash_model::checkpoint::latest_valid(&dir.join("checkpoints"), "learner");
    assert!(newest.is_some() && skipped.is_empty(), "{skipped:?}");
    // CASH decided through the cache-server throughout.
    for actor in 0..2 {
        let decisions =
            std::fs::read_to_string(dir.join(format!("cash-decisions-{actor}.csv"))).unwrap();
        assert!(decisions.lines().count() > 100, "actor {actor} decided");
    }
    // Nothing left: no process of the run, no iceoryx2 file.
    let alive: Vec<&u32> = seen.iter().filter(|&&p| !gone(p)).collect();
    assert!(alive.is_empty(), "processes left: {alive:?} of {seen:?}");
    let left = cash_proto::RunScope::new(&id).unwrap().leftovers();
    assert!(left.is_empty(), "iceoryx2 files left: {left:?}");
    // Every kill but the supervisor's was answered by a restart, each a metrics.csv row.
    let restarts = std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .filter(|l| l.split(',').nth(1) == Some("restart"))
        .count();
    assert!(restarts >= KILLS - 1, "{restarts} restarts");
}
