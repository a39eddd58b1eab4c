//! `cash-video RUN_DIR`: a video of the run's policy (see `cash_planner::video`).

use std::path::PathBuf;

use clap::Parser;

/// Rolls out a run's policy as its evaluations do and writes a video of it.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The run directory (runs/<run-id>).
    run_dir: PathBuf,
    /// A checkpoint file of the run; its newest valid one by default.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Episodes to record, one after the other.
    #[arg(long, default_value_t = 1)]
    episodes: u32,
    /// Most env steps per episode (the task's limit by default).
    #[arg(long)]
    max_steps: Option<u32>,
    /// Output file, .mp4 (H.264) or .gif; RUN_DIR/videos/<checkpoint>.mp4 by default.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Frame width in pixels (at most 640).
    #[arg(long, default_value_t = 480)]
    width: usize,
    /// Frame height in pixels (at most 480).
    #[arg(long, default_value_t = 360)]
    height: usize,
    /// Seed of the first episode's initial state.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let options = cash_planner::video::VideoOptions {
        run_dir: args.run_dir,
        checkpoint: args.checkpoint,
        episodes: args.episodes,
        max_steps: args.max_steps,
        out: args.out,
        size: (args.width, args.height),
        seed: args.seed,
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
