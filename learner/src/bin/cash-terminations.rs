//! `cash-terminations RUN_DIR`: an episodic TD-MPC model's termination head against its run's
//! replay (see `cash_learner::terminations`).

use clap::Parser;

fn main() -> std::process::ExitCode {
    let args = cash_learner::terminations::TerminationArgs::parse();
    match cash_learner::terminations::measure(&args) {
        Ok(report) => {
            print!("{}", report.markdown());
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("cash-terminations: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
