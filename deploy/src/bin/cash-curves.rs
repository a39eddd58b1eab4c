//! `cash-curves` (`deploy/cash curves`): the evaluation curves of several runs side by side, as a
//! markdown table on stdout and one PNG, from each run directory's `metrics.csv`. The comparison
//! tables and plots of docs/ come from it, e.g.
//! `deploy/cash curves --title "dm_control walker-walk" --out docs/walker-walk-methods.png
//! runs/tdmpc-walker-walk-s2=TD-MPC runs/loop-walker-walk-s1=LOOP`.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use cash_deploy::metrics::RunStats;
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
    /// Run directories, each `DIR[=LABEL[=SCALE]]`: the label (the directory's name otherwise),
    /// and a factor for its step counts (runs written before env steps became the unit counted
    /// agent steps: 2 at action repeat 2).
    #[arg(required = true)]
    runs: Vec<String>,
}

/// The markdown table: one row per run, its evaluation returns at every env-step count any run
/// evaluated at (`—` where it did not), then its best.
fn table(runs: &[(String, Vec<(u64, f64)>)]) -> String {
    let mut steps: Vec<u64> = runs.iter().flat_map(|r| r.1.iter().map(|p| p.0)).collect();
    steps.sort_unstable();
    steps.dedup();
    let mut out = String::from("| run |");
    for s in &steps {
        let _ = write!(out, " {}k |", s / 1000);
    }
    out.push_str(" best |\n|---|");
    out.push_str(&"---|".repeat(steps.len() + 1));
    out.push('\n');
    for (label, evals) in runs {
        let _ = write!(out, "| {label} |");
        for s in &steps {
            match evals.iter().find(|p| p.0 == *s) {
                Some(p) => {
                    let _ = write!(out, " {:.0} |", p.1);
                }
                None => out.push_str(" — |"),
            }
        }
        let best = evals.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let _ = writeln!(out, " {best:.0} |");
    }
    out
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let mut runs = Vec::new();
    for arg in &cli.runs {
        let mut parts = arg.split('=');
        let dir = PathBuf::from(parts.next().unwrap_or_default());
        let label = parts.next().map_or_else(
            || {
                dir.file_name()
                    .map_or(arg.clone(), |n| n.to_string_lossy().into())
            },
            str::to_owned,
        );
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
        stats.evals.iter_mut().for_each(|p| p.0 *= scale);
        anyhow::ensure!(
            !stats.evals.is_empty(),
            "{}: the run has no evaluation yet",
            dir.display()
        );
        runs.push((label, stats.evals));
    }
    println!("{}", table(&runs));
    cash_deploy::plot::curves(&cli.out, &cli.title, &runs)?;
    eprintln!("wrote {}", cli.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_aligns_runs_on_their_evaluation_steps() {
        let runs = vec![
            ("a".to_owned(), vec![(10_000, 1.0), (20_000, 2.4)]),
            ("b".to_owned(), vec![(20_000, -3.0)]),
        ];
        assert_eq!(
            table(&runs),
            "| run | 10k | 20k | best |\n|---|---|---|---|\n| a | 1 | 2 | 2 |\n| b | — | -3 | -3 |\n"
        );
    }
}
