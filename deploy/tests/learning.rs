//! Quick learning checks of the whole system on Pendulum-v1, each a shipped config with a smaller
//! budget run through the supervisor, whose deterministic evaluation must rise far above a random
//! policy's (about −1 200 to −1 600):
//! - SAC (deploy/configs/sac-pendulum.toml) after 5 000 env steps — the full 20 000-step run
//!   reaches about −150;
//! - TD-MPC in planner mode (deploy/configs/tdmpc-pendulum.toml) after 6 000 env steps — the full
//!   10 000-step run reached −139.8 at 6 000 (docs/results.md);
//! - LOOP in planner mode (deploy/configs/loop-pendulum.toml: SAC, the dynamics ensemble
//!   retrained every 500 env steps, ARC) after 4 000 env steps — the full 6 000-step run reached
//!   −227 at 4 000 and −167 at 6 000;
//!
//! and CASH (deploy/configs/cash-pendulum.toml) with that trained TD-MPC policy and an adversarial
//! copy of it (its Q negated) in the store: once from scratch, once continuing the trained agent;
//! in both the loop must decide through the cache-server and follow its ranking, and continuing
//! the trained agent its episodes must stay the trained agent's.

use std::path::Path;

use cash::store::{Entry, Store};

mod common;

/// Runs shipped config `name` with `edits` (each `(from, to)` must apply), its runs in
/// `tmp`/runs, and returns the last evaluation return the supervisor reported.
fn last_evaluation(tmp: &Path, name: &str, edits: &[(&str, &str)], run_id: &str) -> (f64, String) {
    let config = tmp.join(format!("{run_id}.toml"));
    let path = format!("{}/configs/{name}", env!("CARGO_MANIFEST_DIR"));
    let mut text = std::fs::read_to_string(path).unwrap();
    let runs_dir = format!("runs_dir = \"{}\"", tmp.join("runs").display());
    for (from, to) in edits
        .iter()
        .copied()
        .chain([("runs_dir = \"runs\"", &*runs_dir)])
    {
        assert!(text.contains(from), "{name} no longer holds `{from}`");
        text = text.replace(from, to);
    }
    std::fs::write(&config, text).unwrap();
    let (stdout, _) = common::run_to_end(&config, run_id);
    let eval: f64 = stdout
        .split("last evaluation return ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no evaluation in {stdout}"));
    (eval, stdout)
}

#[test]
fn sac_learns_pendulum_through_the_supervisor() {
    let tmp = tempfile::tempdir().unwrap();
    let (eval, stdout) = last_evaluation(
        tmp.path(),
        "sac-pendulum.toml",
        &[
            ("total_env_steps = 20000", "total_env_steps = 5000"),
            ("eval_every = 2000", "eval_every = 5000"),
        ],
        &format!("tlearn{}", std::process::id()),
    );
    assert!(
        eval > -700.0,
        "evaluation return {eval} after 5000 steps: {stdout}"
    );
}

#[test]
fn loop_learns_pendulum_through_the_arc_planner() {
    let tmp = tempfile::tempdir().unwrap();
    let (eval, stdout) = last_evaluation(
        tmp.path(),
        "loop-pendulum.toml",
        &[("total_env_steps = 6000", "total_env_steps = 4000")],
        &format!("tlooplearn{}", std::process::id()),
    );
    assert!(
        eval > -700.0,
        "evaluation return {eval} after 4000 steps: {stdout}"
    );
}

#[test]
fn tdmpc_learns_pendulum_and_cash_follows_it_from_the_cache() {
    let tmp = tempfile::tempdir().unwrap();
    let tdmpc_id = format!("ttdlearn{}", std::process::id());
    let (eval, stdout) = last_evaluation(
        tmp.path(),
        "tdmpc-pendulum.toml",
        &[
            ("total_env_steps = 10000", "total_env_steps = 6000"),
            ("eval_every = 2000", "eval_every = 6000"),
        ],
        &tdmpc_id,
    );
    assert!(
        eval > -700.0,
        "evaluation return {eval} after 6000 steps: {stdout}"
    );

    // The store: the trained policy, and an adversary whose Q is the trained one's negated.
    let store_dir = tmp.path().join("store");
    let mut store = Store::open(&store_dir).unwrap().0;
    let run = tmp.path().join("runs").join(&tdmpc_id);
    let (trained, _) = store
        .insert_from_run(&run, None, "pendulum-tdmpc", None)
        .unwrap();
    let (entry, policy) = store.get(trained).unwrap();
    let entry = Entry {
        name: "adversary".into(),
        ..entry.clone()
    };
    let tensors = policy.q_negated_tensors().unwrap();
    let adversary = store.insert(entry, tensors).unwrap();

    // 1. CASH from scratch, beside an online policy that barely learns: the loop runs, every
    //    answered decision follows the ranking, and nearly all are answered. Which policy wins
    //    is the study's question (docs/cash-study.md): with the rollouts completed by a poor
    //    online π it can be any.
    let scratch = cash_run(tmp.path(), "tcashscratch", &store_dir, 2000, None);
    let shares = |d: &Decisions| {
        format!(
            "trained {:.2}, adversary {:.2}, online {:.2} of {} decisions ({} unanswered)",
            d.share(trained),
            d.share(adversary),
            d.share(0),
            d.chosen.len(),
            d.unanswered
        )
    };
    eprintln!("CASH on Pendulum, online untrained: {}", shares(&scratch));
    // Nearly every decision answered: at most one in twenty left to the online policy.
    let answered = |d: &Decisions| d.chosen.len() >= 50 && d.unanswered * 20 <= d.chosen.len();
    assert!(answered(&scratch), "{}", shares(&scratch));
    assert!(scratch
        .chosen
        .iter()
        .all(|c| [0, trained, adversary].contains(c)));

    // 2. CASH continuing the trained agent (its checkpoint is the learner's starting point).
    //    Every policy that can act here acts as the trained π does (the adversary's Q is negated,
    //    its π is not), so the episodes must be the trained agent's whoever wins the ranking.
    //    Which one wins is again the study's question: on Pendulum's near-flat Q̂ around π's mean
    //    the negated Q often ranks closer than the trained one (docs/cash-study.md, part 2).
    let resumed = cash_run(tmp.path(), "tcashtrained", &store_dir, 8000, Some(&run));
    eprintln!("CASH on Pendulum, online trained: {}", shares(&resumed));
    assert!(answered(&resumed), "{}", shares(&resumed));
    let mean = resumed.returns.iter().sum::<f64>() / resumed.returns.len() as f64;
    assert!(
        resumed.returns.len() >= 8 && mean > -700.0,
        "training returns under CASH {:?}",
        resumed.returns
    );
}

/// A CASH run's decisions and training returns.
struct Decisions {
    chosen: Vec<u64>,
    /// Decisions the cache-server did not answer in time (the online policy acted; a
    /// loaded machine's slow start can cost the first few).
    unanswered: usize,
    returns: Vec<f64>,
}

impl Decisions {
    fn share(&self, id: u64) -> f64 {
        self.chosen.iter().filter(|&&c| c == id).count() as f64 / self.chosen.len() as f64
    }
}

/// Runs deploy/configs/cash-pendulum.toml (π acting for the online policy, one update per 20
/// transitions) to `total` env steps over the store in `store`, its learner starting from the
/// checkpoints of run `from` if given; returns every decision's choice (each checked to be the
/// ranking's closest), how many went unanswered and the training episodes' returns after the
/// first.
fn cash_run(tmp: &Path, name: &str, store: &Path, total: u64, from: Option<&Path>) -> Decisions {
    let run_id = format!("{name}{}", std::process::id());
    let run = tmp.join("runs").join(&run_id);
    if let Some(from) = from {
        std::fs::create_dir_all(run.join("checkpoints")).unwrap();
        for f in std::fs::read_dir(from.join("checkpoints")).unwrap() {
            let f = f.unwrap().path();
            std::fs::copy(&f, run.join("checkpoints").join(f.file_name().unwrap())).unwrap();
        }
    }
    let store_line = format!("dir = \"{}\"", store.display());
    let total_line = format!("total_env_steps = {total}");
    last_evaluation(
        tmp,
        "cash-pendulum.toml",
        &[
            ("total_env_steps = 6000", &total_line),
            ("seed_steps = 1000", "seed_steps = 200"),
            (
                "updates_per_transition = 1.0",
                "updates_per_transition = 0.05",
            ),
            ("online = \"planner\"", "online = \"policy\""),
            ("dir = \"cache\"", &store_line),
        ],
        &run_id,
    );
    let log = std::fs::read_to_string(run.join("cash-decisions-0.csv")).unwrap();
    let mut rows = log.lines();
    assert_eq!(rows.next(), Some(cash::decision_log::HEADER));
    let mut unanswered = 0;
    let chosen = rows
        .map(|r| {
            let f: Vec<&str> = r.split(',').collect();
            if f[3].is_empty() {
                // No ranking: unanswered, and then the online policy acts.
                unanswered += 1;
                assert_eq!(
                    f[2], "0",
                    "an unanswered decision leaves online acting: {r}"
                );
            } else {
                let (distance, runner_up): (f64, f64) =
                    (f[3].parse().unwrap(), f[4].parse().unwrap());
                assert!(distance <= runner_up, "the closest acts: {r}");
            }
            f[2].parse().unwrap()
        })
        .collect();
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let returns = metrics
        .lines()
        .filter(|l| l.split(',').nth(1) == Some("episode"))
        .skip(1)
        .map(|l| l.split(',').nth(5).unwrap().parse().unwrap())
        .collect();
    Decisions {
        chosen,
        unanswered,
        returns,
    }
}
