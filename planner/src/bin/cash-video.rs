//! `cash-video RUN_DIR`: a video of the run's policy (see `cash_planner::video`).

use std::path::PathBuf;

use cash_planner::rollout::RolloutArgs;
use clap::Parser;

/// Rolls out a run's policy as its evaluations do and writes a video of it.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    rollout: RolloutArgs,
    /// Episodes to record, one after the other.
    #[arg(long, default_value_t = 1)]
    episodes: u32,
    /// Output file, .mp4 (H.264) or .gif; RUN_DIR/videos/<checkpoint>.mp4 by default.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Frame width in pixels (at most 640).
    #[arg(long, default_value_t = 480)]
    width: usize,
    /// Frame height in pixels (at most 480).
    #[arg(long, default_value_t = 360)]
    height: usize,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let options = cash_planner::video::VideoOptions {
        rollout: args.rollout,
        episodes: args.episodes,
        out: args.out,
        size: (args.width, args.height),
    };
    match cash_planner::video::record(&options) {
        Ok(s) => {
            let returns: Vec<String> = s.returns.iter().map(|r| format!("{r:.1}")).collect();
            println!(
                "wrote {}: {} frames at {} fps, returns {}",
                s.out.display(),
                s.frames,
                s.fps,
                returns.join(", ")
            );
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("cash-video: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
