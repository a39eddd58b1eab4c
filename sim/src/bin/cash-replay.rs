//! `cash-replay`: replays initial states and actions (JSON, see `cash_sim::replay`) on our
//! environments and writes the observations, rewards and flags they produce as JSON.

use std::io::{Read, Write};

use anyhow::Context;
use clap::Parser;

/// Largest input read, so that a wrong file fails fast instead of filling the memory.
const MAX_INPUT_BYTES: u64 = 1 << 30;

/// Replays initial states and actions on cash-rl's environments.
#[derive(Parser)]
#[command(version, about)]
struct Args {
    /// Input JSON (`-` for stdin): {"env": ID, "action_repeat": 1, "episodes": [{"initial":
    /// {"qpos": [..], "qvel": [..]}, "actions": [[..], ..]}]}.
    input: String,
    /// Where to write the output JSON (default stdout).
    #[arg(long)]
    output: Option<String>,
}

fn main() -> std::process::ExitCode {
    match run(Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cash-replay: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    let mut text = String::new();
    let read = if args.input == "-" {
        std::io::stdin()
            .take(MAX_INPUT_BYTES + 1)
            .read_to_string(&mut text)
    } else {
        std::fs::File::open(&args.input)
            .with_context(|| format!("opening {}", args.input))?
            .take(MAX_INPUT_BYTES + 1)
            .read_to_string(&mut text)
    }
    .with_context(|| format!("reading {}", args.input))?;
    anyhow::ensure!(
        read as u64 <= MAX_INPUT_BYTES,
        "{}: larger than {} bytes",
        args.input,
        MAX_INPUT_BYTES
    );
    let input: cash_sim::replay::ReplayInput = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a replay input", args.input))?;
    let output = cash_sim::replay::replay(&input).map_err(anyhow::Error::msg)?;
    let json = serde_json::to_string(&output)?;
    match &args.output {
        Some(path) => {
            std::fs::write(path, json + "\n").with_context(|| format!("writing {path}"))?
        }
        None => writeln!(std::io::stdout().lock(), "{json}")?,
    }
    let failed: Vec<String> = output
        .episodes
        .iter()
        .enumerate()
        .filter_map(|(i, e)| e.error.as_ref().map(|err| format!("episode {i}: {err}")))
        .collect();
    anyhow::ensure!(failed.is_empty(), "{}", failed.join("\n"));
    Ok(())
}
