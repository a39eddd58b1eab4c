//! `cash-actor`: one rollout actor process of a run (started by the supervisor).

use clap::Parser;

/// Steps a batch of environments and publishes their transitions to the learner.
#[derive(Parser)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    process: cash_proto::process::ProcessArgs,
    /// Index of this actor (0-based; actor 0 also evaluates).
    #[arg(long)]
    index: usize,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    cash_proto::process::process_main("cash-actor", &cli.process, || {
        cash_actor::run_process(&cli.process, cli.index)
    })
}
