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
    /// The run already has env steps (the supervisor resumed it, or restarted this actor): wait
    /// for the learner's first publication however long it takes to restore the run, rather
    /// than start a fresh seed phase after a moment.
    #[arg(long)]
    await_learner: bool,
    /// This actor's env steps at the run's last evaluation, as metrics.csv holds it (the
    /// supervisor passes it to a resumed or restarted actor 0): the next evaluation is at the
    /// first multiple of `actor.eval_every` past both it and the count resumed from, so an
    /// evaluation already made is not made again when the learner's count is a few steps short.
    #[arg(long, default_value_t = 0)]
    evaluated_through: u64,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    cash_proto::process::process_main("cash-actor", &cli.process, || {
        cash_actor::run_process(
            &cli.process,
            cli.index,
            cli.await_learner,
            cli.evaluated_through,
        )
    })
}
