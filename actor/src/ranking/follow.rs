//! `cash-ranking --follow-steps m`: the choice of `cash.selection = "return"` against the truth.
//!
//! At each state every ranked policy is followed by its mean for m agent steps, then π's mean:
//! estimated at each n and bootstrap as the actor's rollouts are, and truly to the truth's
//! horizon without a bootstrap. A rule's *regret* at a state is the best policy's true return
//! less the true return of the policy it chose, so the Kendall ranking's choices (the main
//! table) and the return rule's are judged by one measure: what following the choice is worth.

use std::fmt::Write as _;

use crate::estimates::{Continuation, Estimator};
use crate::policy::ActorPolicy;

/// One state, one setting of n and the bootstrap.
#[derive(Debug, Clone, PartialEq)]
pub struct FollowRecord {
    /// n, the rollout length in agent steps.
    pub rollout_steps: usize,
    /// Whether the rollouts bootstrap with V₀.
    pub bootstrap: bool,
    /// Which state (in the order they were visited).
    pub state: usize,
    /// Each ranked policy's estimated return of being followed (in the report's order).
    pub estimates: Vec<f64>,
    /// Each one's true return of being followed.
    pub truth: Vec<f64>,
    /// Index of the highest estimate: the rule's choice.
    pub chosen: usize,
    /// Index of the highest true return.
    pub best: usize,
    /// Env steps simulated for the estimates.
    pub sim_env_steps: u64,
}

impl FollowRecord {
    /// The true return lost by the rule's choice.
    pub fn regret(&self) -> f64 {
        regret(&self.truth, self.chosen)
    }
}

/// The true return lost by choosing `chosen` among `truth`.
pub(crate) fn regret(truth: &[f64], chosen: usize) -> f64 {
    truth[crate::cash_mode::first_max(truth)] - truth[chosen]
}

/// What the measurement of one state needs.
pub(super) struct Follower<'a> {
    pub(super) estimator: &'a mut Estimator,
    /// The ranked policies, the online one first.
    pub(super) leaders: Vec<&'a dyn Continuation>,
    pub(super) online: &'a ActorPolicy,
    pub(super) follow_steps: usize,
    pub(super) truth_steps: usize,
}

impl Follower<'_> {
    /// The records of state `index` (`snapshot`) at each `(n, bootstrap)` of `settings`.
    pub(super) fn decide(
        &mut self,
        settings: &[(usize, bool)],
        index: usize,
        snapshot: &[f64],
    ) -> anyhow::Result<Vec<FollowRecord>> {
        let (truth, _) = self.follow(self.truth_steps, false, snapshot)?;
        let best = crate::cash_mode::first_max(&truth);
        let mut out = Vec::with_capacity(settings.len());
        for &(rollout_steps, bootstrap) in settings {
            let (estimates, sim_env_steps) = self.follow(rollout_steps, bootstrap, snapshot)?;
            out.push(FollowRecord {
                rollout_steps,
                bootstrap,
                state: index,
                chosen: crate::cash_mode::first_max(&estimates),
                best,
                estimates,
                truth: truth.clone(),
                sim_env_steps,
            });
        }
        Ok(out)
    }

    fn follow(
        &mut self,
        rollout_steps: usize,
        bootstrap: bool,
        snapshot: &[f64],
    ) -> anyhow::Result<(Vec<f64>, u64)> {
        self.estimator.follow(
            rollout_steps,
            bootstrap,
            snapshot,
            &self.leaders,
            self.follow_steps,
            self.online,
        )
    }
}

/// The return rule's table (markdown), one row per n and bootstrap.
pub(super) fn markdown(records: &[FollowRecord], policies: &[String], m: usize) -> String {
    let mut out = format!(
        "\nSelection by return (`cash.selection = \"return\"`): each policy followed for m = {m} \
         agent steps, then π's mean. Regret: the best policy's true return less the chosen \
         one's.\n\n| n | bootstrap | regret of the choice | regret of always online |"
    );
    let mut rule = "\n|---|---|---|---|".to_owned();
    for n in policies {
        let _ = write!(out, " true return following {n} |");
        rule.push_str("---|");
    }
    for n in policies {
        let _ = write!(out, " chose {n} |");
        rule.push_str("---|");
    }
    out.push_str(" chose the best | sim. env steps / decision |");
    rule.push_str("---|---|");
    let _ = writeln!(out, "{rule}");
    let mut keys: Vec<(usize, bool)> = Vec::new();
    for r in records {
        if !keys.contains(&(r.rollout_steps, r.bootstrap)) {
            keys.push((r.rollout_steps, r.bootstrap));
        }
    }
    for (n, bootstrap) in keys {
        let rows: Vec<&FollowRecord> = records
            .iter()
            .filter(|r| (r.rollout_steps, r.bootstrap) == (n, bootstrap))
            .collect();
        let avg = |f: &dyn Fn(&FollowRecord) -> f64| {
            rows.iter().map(|r| f(r)).sum::<f64>() / rows.len().max(1) as f64
        };
        let share = |f: &dyn Fn(&FollowRecord) -> bool| {
            100.0 * rows.iter().filter(|r| f(r)).count() as f64 / rows.len().max(1) as f64
        };
        let _ = write!(
            out,
            "| {n} | {bootstrap} | {:.2} | {:.2} |",
            avg(&|r| r.regret()),
            avg(&|r| regret(&r.truth, 0))
        );
        for i in 0..policies.len() {
            let _ = write!(out, " {:.2} |", avg(&|r| r.truth[i]));
        }
        for i in 0..policies.len() {
            let _ = write!(out, " {:.0} % |", share(&|r| r.chosen == i));
        }
        let _ = writeln!(
            out,
            " {:.0} % | {:.0} |",
            share(&|r| r.chosen == r.best),
            avg(&|r| r.sim_env_steps as f64)
        );
    }
    out
}

/// Every record as CSV, with a header.
pub(super) fn csv(records: &[FollowRecord], policies: &[String]) -> String {
    let mut out = "rollout_steps,bootstrap,state,chosen,best,regret,sim_env_steps".to_owned();
    for n in policies {
        let _ = write!(out, ",estimate_{n}");
    }
    for n in policies {
        let _ = write!(out, ",truth_{n}");
    }
    out.push('\n');
    for r in records {
        let _ = write!(
            out,
            "{},{},{},{},{},{},{}",
            r.rollout_steps,
            r.bootstrap,
            r.state,
            policies[r.chosen],
            policies[r.best],
            r.regret(),
            r.sim_env_steps
        );
        for v in r.estimates.iter().chain(&r.truth) {
            let _ = write!(out, ",{v}");
        }
        out.push('\n');
    }
    out
}
