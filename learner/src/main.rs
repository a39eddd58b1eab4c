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
    cash_proto::process::process_main("cash-learner", cli.process.log.as_deref(), || {
        cash_learner::run_process(&cli.process)
    })
}
