//! What CASH's decisions in a run amounted to, from the actors' decision logs
//! (`cash-decisions-<actor>.csv`, columns [`cash_actor::DECISION_LOG_HEADER`]): how often each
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
    /// Sum of its distances when chosen.
    pub distance_sum: f64,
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
        let mut summary = Self::default();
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
                summary
                    .add(line)
                    .map_err(|e| anyhow::anyhow!("{}:{}: {e}: {line}", path.display(), n + 1))?;
            }
        }
        Ok(found.then_some(summary))
    }

    fn add(&mut self, row: &str) -> Result<(), String> {
        let f: Vec<&str> = row.split(',').collect();
        let int = |i: usize| -> Result<u64, String> {
            f.get(i)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| format!("column {} is not a whole number", i + 1))
        };
        let c = self.by_policy.entry(int(2)?).or_default();
        c.decisions += 1;
        // An unanswered decision has no distance.
        c.distance_sum += f.get(3).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
        c.trust_steps += int(8)?;
        self.sim_env_steps += int(9)?;
        Ok(())
    }

    /// One line: decisions, each policy's share and mean distance, simulated per real env step.
    /// `names` gives the stored policies' names; `real_env_steps` the run's env steps.
    pub fn line(&self, names: &BTreeMap<u64, String>, real_env_steps: u64) -> String {
        let total: u64 = self.by_policy.values().map(|c| c.decisions).sum();
        let mut out = format!("CASH: {total} decisions");
        for (id, c) in &self.by_policy {
            let name = match id {
                0 => "online".to_owned(),
                id => names
                    .get(id)
                    .cloned()
                    .unwrap_or_else(|| format!("policy {id}")),
            };
            let _ = write!(
                out,
                "; {name} {:.1} % (mean distance {:.2}, mean m {:.1})",
                100.0 * c.decisions as f64 / total.max(1) as f64,
                c.distance_sum / c.decisions as f64,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decisions_are_counted_by_policy_and_bad_rows_named() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(CashSummary::read(dir.path()).unwrap(), None);
        let header = cash_actor::DECISION_LOG_HEADER;
        let rows = "200,0,1,0,14,3.2,108,14,20,200,0,-108,-108\n\
                    220,0,0,4,6,1.0,2.0,2,2,200,0.1,-1,-2\n\
                    240,0,1,2,14,1.0,2.0,12,4,200,0.1,-1,-2\n\
                    260,0,0,,,,,,50,200,0.1,-1,-2\n";
        std::fs::write(
            dir.path().join("cash-decisions-0.csv"),
            format!("{header}\n{rows}"),
        )
        .unwrap();
        let s = CashSummary::read(dir.path()).unwrap().unwrap();
        assert_eq!(s.sim_env_steps, 800);
        assert_eq!(
            s.by_policy[&1],
            Choices {
                decisions: 2,
                distance_sum: 2.0,
                trust_steps: 24
            }
        );
        assert_eq!(s.by_policy[&0].decisions, 2);
        let names = BTreeMap::from([(1, "swing-up".to_owned())]);
        let line = s.line(&names, 400);
        assert!(
            line.starts_with("CASH: 4 decisions; online 50.0 %")
                && line.contains("swing-up 50.0 % (mean distance 1.00, mean m 12.0)")
                && line.ends_with("800 env steps, 2.0 per real one"),
            "{line}"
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
