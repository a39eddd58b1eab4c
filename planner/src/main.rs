//! `cash-planner`: the planner process of a run (started by the supervisor).

use clap::Parser;

/// Answers the actors' plan requests with MPPI over the learner's latest world model.
#[derive(Parser)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    process: cash_proto::process::ProcessArgs,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    cash_proto::process::process_main("cash-planner", cli.process.log.as_deref(), || {
        cash_planner::service::run_process(&cli.process)
    })
}
