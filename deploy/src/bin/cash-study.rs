//! `cash-study`: the tabular part of the CASH study (`deploy/cash study tabular`). Plain
//! Q-learning against CASH with caches that help, relate, do not relate or oppose, on one
//! gridworld task, over many seeds; then the rollout horizon n and the trust horizon m swept
//! against Lemma 1's n* and the corrected Lemma 3. Writes `tables.md` and PNG plots into `--out`.

use std::fmt::Write as _;
use std::path::PathBuf;

use cash_deploy::stats::mean_ci;
use cash_deploy::study::gridworld::{Grid, Reward, Task};
use cash_deploy::study::tabular::{learn, CachedTable, Outcome, Rollout, Settings, Trust};
use clap::Parser;

/// Runs the tabular CASH study and writes its tables and plots.
#[derive(Parser)]
#[command(version)]
struct Cli {
    /// Seeds per condition.
    #[arg(long, default_value_t = 20)]
    seeds: u64,
    /// Output directory (tables.md and the PNG plots).
    #[arg(long, default_value = "docs/cash-study")]
    out: PathBuf,
}

/// The conditions the horizon sweeps vary.
const HELPFUL: &str = "CASH, helpful: reward ×10";
const ADVERSARIAL: &str = "CASH, adversarial";

/// One condition's outcomes over the seeds.
#[derive(Clone)]
struct Row {
    name: String,
    outcomes: Vec<Outcome>,
    max_steps: u64,
}

impl Row {
    /// Real steps until the agent's own behaviour reached the optimal return (a run that never
    /// got there counts `max_steps`).
    fn agent(&self) -> (f64, f64) {
        self.steps(|o| o.agent_steps_to_optimal)
    }
    /// Real steps until the greedy online table reached it.
    fn online(&self) -> (f64, f64) {
        self.steps(|o| o.real_steps_to_optimal)
    }
    fn steps(&self, of: impl Fn(&Outcome) -> Option<u64>) -> (f64, f64) {
        let v: Vec<f64> = self
            .outcomes
            .iter()
            .map(|o| of(o).unwrap_or(self.max_steps) as f64)
            .collect();
        mean_ci(&v)
    }
    fn solved(&self, of: impl Fn(&Outcome) -> Option<u64>) -> usize {
        self.outcomes.iter().filter(|o| of(o).is_some()).count()
    }
    fn simulated(&self) -> (f64, f64) {
        mean_ci(
            &self
                .outcomes
                .iter()
                .map(|o| o.simulated_steps as f64)
                .collect::<Vec<_>>(),
        )
    }
    /// Share of decisions that chose a cached table (not the online one).
    fn cached_share(&self) -> f64 {
        let (cached, all) = self.outcomes.iter().fold((0, 0), |(c, a), o| {
            let total: u64 = o.chosen.iter().sum();
            (c + total - o.chosen[0], a + total)
        });
        if all == 0 {
            f64::NAN
        } else {
            cached as f64 / all as f64
        }
    }
    fn mean_trust(&self) -> f64 {
        self.outcomes.iter().map(|o| o.mean_trust).sum::<f64>() / self.outcomes.len() as f64
    }
}

fn run(name: &str, seeds: u64, f: impl Fn(u64) -> Outcome + Sync, max_steps: u64) -> Row {
    let outcomes = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..seeds)
            .map(|seed| {
                scope.spawn({
                    let f = &f;
                    move || f(seed)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a study run panicked"))
            .collect()
    });
    Row {
        name: name.into(),
        outcomes,
        max_steps,
    }
}

/// A bar chart of one measure of `rows`.
fn plot(
    path: PathBuf,
    title: &str,
    rows: &[Row],
    measure: fn(&Row) -> (f64, f64),
) -> anyhow::Result<()> {
    let bars: Vec<_> = rows.iter().map(|r| (r.name.clone(), measure(r))).collect();
    cash_deploy::plot::bars(&path, title, &bars)
}

fn fmt_ci((m, h): (f64, f64)) -> String {
    format!("{m:.0} ± {h:.0}")
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    std::fs::create_dir_all(&cli.out)?;
    let grid = Grid::default();
    let goal = grid.cell(0, 8);
    let settings = Settings::default();
    let gamma = settings.gamma;
    let task = Task::new(&grid, goal, Reward::Base);
    let q = |t: Task| t.optimal_q(&grid, gamma);
    let scaled = CachedTable {
        name: "same task, reward ×10".into(),
        q: q(Task::new(&grid, goal, Reward::Scaled(10.0))),
    };
    let shaped = CachedTable {
        name: "same task, shaped reward".into(),
        q: q(Task::new(&grid, goal, Reward::Shaped(0.5))),
    };
    let related = CachedTable {
        name: "related (goal 2 cells away)".into(),
        q: q(Task::new(&grid, grid.cell(2, 8), Reward::Base)),
    };
    let unrelated = CachedTable {
        name: "unrelated (goal bottom-left)".into(),
        q: q(Task::new(&grid, grid.cell(8, 0), Reward::Base)),
    };
    let adversarial = CachedTable {
        name: "adversarial (values negated)".into(),
        q: q(Task::new(&grid, goal, Reward::Base))
            .iter()
            .map(|x| -x)
            .collect(),
    };
    let caches: Vec<(&str, Vec<CachedTable>)> = vec![
        ("CASH, empty cache", vec![]),
        (HELPFUL, vec![scaled.clone()]),
        ("CASH, helpful: shaped reward", vec![shaped.clone()]),
        ("CASH, related", vec![related.clone()]),
        ("CASH, unrelated", vec![unrelated.clone()]),
        (ADVERSARIAL, vec![adversarial.clone()]),
        (
            "CASH, all five",
            vec![
                scaled.clone(),
                shaped,
                related,
                unrelated,
                adversarial.clone(),
            ],
        ),
    ];
    let max = settings.max_steps;
    let mut md = String::new();
    writeln!(
        md,
        "# CASH tabular study (generated by `deploy/cash study tabular`)\n"
    )?;
    writeln!(
        md,
        "9 × 9 gridworld, start top-left, goal top-right behind a wall (22 steps), −1 per step; \
         Q-learning α {}, ε {}, γ {gamma}, Q₀ = 0; evaluation of the greedy online table every {} \
         real steps; {} seeds per row, mean ± 95 % confidence half-width (Student's t); a run \
         that never reached the optimal return within {max} real steps counts {max}. CASH: n* of \
         Lemma 1 (c = 0.05, R_max = 1), m of the corrected Lemma 3 (at most 32), tie penalty ½.\n",
        settings.alpha, settings.epsilon, settings.eval_every, cli.seeds
    )?;

    let mut rows = vec![run(
        "Q-learning",
        cli.seeds,
        |s| learn(&grid, &task, None, &settings, s),
        max,
    )];
    for (name, cache) in &caches {
        rows.push(run(
            name,
            cli.seeds,
            |s| learn(&grid, &task, Some(cache), &settings, s),
            max,
        ));
    }
    writeln!(md, "## Q-learning against CASH\n")?;
    writeln!(md, "| condition | agent: real steps to the optimal return | solved | online table: real steps to optimal | solved | simulated steps | decisions choosing a cached table | mean m | n* |")?;
    writeln!(md, "|---|---|---|---|---|---|---|---|---|")?;
    for r in &rows {
        let share = r.cached_share();
        writeln!(
            md,
            "| {} | {} | {}/{} | {} | {}/{} | {} | {} | {} | {} |",
            r.name,
            fmt_ci(r.agent()),
            r.solved(|o| o.agent_steps_to_optimal),
            r.outcomes.len(),
            fmt_ci(r.online()),
            r.solved(|o| o.real_steps_to_optimal),
            r.outcomes.len(),
            fmt_ci(r.simulated()),
            if share.is_nan() {
                "–".into()
            } else {
                format!("{:.1} %", 100.0 * share)
            },
            if share.is_nan() {
                "–".into()
            } else {
                format!("{:.1}", r.mean_trust())
            },
            if share.is_nan() {
                "–".into()
            } else {
                r.outcomes[0].rollout_horizon.to_string()
            },
        )?;
    }
    plot(
        cli.out.join("conditions-agent.png"),
        "real steps until the agent acts optimally (no exploration)",
        &rows,
        Row::agent,
    )?;
    plot(
        cli.out.join("conditions-online.png"),
        "real steps until the greedy online table is optimal",
        &rows,
        Row::online,
    )?;

    // The horizon sweeps, on the helpful (×10) and the adversarial cache. Their formula rows
    // (Lemma 1's n*, Lemma 3's m) are the default settings: the main table's rows, renamed.
    for (cache_name, slug, condition) in [
        ("helpful (reward ×10)", "helpful", HELPFUL),
        ("adversarial", "adversarial", ADVERSARIAL),
    ] {
        let (_, cache) = caches
            .iter()
            .find(|(name, _)| *name == condition)
            .expect("a condition");
        let formula = rows.iter().find(|r| r.name == condition).expect("its row");
        let renamed = |name: &str| Row {
            name: name.into(),
            ..formula.clone()
        };
        let run_with = |name: String, s_: Settings| {
            run(
                &name,
                cli.seeds,
                |s| learn(&grid, &task, Some(cache), &s_, s),
                max,
            )
        };
        let mut sweep: Vec<Row> = [1, 2, 4, 8, 16, 32, 64]
            .into_iter()
            .map(|n| {
                let rollout = Rollout::Fixed(n);
                run_with(
                    format!("n = {n}"),
                    Settings {
                        rollout,
                        ..settings
                    },
                )
            })
            .collect();
        sweep.push(renamed("n* (Lemma 1)"));
        let mut trust: Vec<Row> = [1, 2, 4, 8, 16, 32]
            .into_iter()
            .map(|m| {
                run_with(
                    format!("m = {m}"),
                    Settings {
                        trust: Trust::Fixed(m),
                        ..settings
                    },
                )
            })
            .collect();
        trust.push(renamed("m (Lemma 3, corrected)"));
        writeln!(md, "\n## Horizons, {cache_name} cache\n")?;
        writeln!(md, "| rollout horizon (m of Lemma 3) | n | agent: real steps to optimal | online table: real steps to optimal | simulated steps | agent's real + 0.05 × simulated |")?;
        writeln!(md, "|---|---|---|---|---|---|")?;
        for r in &sweep {
            let (agent, sim) = (r.agent(), r.simulated());
            writeln!(
                md,
                "| {} | {} | {} | {} | {} | {:.0} |",
                r.name,
                r.outcomes[0].rollout_horizon,
                fmt_ci(agent),
                fmt_ci(r.online()),
                fmt_ci(sim),
                agent.0 + 0.05 * sim.0
            )?;
        }
        writeln!(md, "\n| trust horizon (n* of Lemma 1) | mean m | agent: real steps to optimal | online table: real steps to optimal | simulated steps | decisions choosing a cached table |")?;
        writeln!(md, "|---|---|---|---|---|---|")?;
        for r in &trust {
            writeln!(
                md,
                "| {} | {:.1} | {} | {} | {} | {:.1} % |",
                r.name,
                r.mean_trust(),
                fmt_ci(r.agent()),
                fmt_ci(r.online()),
                fmt_ci(r.simulated()),
                100.0 * r.cached_share()
            )?;
        }
        plot(
            cli.out.join(format!("rollout-horizon-{slug}.png")),
            &format!("agent: real steps to optimal by rollout horizon, {cache_name} cache"),
            &sweep,
            Row::agent,
        )?;
        plot(
            cli.out.join(format!("trust-horizon-{slug}.png")),
            &format!("agent: real steps to optimal by trust horizon, {cache_name} cache"),
            &trust,
            Row::agent,
        )?;
    }
    std::fs::write(cli.out.join("tables.md"), &md)?;
    print!("{md}");
    Ok(())
}
