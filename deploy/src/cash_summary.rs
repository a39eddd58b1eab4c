//! What CASH's decisions in a run amounted to, from the actors' decision logs
//! (`cash-decisions-<actor>.csv`, columns [`cash::decision_log::HEADER`]): how often each
//! policy was chosen, its mean distance, the steps it was trusted for, and the env steps the
//! rollouts simulated. The supervisor prints it when a CASH run ends.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// One policy's share of the decisions.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Choices {
    /// Decisions that chose it.
    pub decisions: u64,
    /// Sum of its distances when chosen by the cache's ranking.
    pub distance_sum: f64,
    /// Decisions among them that have a distance (a ranking answered them; the return rule's
    /// and the unanswered ones have none).
    pub ranked: u64,
    /// Sum of the agent steps it was trusted for (m; an episode's end can cut them short).
    pub trust_steps: u64,
}

/// The decisions of every actor of a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CashSummary {
    /// By policy id (0: the online policy).
    pub by_policy: BTreeMap<u64, Choices>,
    /// Env steps simulated by the rollouts.
    pub sim_env_steps: u64,
}

impl CashSummary {
    /// Reads every decision log in `run_dir`; `None` when there is none (not a CASH run). A row
    /// that does not parse is an error naming its file and line.
    pub fn read(run_dir: &Path) -> anyhow::Result<Option<Self>> {
        Ok(Self::read_phases(run_dir, &[])?.and_then(|p| p.into_iter().next()))
    }

    /// As [`read`](Self::read), split into phases at the env-step counts `ends` (ascending): one
    /// summary for the decisions before `ends[0]`, one from `ends[0]` until `ends[1]`, …, one from
    /// the last on.
    pub fn read_phases(run_dir: &Path, ends: &[u64]) -> anyhow::Result<Option<Vec<Self>>> {
        anyhow::ensure!(
            ends.windows(2).all(|w| w[0] < w[1]),
            "the phases' ends must ascend: {ends:?}"
        );
        let mut phases = vec![Self::default(); ends.len() + 1];
        let mut found = false;
        for entry in std::fs::read_dir(run_dir)? {
            let path = entry?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if !(name.starts_with("cash-decisions-") && name.ends_with(".csv")) {
                continue;
            }
            found = true;
            let text = std::fs::read_to_string(&path)?;
            for (n, line) in text.lines().enumerate().skip(1) {
                let at = |e: String| anyhow::anyhow!("{}:{}: {e}: {line}", path.display(), n + 1);
                let row: Vec<&str> = line.split(',').collect();
                let env_steps = column(&row, 0).map_err(at)?;
                let phase = ends.partition_point(|&end| end <= env_steps);
                phases[phase].add(&row).map_err(at)?;
            }
        }
        Ok(found.then_some(phases))
    }

    /// Counts one decision log row, split into its columns.
    fn add(&mut self, row: &[&str]) -> Result<(), String> {
        let c = self.by_policy.entry(column(row, 2)?).or_default();
        c.decisions += 1;
        // An unanswered decision, or one of the return rule, has no distance.
        if let Some(d) = row.get(3).and_then(|v| v.parse::<f64>().ok()) {
            c.distance_sum += d;
            c.ranked += 1;
        }
        c.trust_steps += column(row, 8)?;
        self.sim_env_steps += column(row, 9)?;
        Ok(())
    }

    /// Decisions of every policy together.
    fn decisions(&self) -> u64 {
        self.by_policy.values().map(|c| c.decisions).sum()
    }

    /// One line: decisions, each policy's share and mean distance, simulated per real env step.
    /// `names` gives the stored policies' names; `real_env_steps` the run's env steps.
    pub fn line(&self, names: &BTreeMap<u64, String>, real_env_steps: u64) -> String {
        let total = self.decisions();
        let mut out = format!("CASH: {total} decisions");
        for (&id, c) in &self.by_policy {
            let _ = write!(
                out,
                "; {} {:.1} % (mean distance {}, mean m {:.1})",
                policy_name(id, names),
                100.0 * c.decisions as f64 / total.max(1) as f64,
                mean_distance(c.distance_sum, c.ranked),
                c.trust_steps as f64 / c.decisions as f64,
            );
        }
        let _ = write!(
            out,
            "; rollouts simulated {} env steps, {:.1} per real one",
            self.sim_env_steps,
            self.sim_env_steps as f64 / real_env_steps.max(1) as f64
        );
        out
    }
}

/// A mean distance to two places, or "—" where no decision was ranked.
fn mean_distance(sum: f64, ranked: u64) -> String {
    if ranked == 0 {
        "—".to_owned()
    } else {
        format!("{:.2}", sum / ranked as f64)
    }
}

/// Column `i` of a decision log row as a whole number.
fn column(row: &[&str], i: usize) -> Result<u64, String> {
    row.get(i)
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| format!("column {} is not a whole number", i + 1))
}

/// A policy's name in the tables: 0 is the online policy, the rest as the store names them.
fn policy_name(id: u64, names: &BTreeMap<u64, String>) -> String {
    match id {
        0 => "online".to_owned(),
        id => names
            .get(&id)
            .cloned()
            .unwrap_or_else(|| format!("policy {id}")),
    }
}

/// The phases of [`CashSummary::read_phases`] as a markdown table: decisions, each policy's
/// share (named by `names`; 0 is the online policy) and the chosen policy's mean distance.
pub fn phase_table(phases: &[CashSummary], ends: &[u64], names: &BTreeMap<u64, String>) -> String {
    let ids: std::collections::BTreeSet<u64> = phases
        .iter()
        .flat_map(|p| p.by_policy.keys().copied())
        .collect();
    let k = |v: u64| format!("{}k", v / 1000);
    let mut out = String::from("| env steps | decisions |");
    for &id in &ids {
        let _ = write!(out, " {} |", policy_name(id, names));
    }
    out.push_str(" mean distance of the chosen |\n|---|---|");
    out.push_str(&"---|".repeat(ids.len() + 1));
    out.push('\n');
    for (i, phase) in phases.iter().enumerate() {
        let total = phase.decisions();
        if total == 0 {
            continue;
        }
        let span = match (i.checked_sub(1).map(|j| ends[j]), ends.get(i)) {
            (None, Some(&end)) => format!("< {}", k(end)),
            (Some(start), Some(&end)) => format!("{}–{}", k(start), k(end)),
            (Some(start), None) => format!("≥ {}", k(start)),
            (None, None) => "all".to_owned(),
        };
        let _ = write!(out, "| {span} | {total} |");
        for id in &ids {
            let chosen = phase.by_policy.get(id).map_or(0, |c| c.decisions);
            let _ = write!(out, " {:.1} % |", 100.0 * chosen as f64 / total as f64);
        }
        let distance: f64 = phase.by_policy.values().map(|c| c.distance_sum).sum();
        let ranked: u64 = phase.by_policy.values().map(|c| c.ranked).sum();
        let _ = writeln!(out, " {} |", mean_distance(distance, ranked));
    }
    out
}

/// What the chosen policy's distance would average if no policy's ranking told anything about
/// the rollouts': the mean distance between a uniformly random ranking of `candidates` actions
/// (no ties) and the closest of `policies` independent uniformly random rankings, over `draws`
/// draws from `seed`.
pub fn chance_distance(candidates: usize, policies: usize, draws: u32, seed: u64) -> f64 {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut estimates: Vec<f64> = (0..candidates).map(|i| i as f64).collect();
    let mut ranking = estimates.clone();
    let mut sum = 0.0;
    for _ in 0..draws {
        estimates.shuffle(&mut rng);
        let mut closest = f64::INFINITY;
        for _ in 0..policies {
            ranking.shuffle(&mut rng);
            let pairs = cash::kendall::pairs_quadratic(&estimates, &ranking);
            closest = closest.min(pairs.discordant as f64);
        }
        sum += closest;
    }
    sum / f64::from(draws.max(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_split_the_decisions_at_their_ends() {
        let dir = tempfile::tempdir().unwrap();
        let header = cash::decision_log::HEADER;
        let rows = "5000,0,1,4,8,1,1,4,10,320,0,2,1\n\
                    19990,0,0,12,14,1,1,2,10,320,0,2,1\n\
                    20000,0,2,10,14,1,1,2,10,320,0,2,1\n\
                    60000,0,2,6,14,1,1,2,10,320,0,2,1\n";
        std::fs::write(
            dir.path().join("cash-decisions-0.csv"),
            format!("{header}\n{rows}"),
        )
        .unwrap();
        let ends = [20_000, 50_000];
        let phases = CashSummary::read_phases(dir.path(), &ends)
            .unwrap()
            .unwrap();
        let counts: Vec<u64> = phases.iter().map(CashSummary::decisions).collect();
        assert_eq!(counts, [2, 1, 1]);
        let names = BTreeMap::from([(1, "walk".to_owned()), (2, "stand".to_owned())]);
        assert_eq!(
            phase_table(&phases, &ends, &names),
            "| env steps | decisions | online | walk | stand | mean distance of the chosen |\n\
             |---|---|---|---|---|---|\n\
             | < 20k | 2 | 50.0 % | 50.0 % | 0.0 % | 8.00 |\n\
             | 20k–50k | 1 | 0.0 % | 0.0 % | 100.0 % | 10.00 |\n\
             | ≥ 50k | 1 | 0.0 % | 0.0 % | 100.0 % | 6.00 |\n"
        );
        assert!(CashSummary::read_phases(dir.path(), &[50_000, 20_000]).is_err());
    }

    #[test]
    fn chance_distance_is_half_the_pairs_for_one_ranking_and_falls_with_more() {
        // One random ranking against another: on average half of the K(K−1)/2 pairs are
        // discordant (14 of 28 at K = 8; standard deviation 4.04, so 20 000 draws give ±0.03).
        let one = chance_distance(8, 1, 20_000, 7);
        assert!((one - 14.0).abs() < 0.15, "{one}");
        let three = chance_distance(8, 3, 20_000, 7);
        let ten = chance_distance(8, 10, 20_000, 7);
        assert!(
            three < one - 2.0 && ten < three - 1.0,
            "{one} {three} {ten}"
        );
    }

    #[test]
    fn decisions_are_counted_by_policy_and_bad_rows_named() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(CashSummary::read(dir.path()).unwrap(), None);
        let header = cash::decision_log::HEADER;
        let rows = "200,0,1,0,14,3.2,108,14,20,200,0,-108,-108\n\
                    220,0,0,4,6,1.0,2.0,2,2,200,0.1,-1,-2\n\
                    240,0,1,2,14,1.0,2.0,12,4,200,0.1,-1,-2\n\
                    260,0,0,,,,,,50,200,0.1,-1,-2\n\
                    280,0,2,,,,,,20,240,0,5,1\n";
        std::fs::write(
            dir.path().join("cash-decisions-0.csv"),
            format!("{header}\n{rows}"),
        )
        .unwrap();
        let s = CashSummary::read(dir.path()).unwrap().unwrap();
        assert_eq!(s.sim_env_steps, 1040);
        assert_eq!(
            s.by_policy[&1],
            Choices {
                decisions: 2,
                distance_sum: 2.0,
                ranked: 2,
                trust_steps: 24
            }
        );
        assert_eq!(s.by_policy[&0].decisions, 2);
        let names = BTreeMap::from([(1, "swing-up".to_owned()), (2, "walk".to_owned())]);
        let line = s.line(&names, 400);
        assert!(
            line.starts_with("CASH: 5 decisions; online 40.0 % (mean distance 4.00, mean m 26.0)")
                && line.contains("swing-up 40.0 % (mean distance 1.00, mean m 12.0)")
                && line.contains("walk 20.0 % (mean distance —, mean m 20.0)")
                && line.ends_with("1040 env steps, 2.6 per real one"),
            "an unanswered or unranked decision has no distance: {line}"
        );
        std::fs::write(
            dir.path().join("cash-decisions-1.csv"),
            format!("{header}\n1,0,x\n"),
        )
        .unwrap();
        let err = CashSummary::read(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("cash-decisions-1.csv:2") && err.contains("column 3"),
            "{err}"
        );
    }
}
