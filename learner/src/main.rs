//! `cash-learner`: the learner process of a run (started by the supervisor).

use clap::Parser;

/// Trains on the transitions the actors publish and broadcasts the policy parameters.
#[derive(Parser)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    process: cash_proto::process::ProcessArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    if let Err(e) = cash_proto::process::init_tracing(cli.process.log.as_deref()) {
        eprintln!("cash-learner: {e}");
        return std::process::ExitCode::FAILURE;
    }
    match cash_learner::run_process(&cli.process) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = format!("{e:#}"), "learner failed");
            eprintln!("cash-learner: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
