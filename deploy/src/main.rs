//! `cash-supervisor`: runs every process of a cash-rl run on this machine.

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
    println!(
        "run {} {}: {} env steps, {} updates, last evaluation return {}, {} restarts, {:.0} s",
        outcome.run_dir.display(),
        if outcome.interrupted {
            "stopped"
        } else {
            "finished"
        },
        outcome.env_steps,
        outcome.updates,
        outcome.last_eval.map_or("-".into(), |r| format!("{r:.1}")),
        outcome.restarts,
        outcome.wall_s
    );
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
    let config = cash_proto::RunConfig::load(&run_dir.join("config.toml"))?;
    let store_dir = cash_cache_server::service::store_dir(&config, run_dir);
    let names = cash_cache_server::store::listed_entries(&store_dir)?
        .into_iter()
        .map(|e| (e.id, e.name))
        .collect();
    Ok(Some(summary.line(&names, env_steps)))
}
