//! `cash-cache`: the policy store from the command line (list, show, insert from a run's
//! checkpoint or copy from another store, remove), and queries to a running cache-server over
//! its HTTP API.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use cash::store::Store;
use clap::{Parser, Subcommand};

/// Manage a CASH policy store, or query a running cache-server.
#[derive(Parser)]
#[command(version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// What an adversarial copy negates.
#[derive(Clone, Copy, clap::ValueEnum)]
enum Negate {
    /// Every Q: it ranks in reverse and acts as the original.
    Q,
    /// π's mean: it acts against the original and ranks as it does.
    Actions,
}

#[derive(Subcommand)]
enum Command {
    /// Every stored policy, one line each.
    List {
        /// The store directory (a run's is runs/<run-id>/cache).
        #[arg(long)]
        dir: PathBuf,
    },
    /// One stored policy's metadata, as JSON.
    Show {
        /// The store directory.
        #[arg(long)]
        dir: PathBuf,
        /// The policy's id.
        id: u64,
    },
    /// Stores the policy of a TD-MPC run: its newest valid learner checkpoint (or --checkpoint),
    /// with the network shapes of the run's config.toml.
    Insert {
        /// The store directory.
        #[arg(long)]
        dir: PathBuf,
        /// The run directory (runs/<run-id>).
        #[arg(long)]
        run: PathBuf,
        /// A checkpoint file of that run instead of its newest.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Name of the policy.
        #[arg(long)]
        name: String,
        /// Task label (default: the run's env id).
        #[arg(long)]
        task: Option<String>,
    },
    /// Stores an adversarial copy of policy ID: by default with every Q negated (it acts as ID
    /// does and ranks every state's actions in reverse: the study's adversarial cache for the
    /// Kendall ranking); with `--negate actions`, π's mean negated (it acts against ID, its Q
    /// ranks as ID's: an adversary for `cash.selection = "return"`). Prints the new id.
    Adversary {
        /// The store directory.
        #[arg(long)]
        dir: PathBuf,
        /// The policy to copy.
        id: u64,
        /// Name of the copy.
        #[arg(long)]
        name: String,
        /// What to negate: `q` or `actions`.
        #[arg(long, value_enum, default_value = "q")]
        negate: Negate,
    },
    /// Copies policy ID of the store FROM into this one, with its name, task and source (a
    /// cache assembled from others' policies without their runs). Prints the new id.
    Copy {
        /// The store directory to copy into.
        #[arg(long)]
        dir: PathBuf,
        /// The store directory to copy from.
        #[arg(long)]
        from: PathBuf,
        /// The policy to copy.
        id: u64,
    },
    /// Removes a stored policy.
    Remove {
        /// The store directory.
        #[arg(long)]
        dir: PathBuf,
        /// The policy's id.
        id: u64,
    },
    /// Sends a query (JSON: {"state": [..], "candidates": [[..], ..], "estimates": [..]}; `-`
    /// for stdin) to a running cache-server and prints its answer.
    Query {
        /// The query file.
        file: PathBuf,
        /// The cache-server's HTTP address.
        #[arg(long, default_value = "http://127.0.0.1:7878")]
        url: String,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse().command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cash-cache: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn open(dir: &Path) -> anyhow::Result<Store> {
    let (store, skipped) = Store::open(dir)?;
    for s in skipped {
        eprintln!("cash-cache: warning: {s}");
    }
    Ok(store)
}

fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::List { dir } => {
            let store = open(&dir)?;
            println!(
                "{:>6}  {:<24} {:<20} {:<8} source",
                "id", "name", "task", "kind"
            );
            for e in store.entries() {
                let kind = serde_json::to_value(&e.kind)?["type"]
                    .as_str()
                    .unwrap_or("?")
                    .to_owned();
                println!(
                    "{:>6}  {:<24} {:<20} {:<8} {}",
                    e.id, e.name, e.task, kind, e.source
                );
            }
        }
        Command::Show { dir, id } => {
            let store = open(&dir)?;
            let (entry, _) = store.get(id)?;
            println!("{}", serde_json::to_string_pretty(entry)?);
        }
        Command::Insert {
            dir,
            run,
            checkpoint,
            name,
            task,
        } => {
            let mut store = open(&dir)?;
            let (id, skipped) =
                store.insert_from_run(&run, checkpoint.as_deref(), &name, task.as_deref())?;
            for s in skipped {
                eprintln!("cash-cache: warning: skipped {s}");
            }
            println!("{id}");
        }
        Command::Adversary {
            dir,
            id,
            name,
            negate,
        } => {
            let mut store = open(&dir)?;
            let (entry, policy) = store.get(id)?;
            let (tensors, what) = match negate {
                Negate::Q => (policy.q_negated_tensors(), "Q negated"),
                Negate::Actions => (policy.acts_negated_tensors(), "actions negated"),
            };
            let tensors = tensors.map_err(anyhow::Error::msg)?;
            let entry = cash::store::Entry {
                name,
                task: format!("{} ({what})", entry.task),
                source: format!("policy {id} of {}, {what}", dir.display()),
                ..entry.clone()
            };
            println!("{}", store.insert(entry, tensors)?);
        }
        Command::Copy { dir, from, id } => {
            let source = open(&from)?;
            let (entry, policy) = source.get(id)?;
            let tensors = policy.named_tensors().into_iter().collect();
            println!("{}", open(&dir)?.insert(entry.clone(), tensors)?);
        }
        Command::Remove { dir, id } => {
            let entry = open(&dir)?.remove(id)?;
            println!("removed {} ({})", entry.id, entry.name);
        }
        Command::Query { file, url } => {
            let body = if file.as_os_str() == "-" {
                std::io::read_to_string(std::io::stdin())?
            } else {
                std::fs::read_to_string(&file).with_context(|| file.display().to_string())?
            };
            let agent: ureq::Agent = ureq::Agent::config_builder()
                .http_status_as_error(false)
                .build()
                .into();
            let endpoint = format!("{}/v1/query", url.trim_end_matches('/'));
            let mut response = agent
                .post(&endpoint)
                .header("content-type", "application/json")
                .send(&body)
                .with_context(|| format!("{endpoint}: no cache-server answered"))?;
            let status = response.status();
            let text = response.body_mut().read_to_string()?;
            if !status.is_success() {
                anyhow::bail!("{endpoint}: {status}: {text}");
            }
            println!("{text}");
        }
    }
    Ok(())
}
