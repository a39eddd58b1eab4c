//! The run directory: `runs/<run-id>/` with the resolved config, logs, metrics and checkpoints.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use cash_proto::RunConfig;

/// Paths of one run.
#[derive(Debug, Clone)]
pub struct RunDir {
    /// The run id (also its iceoryx2 namespace).
    pub id: String,
    /// `runs/<run-id>/`.
    pub root: PathBuf,
    /// Whether the directory held a run already: the learner resumes it, and its actors wait
    /// for the learner to say where they stand.
    pub resumed: bool,
}

impl RunDir {
    /// Creates `runs_dir/<id>/` with its `logs/` and `checkpoints/` and writes the resolved config.
    /// An existing run directory is reused (the learner then resumes from its checkpoints and
    /// replay log) only for the same config: another one is refused, naming the first field that
    /// differs (`[supervisor]` may change).
    pub fn create(runs_dir: &Path, id: &str, config: &RunConfig) -> anyhow::Result<Self> {
        let root = runs_dir.join(id);
        let existing = root.join("config.toml");
        let resumed = existing.is_file();
        if resumed {
            let before = RunConfig::load(&existing)?;
            if let Some((field, was, now)) = before.first_difference(config) {
                anyhow::bail!(
                    "run {id} exists with another config: `{field}` is {was} in {} and {now} \
                     in this one; resume it with its own config (or the same --seed), or start \
                     a new run id",
                    existing.display()
                );
            }
        }
        for dir in [root.join("logs"), root.join("checkpoints")] {
            std::fs::create_dir_all(&dir)
                .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", dir.display()))?;
        }
        let dir = Self {
            id: id.to_owned(),
            root,
            resumed,
        };
        let path = dir.config();
        std::fs::write(&path, config.to_toml())
            .map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", path.display()))?;
        Ok(dir)
    }

    /// A fresh run id: the run's name and the start time in seconds since the epoch.
    pub fn new_id(name: &str) -> String {
        let secs = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        let clean: String = name
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .take(40)
            .collect();
        format!("{clean}-{secs}")
    }

    /// The resolved config every process reads.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.toml")
    }
    /// JSON-lines log of process `name`.
    pub fn log(&self, name: &str) -> PathBuf {
        self.root.join("logs").join(format!("{name}.jsonl"))
    }
    /// Captured stderr of process `name` (panics and messages printed before logging starts).
    pub fn stderr(&self, name: &str) -> PathBuf {
        self.root.join("logs").join(format!("{name}.stderr"))
    }
    /// The metrics table.
    pub fn metrics_csv(&self) -> PathBuf {
        self.root.join("metrics.csv")
    }
    /// TensorBoard's event files (`supervisor.tensorboard`).
    pub fn tensorboard(&self) -> PathBuf {
        self.root.join("tb")
    }
    /// The learning curves.
    pub fn curves_png(&self) -> PathBuf {
        self.root.join("curves.png")
    }
    /// Checkpoints of the learner.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }
    /// Written when the run finished (not when it was stopped): what it reached.
    pub fn finished_json(&self) -> PathBuf {
        self.root.join("finished.json")
    }
    /// The live process table (`{"learner": pid, "actor-0": pid, …}`), rewritten at each start.
    pub fn processes_json(&self) -> PathBuf {
        self.root.join("processes.json")
    }
}
