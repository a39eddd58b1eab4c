//! `cash-cache`: the policy store from the command line (list, show, insert from a run's
//! checkpoint, remove), and queries to a running cache-server over its HTTP API.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use cash_cache_server::policy::CachedPolicy;
use cash_cache_server::service::online_kind;
use cash_cache_server::store::{Entry, Store};
use cash_model::checkpoint;
use cash_proto::RunConfig;
use clap::{Parser, Subcommand};

/// Manage a CASH policy store, or query a running cache-server.
#[derive(Parser)]
#[command(version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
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
            checkpoint: file,
            name,
            task,
        } => {
            let config_path = run.join("config.toml");
            let config = RunConfig::load(&config_path)?;
            let kind = online_kind(&config).with_context(|| config_path.display().to_string())?;
            let loaded = match &file {
                Some(f) => checkpoint::load(f)?,
                None => {
                    let ckpt_dir = run.join("checkpoints");
                    let (found, skipped) = checkpoint::latest_valid(&ckpt_dir, "learner");
                    for s in skipped {
                        eprintln!("cash-cache: warning: skipped {s}");
                    }
                    found.map(|(_, c)| c).with_context(|| {
                        format!("{}: no valid learner checkpoint", ckpt_dir.display())
                    })?
                }
            };
            let layout_hash = CachedPolicy::untrained(&kind)
                .map_err(anyhow::Error::msg)?
                .layout()
                .hash();
            let entry = Entry {
                id: 0,
                name,
                task: task.unwrap_or_else(|| config_id(&config)),
                created_unix_s: std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_secs()),
                source: file.as_deref().unwrap_or(&run).display().to_string(),
                kind,
                layout_hash,
            };
            let tensors: HashMap<_, _> = loaded.tensors.into_iter().collect();
            let id = open(&dir)?.insert(entry, tensors)?;
            println!("{id}");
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

/// The env id as the config writes it.
fn config_id(config: &RunConfig) -> String {
    serde_json::to_value(config.env.id)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_default()
}
