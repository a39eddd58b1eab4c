//! `cash-curves` (`deploy/cash curves`): the evaluation curves of several runs side by side, as a
//! markdown table on stdout and one PNG, from each run directory's `metrics.csv`. Runs given the
//! same label are seeds of one method: the table adds their mean ± 95 % confidence half-width
//! (Student's t) and the plot draws their mean, shaded between the lowest and the highest run.
//! The comparison tables and plots of docs/ come from it, e.g.
//! `deploy/cash curves --title "dm_control walker-run" --out docs/walker-run-cash.png
//! runs/tdmpc-walker-run-s1=TD-MPC runs/tdmpc-walker-run-s2=TD-MPC runs/cash-walker-run-s1=CASH`.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use cash_deploy::metrics::RunStats;
use cash_deploy::plot::Curve;
use cash_deploy::stats::mean_ci;
use clap::Parser;

/// Compares the evaluation returns of runs.
#[derive(Parser)]
#[command(version)]
struct Cli {
    /// Title of the plot.
    #[arg(long)]
    title: String,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
    /// Run directories, each `DIR[=LABEL[=SCALE]]`: the label (the directory's name otherwise;
    /// runs sharing a label are summarised together), and a factor for its step counts (runs
    /// written before env steps became the unit counted agent steps: 2 at action repeat 2).
    #[arg(required = true)]
    runs: Vec<String>,
    /// Also each CASH run's evaluations of the CASH agent itself (metrics.csv rows `eval_cash`),
    /// as a run labelled `LABEL, CASH agent` beside its online policy's.
    #[arg(long)]
    cash_agent: bool,
    /// Align evaluations on a grid of this many env steps: each one counts at the grid point at or
    /// below it. An evaluation is due when an actor's step count passes a multiple of
    /// `actor.eval_every`, and a run whose actors count in batches makes it a few steps past (the
    /// walker-walk main job's at 20 016, 30 032, …); with `--grid 10000` those align with runs
    /// that evaluated at 20 000. Two evaluations of one run on one grid point are refused.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    grid: Option<u64>,
}

/// One run's evaluation returns `(env steps, return)`.
struct Run {
    label: String,
    /// The run directory's name, which tells runs of one label apart.
    name: String,
    evals: Vec<(u64, f64)>,
}

impl Run {
    /// The return evaluated at `env_steps`, if the run evaluated there.
    fn at(&self, env_steps: u64) -> Option<f64> {
        self.evals.iter().find(|p| p.0 == env_steps).map(|p| p.1)
    }
}

/// The runs of one label, in the order the label first appeared.
struct Group<'a> {
    label: &'a str,
    runs: Vec<&'a Run>,
}

impl Group<'_> {
    /// At every env-step count all of the group's runs evaluated at: the returns there.
    fn aligned(&self) -> Vec<(u64, Vec<f64>)> {
        let first = self.runs.first().map_or(&[][..], |r| &r.evals[..]);
        first
            .iter()
            .filter_map(|&(step, _)| {
                let values: Option<Vec<f64>> = self.runs.iter().map(|r| r.at(step)).collect();
                values.map(|v| (step, v))
            })
            .collect()
    }

    /// The plotted curve: one run as it is; several as their mean, banded by their range.
    fn curve(&self) -> Curve {
        if let [run] = self.runs[..] {
            return Curve {
                label: self.label.to_owned(),
                points: run.evals.clone(),
                band: Vec::new(),
            };
        }
        let aligned = self.aligned();
        Curve {
            label: format!(
                "{} (mean of {} runs, shaded: their range)",
                self.label,
                self.runs.len()
            ),
            points: aligned.iter().map(|(s, v)| (*s, mean_ci(v).0)).collect(),
            band: aligned
                .iter()
                .map(|(s, v)| {
                    let low = v.iter().copied().fold(f64::INFINITY, f64::min);
                    let high = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    (*s, low, high)
                })
                .collect(),
        }
    }
}

/// Groups `runs` by label, keeping the order labels first appear in.
fn groups(runs: &[Run]) -> Vec<Group<'_>> {
    let mut out: Vec<Group<'_>> = Vec::new();
    for run in runs {
        match out.iter_mut().find(|g| g.label == run.label) {
            Some(group) => group.runs.push(run),
            None => out.push(Group {
                label: &run.label,
                runs: vec![run],
            }),
        }
    }
    out
}

/// The markdown table: one row per run, its evaluation returns at every env-step count any run
/// evaluated at (`—` where it did not), then its best; then, for every label with several runs,
/// their mean ± 95 % confidence half-width where all of them evaluated.
fn table(runs: &[Run]) -> String {
    let mut steps: Vec<u64> = runs
        .iter()
        .flat_map(|r| r.evals.iter().map(|p| p.0))
        .collect();
    steps.sort_unstable();
    steps.dedup();
    let mut out = String::from("| run |");
    for s in &steps {
        let _ = write!(out, " {}k |", s / 1000);
    }
    out.push_str(" best |\n|---|");
    out.push_str(&"---|".repeat(steps.len() + 1));
    out.push('\n');
    let groups = groups(runs);
    for group in &groups {
        for run in &group.runs {
            let label = match group.runs.len() {
                1 => run.label.clone(),
                _ => format!("{} ({})", run.label, run.name),
            };
            let cell = |s: u64| {
                let value = run.at(s)?;
                Some((value, format!("{value:.0}")))
            };
            table_row(&mut out, &label, &steps, cell);
        }
    }
    for group in groups.iter().filter(|g| g.runs.len() > 1) {
        let label = format!(
            "**{}**, mean ± 95 % of {} runs",
            group.label,
            group.runs.len()
        );
        let aligned = group.aligned();
        let cell = |s: u64| {
            let (mean, half) = mean_ci(&aligned.iter().find(|a| a.0 == s)?.1);
            Some((mean, format!("{mean:.0} ± {half:.0}")))
        };
        table_row(&mut out, &label, &steps, cell);
    }
    out
}

/// One row of the table: `label`, a cell per env-step count from `cell` (its value and its text;
/// `—` where it has none), and the best value.
fn table_row(
    out: &mut String,
    label: &str,
    steps: &[u64],
    cell: impl Fn(u64) -> Option<(f64, String)>,
) {
    let _ = write!(out, "| {label} |");
    let mut best = f64::NEG_INFINITY;
    for &s in steps {
        match cell(s) {
            Some((value, text)) => {
                best = best.max(value);
                let _ = write!(out, " {text} |");
            }
            None => out.push_str(" — |"),
        }
    }
    let _ = writeln!(out, " {best:.0} |");
}

/// `evals` with each step count moved to the multiple of `grid` at or below it, refused where two
/// land on one point (the grid is coarser than the run's evaluations).
fn on_grid(evals: &mut [(u64, f64)], grid: u64, what: &str) -> anyhow::Result<()> {
    for p in evals.iter_mut() {
        p.0 -= p.0 % grid;
    }
    match evals.windows(2).find(|w| w[0].0 == w[1].0) {
        Some(w) => anyhow::bail!(
            "{what}: two evaluations fall on the grid point {} of --grid {grid}; \
             the grid must be no coarser than the run's evaluations",
            w[0].0
        ),
        None => Ok(()),
    }
}

/// One `DIR[=LABEL[=SCALE]]` argument read into its run, and with `cash_agent` its CASH agent's
/// evaluations as a second run when it has any; with `grid`, their steps aligned by [`on_grid`].
fn run(arg: &str, cash_agent: bool, grid: Option<u64>) -> anyhow::Result<Vec<Run>> {
    let mut parts = arg.split('=');
    let dir = PathBuf::from(parts.next().unwrap_or_default());
    let name = dir
        .file_name()
        .map_or(arg.to_owned(), |n| n.to_string_lossy().into());
    let label = parts.next().map_or_else(|| name.clone(), str::to_owned);
    let scale: u64 = match parts.next() {
        Some(s) => s
            .parse()
            .ok()
            .filter(|&k| k >= 1)
            .with_context(|| format!("{arg}: the step scale must be an integer ≥ 1"))?,
        None => 1,
    };
    let mut stats = RunStats::from_csv(&dir.join("metrics.csv"))
        .with_context(|| format!("reading the run {}", dir.display()))?;
    for p in stats.evals.iter_mut().chain(&mut stats.cash_evals) {
        p.0 *= scale;
    }
    if let Some(grid) = grid {
        on_grid(&mut stats.evals, grid, arg)?;
        on_grid(&mut stats.cash_evals, grid, arg)?;
    }
    anyhow::ensure!(
        !stats.evals.is_empty(),
        "{}: the run has no evaluation yet",
        dir.display()
    );
    let agent = (cash_agent && !stats.cash_evals.is_empty()).then(|| Run {
        label: format!("{label}, CASH agent"),
        name: name.clone(),
        evals: stats.cash_evals,
    });
    let online = Run {
        label,
        name,
        evals: stats.evals,
    };
    Ok(std::iter::once(online).chain(agent).collect())
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let runs = cli
        .runs
        .iter()
        .map(|a| run(a, cli.cash_agent, cli.grid))
        .collect::<anyhow::Result<Vec<_>>>()?
        .into_iter()
        .flatten()
        .collect::<Vec<_>>();
    cash_deploy::print_stdout(&table(&runs))?;
    let curves: Vec<Curve> = groups(&runs).iter().map(Group::curve).collect();
    cash_deploy::plot::curves(&cli.out, &cli.title, &curves)?;
    eprintln!("wrote {}", cli.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(label: &str, name: &str, evals: &[(u64, f64)]) -> Run {
        Run {
            label: label.to_owned(),
            name: name.to_owned(),
            evals: evals.to_vec(),
        }
    }

    /// A run directory `name` in a fresh temporary directory (kept while the first value lives)
    /// whose metrics.csv holds `rows` under the header.
    fn run_dir(name: &str, rows: &str) -> (tempfile::TempDir, PathBuf) {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join(name);
        std::fs::create_dir(&dir).unwrap();
        let header = "wall_s,kind,source,env_steps,updates,episode_return,episode_length,\
                      updates_per_s,replay_len,cause\n";
        std::fs::write(dir.join("metrics.csv"), format!("{header}{rows}")).unwrap();
        (tmp, dir)
    }

    #[test]
    fn a_cash_run_s_agent_evaluations_become_a_run_of_their_own_when_asked() {
        let (_tmp, dir) = run_dir(
            "cash-s1",
            "1.0,eval,0,10000,1200,46.5,500,,,\n\
             2.0,eval_cash,0,10000,1200,612.0,500,,,\n",
        );
        let arg = format!("{}=CASH=2", dir.display());
        let online = run(&arg, false, None).unwrap();
        assert_eq!(online.len(), 1);
        assert_eq!(
            (online[0].label.as_str(), &online[0].evals[..]),
            ("CASH", &[(20_000, 46.5)][..])
        );
        let both = run(&arg, true, None).unwrap();
        assert_eq!(both.len(), 2);
        assert_eq!(
            (
                both[1].label.as_str(),
                both[1].name.as_str(),
                &both[1].evals[..]
            ),
            ("CASH, CASH agent", "cash-s1", &[(20_000, 612.0)][..])
        );
    }

    #[test]
    fn a_grid_aligns_evaluations_made_a_few_steps_past_it_and_refuses_two_on_one_point() {
        let (_tmp, dir) = run_dir(
            "main-s2",
            "1.0,eval,0,10000,1200,120.0,500,,,\n\
             2.0,eval,0,20016,3700,344.0,500,,,\n\
             3.0,eval,0,30032,6200,814.0,500,,,\n",
        );
        let arg = dir.display().to_string();
        let exact = run(&arg, false, None).unwrap();
        assert_eq!(exact[0].at(20_000), None);
        let aligned = run(&arg, false, Some(10_000)).unwrap();
        assert_eq!(
            aligned[0].evals,
            vec![(10_000, 120.0), (20_000, 344.0), (30_000, 814.0)]
        );
        let err = run(&arg, false, Some(20_000)).err().unwrap().to_string();
        assert!(err.contains("grid point 20000 of --grid 20000"), "{err}");
    }

    #[test]
    fn the_table_aligns_runs_on_their_evaluation_steps() {
        let runs = vec![
            fixture("a", "a", &[(10_000, 1.0), (20_000, 2.4)]),
            fixture("b", "b", &[(20_000, -3.0)]),
        ];
        assert_eq!(
            table(&runs),
            "| run | 10k | 20k | best |\n|---|---|---|---|\n| a | 1 | 2 | 2 |\n| b | — | -3 | -3 |\n"
        );
    }

    #[test]
    fn runs_sharing_a_label_get_a_mean_row_where_all_of_them_evaluated() {
        let runs = vec![
            fixture("A", "a-s1", &[(10_000, 1.0), (20_000, 4.0)]),
            fixture("B", "b-s1", &[(10_000, 7.0)]),
            fixture("A", "a-s2", &[(10_000, 3.0), (20_000, 6.0)]),
            fixture("A", "a-s3", &[(10_000, 2.0)]),
        ];
        // At 10k all three A runs evaluated: mean 2, sd 1, 4.303 / √3 = 2.48; at 20k only two.
        assert_eq!(
            table(&runs),
            "| run | 10k | 20k | best |\n|---|---|---|---|\n\
             | A (a-s1) | 1 | 4 | 4 |\n| A (a-s2) | 3 | 6 | 6 |\n| A (a-s3) | 2 | — | 2 |\n\
             | B | 7 | — | 7 |\n\
             | **A**, mean ± 95 % of 3 runs | 2 ± 2 | — | 2 |\n"
        );
        let curves: Vec<Curve> = groups(&runs).iter().map(Group::curve).collect();
        assert_eq!(curves.len(), 2);
        assert_eq!(curves[0].points, vec![(10_000, 2.0)]);
        assert_eq!(curves[0].band, vec![(10_000, 1.0, 3.0)]);
        assert_eq!(curves[1].points, vec![(10_000, 7.0)]);
        assert!(curves[1].band.is_empty());
    }
}
