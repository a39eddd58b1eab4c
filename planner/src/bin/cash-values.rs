//! `cash-values RUN_DIR`: the run's world model against what its plans led to (see
//! `cash_planner::values`).

use std::path::PathBuf;

use cash_planner::rollout::RolloutArgs;
use clap::Parser;

/// Rolls out a TD-MPC run's policy as its evaluations do and sets the model's values, fall
/// predictions and rewards beside the returns that followed.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    rollout: RolloutArgs,
    /// Episodes, one after the other.
    #[arg(long, default_value_t = 4)]
    episodes: u32,
    /// Also write every state's record to this CSV file.
    #[arg(long)]
    csv: Option<PathBuf>,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let options = cash_planner::values::ValueOptions {
        rollout: args.rollout,
        episodes: args.episodes,
        csv: args.csv,
    };
    match cash_planner::values::check(&options) {
        Ok(report) => {
            print!("{}", report.markdown());
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("cash-values: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
