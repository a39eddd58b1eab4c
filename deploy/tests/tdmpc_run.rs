//! The TD-MPC path of a whole run, with real processes: the supervisor starts the learner
//! (algorithm `tdmpc`), the planner and two actors in planner mode; the actors plan through
//! `cash/plan`, the learner trains the world model from their sub-trajectories and publishes it,
//! the planner loads it, actor 0 evaluates with the planner (its evaluation episodes outnumber its
//! environments, so the plan requests must be sized for them), the cache-server serves beside
//! them, and the run ends cleanly. Then the same run in mode `cash` with that run's policy in the
//! store: each actor decides through the cache-server, the online policy acting through the
//! planner; and once more choosing by return, the online policy followed through the planner in
//! its rollouts. A tiny model keeps it to seconds; whether TD-MPC learns is for the runs in
//! docs/results.md.

use std::path::{Path, PathBuf};

use cash::store::Store;

mod common;
#[path = "common/procs.rs"]
#[allow(dead_code)] // this test reads the learner's summary only
mod procs;
#[path = "common/smoke.rs"]
mod smoke;
use smoke::smoke_config;

#[test]
fn a_tdmpc_run_plans_trains_and_finishes_then_cash_decides_through_the_cache() {
    let tmp = tempfile::tempdir().unwrap();
    let config = smoke_config(tmp.path(), "planner", 800, "");
    let run_id = format!("ttdmpc{}", std::process::id());
    let (stdout, stderr) = common::run_to_end(&config, &run_id);
    // Without a terminal the supervisor prints progress lines; the last one has every field.
    let last = stderr
        .lines()
        .rev()
        .find(|l| l.contains(" env steps | "))
        .unwrap_or_else(|| panic!("no progress line in {stderr}"));
    for field in [
        "env steps/s",
        "return ",
        "eval ",
        "updates, ",
        "upd/s",
        "ETA ",
    ] {
        assert!(last.contains(field), "`{field}` missing from {last}");
    }
    let run = tmp.path().join("runs").join(&run_id);
    let answered = planner_count(&run, "answered");
    // (800 − 300 seed steps) / 2 envs per request, over both actors, plus evaluation steps.
    assert!(answered >= 200, "the planner answered {answered} requests");
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let header = csv.lines().next().unwrap_or_default();
    assert!(
        header.contains(",value_loss,policy_loss,consistency_loss,reward_loss,termination_loss,"),
        "metrics.csv names TD-MPC's own values: {header}"
    );
    assert!(
        csv.lines().any(|l| l.contains(",eval,")),
        "no evaluation in {csv}"
    );
    assert!(
        csv.lines().any(|l| l.contains(",train,")),
        "no learner report in {csv}"
    );
    assert!(
        std::fs::read_dir(run.join("checkpoints")).unwrap().count() > 0,
        "no checkpoint written"
    );
    // Evaluation plans too: its 3 episodes (more than the 2 training environments) go to the
    // planner as one request, with no fallback to the policy network.
    let actor_log = std::fs::read_to_string(run.join("logs/actor-0.jsonl")).unwrap();
    assert!(
        !actor_log.contains("no plan for the evaluation"),
        "the evaluation did not plan: {actor_log}"
    );
    // The cache-server ran beside them (its store empty: it ranked no query here) and stopped
    // with the run.
    let cache_log = std::fs::read_to_string(run.join("logs/cache-server.jsonl")).unwrap();
    assert!(cache_log.contains("cache-server ready"), "{cache_log}");
    assert!(run.join("cache").is_dir(), "the run's policy store");
    assert!(stdout.contains("0 restarts"), "{stdout}");

    // CASH: the smoke run's policy stored, both actors deciding, the online one planning.
    let store = tmp.path().join("store");
    let (stored, _) = Store::open(&store)
        .unwrap()
        .0
        .insert_from_run(&run, None, "smoke", None)
        .unwrap();
    let extra = format!(
        "dir = \"{}\"\n[cash]\ncandidates = 4\nrollout_steps = 3\ntrust_steps = 5\n",
        store.display()
    );
    let (cash_run, logs) = run_cash(tmp.path(), &extra, "tcash");
    let mut stored_decisions = 0;
    for (actor, rows) in logs.iter().enumerate() {
        // (400 − 150 seed steps per actor) / 2 envs, a decision every 5 steps of each env.
        assert!(rows.len() >= 40, "actor {actor}: {} decisions", rows.len());
        for r in rows {
            let chosen: u64 = r[2].parse().unwrap();
            assert!(chosen == 0 || chosen == stored, "{r:?}");
            assert_eq!(r[8], "5", "m as configured: {r:?}");
            assert_eq!(r[9], "12", "4 candidates × 3 steps simulated: {r:?}");
            assert!(!r[3].is_empty(), "answered by the cache-server: {r:?}");
            stored_decisions += u64::from(chosen == stored);
        }
    }
    // The transitions that reached the learner say which the stored policy acted: at least the
    // step after each decision for it (the run may end after an actor's last decision), at
    // most the m = 5 steps it is followed for.
    let cached = procs::learner_summary(&cash_run)["cached"]
        .as_u64()
        .unwrap();
    assert!(
        cached + 2 >= stored_decisions && cached <= 5 * stored_decisions,
        "{cached} transitions marked cached for {stored_decisions} decisions for the stored policy"
    );
    assert!(planner_count(&cash_run, "answered") > 0);
    assert_eq!(
        planner_count(&cash_run, "rollout_envs_planned"),
        0,
        "the Kendall ranking's rollouts follow π's mean, not the planner"
    );
    // Each evaluation measures the online policy and then the CASH agent (cash.evaluate_agent).
    let csv = std::fs::read_to_string(cash_run.join("metrics.csv")).unwrap();
    let returns = |kind: &str| -> Vec<f64> {
        csv.lines()
            .map(|l| l.split(',').collect::<Vec<_>>())
            .filter(|f| f[1] == kind)
            .map(|f| f[5].parse().unwrap())
            .collect()
    };
    let (online, agent) = (returns("eval"), returns("eval_cash"));
    assert!(
        !agent.is_empty(),
        "no evaluation of the CASH agent in {csv}"
    );
    assert_eq!(online.len(), agent.len(), "{csv}");
    assert!(agent.iter().all(|r| r.is_finite()), "{csv}");

    // The return rule with the online policy followed as it acts, through the planner: every
    // decision's rollout of it asks for plans of its own, min(m, n) = 3 of them unless the
    // episode ends within them.
    let rule = format!("{extra}selection = \"return\"\nfollow_online = \"planner\"\n");
    let (return_run, logs) = run_cash(tmp.path(), &rule, "tcashret");
    let mut decisions = 0;
    for r in logs.iter().flatten() {
        let chosen: u64 = r[2].parse().unwrap();
        assert!(chosen == 0 || chosen == stored, "{r:?}");
        assert!(
            r[3].is_empty(),
            "the return rule asks no cache-server: {r:?}"
        );
        decisions += 1;
    }
    assert!(decisions >= 40, "{decisions} decisions");
    // Training decisions are logged, the CASH agent's evaluation ones are not: at least 3 plans
    // a logged decision but for those cut short by an episode's end.
    let planned = planner_count(&return_run, "rollout_envs_planned");
    assert!(
        planned + 3 * 8 >= 3 * decisions,
        "{planned} rollout plans for {decisions} decisions"
    );
}

/// A CASH smoke run with `extra` settings, its id `tag` and the test's pid: its directory, which
/// it has left with 0 restarts, and the rows of each of its two actors' decision logs.
fn run_cash(tmp: &Path, extra: &str, tag: &str) -> (PathBuf, Vec<Vec<Vec<String>>>) {
    let config = smoke_config(tmp, "cash", 800, extra);
    let id = format!("{tag}{}", std::process::id());
    let (stdout, _) = common::run_to_end(&config, &id);
    assert!(stdout.contains("0 restarts"), "{stdout}");
    let run = tmp.join("runs").join(&id);
    let logs = (0..2)
        .map(|actor| {
            let log =
                std::fs::read_to_string(run.join(format!("cash-decisions-{actor}.csv"))).unwrap();
            let row = |l: &str| l.split(',').map(str::to_owned).collect();
            log.lines().skip(1).map(row).collect()
        })
        .collect();
    (run, logs)
}

/// A count of the planner's summary (`field: N` in the log line of its stop) in `run`'s log.
fn planner_count(run: &Path, field: &str) -> u64 {
    let log = std::fs::read_to_string(run.join("logs/planner.jsonl")).unwrap();
    log.rsplit(&format!("{field}: "))
        .next()
        .and_then(|s| s.split([',', ' ', '}']).next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no `{field}` in the planner's summary: {log}"))
}
