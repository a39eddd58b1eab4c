//! `cash-supervisor`: runs every process of a cash-rl run on this machine.

use std::collections::BTreeMap;
use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    version,
    about = "Runs the processes of a cash-rl run and keeps its run directory"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Start a run and supervise it to the end (Ctrl-C stops it cleanly).
    Run {
        /// Run config (TOML).
        #[arg(long, default_value = "deploy/configs/tdmpc-dmc-walker-walk.toml")]
        config: PathBuf,
        /// Run id; reusing one resumes that run's learner from its checkpoints.
        #[arg(long)]
        run_id: Option<String>,
        /// Directory of run directories (overrides run.runs_dir).
        #[arg(long)]
        runs_dir: Option<PathBuf>,
        /// Seed of the run (overrides run.seed), for seeds 2, 3, … of one config.
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Redraw a run's curves.png from its metrics.csv (and config.toml, for the title and scale).
    Plot {
        /// The run directory (runs/<run-id>).
        run_dir: PathBuf,
    },
    /// CASH's decisions in a run, phase by phase: each policy's share and the chosen one's mean
    /// distance, against what chance would give (a markdown table).
    Decisions {
        /// The run directory (runs/<run-id>).
        run_dir: PathBuf,
        /// Env-step counts where a phase ends, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "20000,50000,80000")]
        phases: Vec<u64>,
    },
    /// Remove the iceoryx2 resources a run left behind (after a supervisor was killed).
    Cleanup {
        /// The run id.
        #[arg(long)]
        run_id: String,
    },
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run {
            config,
            run_id,
            runs_dir,
            seed,
        } => run(config, run_id, runs_dir, seed),
        Command::Plot { run_dir } => plot(&run_dir),
        Command::Decisions { run_dir, phases } => decisions(&run_dir, &phases),
        Command::Cleanup { run_id } => cash_proto::RunScope::new(&run_id)
            .map_err(anyhow::Error::msg)
            .and_then(|s| Ok(s.remove_resources()?))
            .map(|n| println!("removed {n} files of run {run_id}")),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cash-supervisor: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn plot(run_dir: &std::path::Path) -> anyhow::Result<()> {
    let config = cash_proto::RunConfig::load(&run_dir.join("config.toml"))?;
    let stats = cash_deploy::metrics::RunStats::from_csv(&run_dir.join("metrics.csv"))?;
    let path = run_dir.join("curves.png");
    cash_deploy::plot::draw(&path, &config.run.name, &stats, config.run.total_env_steps)?;
    println!("wrote {}", path.display());
    Ok(())
}

fn run(
    config: PathBuf,
    run_id: Option<String>,
    runs_dir: Option<PathBuf>,
    seed: Option<u64>,
) -> anyhow::Result<()> {
    // The supervisor's own log goes to runs/<run-id>/logs/supervisor.jsonl, so the id and the
    // directory are settled here, before anything else can log.
    let loaded = cash_proto::RunConfig::load(&config)?;
    let run_id = run_id.unwrap_or_else(|| cash_deploy::run_dir::RunDir::new_id(&loaded.run.name));
    let logs = runs_dir
        .clone()
        .unwrap_or_else(|| loaded.run.runs_dir.clone())
        .join(&run_id)
        .join("logs");
    std::fs::create_dir_all(&logs)
        .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", logs.display()))?;
    cash_proto::process::init_tracing(Some(&logs.join("supervisor.jsonl")))
        .map_err(anyhow::Error::msg)?;
    let run_id = Some(run_id);
    let bin_dir = std::env::current_exe()?
        .parent()
        .map(PathBuf::from)
        .unwrap_or_default();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let outcome = runtime.block_on(cash_deploy::supervisor::run(
        cash_deploy::supervisor::RunOptions {
            config,
            run_id,
            runs_dir,
            seed,
            bin_dir,
        },
    ))?;
    let restarts = outcome
        .restart_log
        .iter()
        .map(|(process, cause, t)| format!("{process} at {t:.0} s ({cause})"))
        .collect::<Vec<_>>();
    println!(
        "run {} {}: {} env steps, {} updates, last evaluation return {}, {} restarts{}, {:.0} s",
        outcome.run_dir.display(),
        if outcome.already_finished {
            "had already finished; nothing to do"
        } else if outcome.interrupted {
            "stopped"
        } else {
            "finished"
        },
        outcome.env_steps,
        outcome.updates,
        outcome.last_eval.map_or("-".into(), |r| format!("{r:.1}")),
        outcome.restarts,
        if restarts.is_empty() {
            String::new()
        } else {
            format!(": {}", restarts.join(", "))
        },
        outcome.wall_s
    );
    let tensorboard = outcome.run_dir.join("tb");
    if tensorboard.is_dir() {
        println!(
            "its metrics in TensorBoard: tensorboard --logdir {}",
            tensorboard.display()
        );
    }
    match cash_summary(&outcome.run_dir, outcome.env_steps) {
        Ok(Some(line)) => println!("{line}"),
        Ok(None) => {}
        Err(e) => eprintln!("cash-supervisor: no CASH summary: {e:#}"),
    }
    Ok(())
}

/// The CASH line of a run that decided through the cache, with the stored policies' names.
fn cash_summary(run_dir: &std::path::Path, env_steps: u64) -> anyhow::Result<Option<String>> {
    let Some(summary) = cash_deploy::cash_summary::CashSummary::read(run_dir)? else {
        return Ok(None);
    };
    let (_, names) = config_and_policy_names(run_dir)?;
    Ok(Some(summary.line(&names, env_steps)))
}

/// A run's config and the names of the policies in its store, by id.
fn config_and_policy_names(
    run_dir: &std::path::Path,
) -> anyhow::Result<(cash_proto::RunConfig, BTreeMap<u64, String>)> {
    let config = cash_proto::RunConfig::load(&run_dir.join("config.toml"))?;
    let store_dir = cash::store::store_dir(&config, run_dir);
    let names = cash::store::listed_entries(&store_dir)?
        .into_iter()
        .map(|e| (e.id, e.name))
        .collect();
    Ok((config, names))
}

/// Prints the phase table of a CASH run's decisions and, under the Kendall ranking, the chance
/// level of its distances.
fn decisions(run_dir: &std::path::Path, phases: &[u64]) -> anyhow::Result<()> {
    use cash_deploy::cash_summary::{chance_distance, phase_table, CashSummary};
    let Some(summary) = CashSummary::read_phases(run_dir, phases)? else {
        anyhow::bail!(
            "{}: no CASH decision log (cash-decisions-*.csv)",
            run_dir.display()
        );
    };
    let (config, names) = config_and_policy_names(run_dir)?;
    let table = phase_table(&summary, phases, &names);
    if config.cash.selection == cash_proto::config::Selection::Return {
        // Chosen by return, no decision has a distance to set beside chance.
        return Ok(cash_deploy::print_stdout(&table)?);
    }
    // The stored policies and the online one compete in every decision.
    let (k, policies, draws) = (config.cash.candidates, names.len() + 1, 20_000);
    let chance = format!(
        "chance: the closest of {policies} independent random rankings of {k} candidates is at \
         distance {:.2} of {} pairs on average ({draws} draws)",
        chance_distance(k, policies, draws, 1),
        k * k.saturating_sub(1) / 2
    );
    Ok(cash_deploy::print_stdout(&format!("{table}\n{chance}"))?)
}
