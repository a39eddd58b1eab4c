//! The policy store: one directory holding `index.json` (every entry's metadata) and one
//! safetensors file per policy (`policy-<id>.safetensors`, written by the checkpoint module, so
//! with its checksum).
//!
//! Every write is atomic (temporary file, fsync, rename): a process killed mid-insert leaves the
//! store as it was before, at worst with a parameter file that no index entry names, which
//! [`Store::open`] reports and ignores. On opening, an entry whose file is missing, damaged or of
//! the wrong shape is reported and skipped, never served.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use cash_model::checkpoint;
use cash_model::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::policy::{CachedPolicy, NetworkKind};

/// Metadata of one stored policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Entry {
    /// Unique within the store; 0 is reserved for the online policy of a query.
    pub id: u64,
    /// Human-readable name (need not be unique).
    pub name: String,
    /// The task it was trained on, e.g. `dmc-walker-walk`.
    pub task: String,
    /// When it was inserted, seconds since the Unix epoch.
    pub created_unix_s: u64,
    /// Where it came from (a run id or a file), free text.
    pub source: String,
    /// Its network and shapes.
    pub kind: NetworkKind,
    /// Hash of its flat parameter layout (the learner's, so a mismatch is caught on insert).
    pub layout_hash: u64,
}

impl Entry {
    /// An entry to insert, created now (the store assigns its id): `name`, trained on `task`,
    /// from `source`, a network of `kind` whose flat layout hashes to `layout_hash`.
    pub fn new(name: &str, task: &str, source: &str, kind: NetworkKind, layout_hash: u64) -> Self {
        Self {
            id: 0,
            name: name.to_owned(),
            task: task.to_owned(),
            created_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            source: source.to_owned(),
            kind,
            layout_hash,
        }
    }
}

/// The index file's content.
#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Index {
    format: String,
    entries: Vec<Entry>,
}

const INDEX_FORMAT: &str = "cash-rl-policy-cache-1";

/// What went wrong with the store, naming the file or entry.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The directory or index cannot be read or written.
    #[error("{path}: {message}")]
    Io {
        /// The file or directory.
        path: String,
        /// What failed.
        message: String,
    },
    /// An entry was skipped when the store was opened.
    #[error("entry {id} ({name}) skipped: {message}")]
    Skipped {
        /// Its id.
        id: u64,
        /// Its name.
        name: String,
        /// Why.
        message: String,
    },
    /// A parameter file that no entry names (an insert interrupted before its index write).
    #[error("{path}: not in the index (an interrupted insert?); ignored")]
    Orphan {
        /// The file.
        path: String,
    },
    /// No entry has this id.
    #[error("no stored policy has id {0}")]
    UnknownId(u64),
    /// The parameters do not fit the entry.
    #[error("policy {name}: {message}")]
    Invalid {
        /// The entry's name.
        name: String,
        /// What is wrong.
        message: String,
    },
}

/// The entries the index in `dir` lists, their networks neither loaded nor checked (what a tool
/// that only names them needs; [`Store::open`] serves only those that load).
pub fn listed_entries(dir: &Path) -> Result<Vec<Entry>, StoreError> {
    Ok(read_index(dir)?.entries)
}

/// The index in `dir` (empty when there is none yet).
fn read_index(dir: &Path) -> Result<Index, StoreError> {
    let index_path = dir.join("index.json");
    match std::fs::read(&index_path) {
        Ok(bytes) => {
            let index: Index = serde_json::from_slice(&bytes).map_err(|e| StoreError::Io {
                path: index_path.display().to_string(),
                message: format!("corrupt index: {e}"),
            })?;
            if index.format != INDEX_FORMAT {
                return Err(StoreError::Io {
                    path: index_path.display().to_string(),
                    message: format!("format {:?}, expected {INDEX_FORMAT:?}", index.format),
                });
            }
            Ok(index)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Index::default()),
        Err(e) => Err(io(&index_path, e)),
    }
}

/// When the index file in `dir` was last modified (`None`: no index yet).
fn index_modified(dir: &Path) -> Option<std::time::SystemTime> {
    std::fs::metadata(dir.join("index.json"))
        .and_then(|m| m.modified())
        .ok()
}

/// The store, open: its entries and their networks, loaded and verified.
#[derive(Debug)]
pub struct Store {
    dir: PathBuf,
    entries: Vec<(Entry, CachedPolicy)>,
    /// When the index last changed as this store read it.
    index_changed: Option<std::time::SystemTime>,
}

impl Store {
    /// Opens (creating it if needed) the store in `dir`. Entries that cannot be served are
    /// skipped and returned as errors beside the store.
    pub fn open(dir: &Path) -> Result<(Self, Vec<StoreError>), StoreError> {
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        // Taken before the read: a write during it shows as a change at the next check.
        let index_changed = index_modified(dir);
        let index = read_index(dir)?;
        // Every file the index names, served or skipped; any other policy file is an orphan.
        let named: std::collections::HashSet<PathBuf> =
            index.entries.iter().map(|e| file_of(dir, e.id)).collect();
        let mut skipped = Vec::new();
        let mut entries = Vec::new();
        for entry in index.entries {
            match load_entry(dir, &entry) {
                Ok(policy) => entries.push((entry, policy)),
                Err(message) => skipped.push(StoreError::Skipped {
                    id: entry.id,
                    name: entry.name.clone(),
                    message,
                }),
            }
        }
        for file in std::fs::read_dir(dir).map_err(|e| io(dir, e))?.flatten() {
            let path = file.path();
            let is_policy = path
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("policy-") && n.ends_with(".safetensors"));
            if is_policy && !named.contains(&path) {
                skipped.push(StoreError::Orphan {
                    path: path.display().to_string(),
                });
            }
        }
        let store = Self {
            dir: dir.to_owned(),
            entries,
            index_changed,
        };
        Ok((store, skipped))
    }

    /// The store's directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Reopens the store if its index changed on disk since it was read (another process, such
    /// as `cash-cache insert`, wrote it). Returns what reopening skipped; on an error the store
    /// in use is kept.
    pub fn reopen_if_changed(&mut self) -> Result<Vec<StoreError>, StoreError> {
        if index_modified(&self.dir) == self.index_changed {
            return Ok(Vec::new());
        }
        let (store, skipped) = Store::open(&self.dir)?;
        *self = store;
        Ok(skipped)
    }

    /// The entries served, in id order.
    pub fn entries(&self) -> impl Iterator<Item = &Entry> {
        self.entries.iter().map(|(e, _)| e)
    }

    /// The entries with their networks.
    pub fn policies(&self) -> &[(Entry, CachedPolicy)] {
        &self.entries
    }

    /// Stores the policy of a TD-MPC run (directory `run`): `checkpoint`, or its newest valid
    /// learner checkpoint, with the network shapes of the run's config.toml, as `name` with
    /// `task` (default: the run's env id). Returns the id and the checkpoints skipped as
    /// damaged on the way to the newest valid one.
    pub fn insert_from_run(
        &mut self,
        run: &Path,
        checkpoint: Option<&Path>,
        name: &str,
        task: Option<&str>,
    ) -> anyhow::Result<(u64, Vec<String>)> {
        use anyhow::Context;
        let config_path = run.join("config.toml");
        let config = cash_proto::RunConfig::load(&config_path)?;
        let kind = crate::policy::online_kind(&config)
            .with_context(|| config_path.display().to_string())?;
        let (_, loaded, skipped) = cash_model::checkpoint::of_run(run, checkpoint)?;
        let skipped = skipped.iter().map(ToString::to_string).collect();
        let layout_hash = CachedPolicy::layout_hash(&kind).map_err(anyhow::Error::msg)?;
        let source = checkpoint.unwrap_or(run).display().to_string();
        let entry = Entry::new(
            name,
            task.unwrap_or(config.env.id.name()),
            &source,
            kind,
            layout_hash,
        );
        let id = self.insert(entry, loaded.tensors.into_iter().collect())?;
        Ok((id, skipped))
    }

    /// The entry and network of `id`.
    pub fn get(&self, id: u64) -> Result<&(Entry, CachedPolicy), StoreError> {
        self.entries
            .iter()
            .find(|(e, _)| e.id == id)
            .ok_or(StoreError::UnknownId(id))
    }

    /// Stores a policy: `entry` (its `id` is assigned here) with `tensors` (by name, the
    /// network's own names). Refused, with the store unchanged, when the tensors do not build
    /// the entry's network or are not finite. Only the network's own tensors are written: what
    /// else `tensors` holds (a learner checkpoint's optimiser moments, more than half of a
    /// TD-MPC checkpoint) is not a policy's. Returns the id.
    pub fn insert(
        &mut self,
        mut entry: Entry,
        tensors: HashMap<String, Tensor>,
    ) -> Result<u64, StoreError> {
        let invalid = |message: String| StoreError::Invalid {
            name: entry.name.clone(),
            message,
        };
        let policy =
            CachedPolicy::build(&entry.kind, entry.layout_hash, &tensors).map_err(invalid)?;
        entry.id = self.next_id();
        let path = file_of(&self.dir, entry.id);
        let mut named = policy.named_tensors();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        checkpoint::save(&path, &named, &serde_json::json!({ "id": entry.id })).map_err(|e| {
            StoreError::Io {
                path: path.display().to_string(),
                message: e.to_string(),
            }
        })?;
        self.entries.push((entry.clone(), policy));
        if let Err(e) = self.write_index() {
            self.entries.pop();
            let _ = std::fs::remove_file(&path);
            return Err(e);
        }
        Ok(entry.id)
    }

    /// Removes `id`: from the index first (atomically), then its file.
    pub fn remove(&mut self, id: u64) -> Result<Entry, StoreError> {
        let at = self
            .entries
            .iter()
            .position(|(e, _)| e.id == id)
            .ok_or(StoreError::UnknownId(id))?;
        let removed = self.entries.remove(at);
        if let Err(e) = self.write_index() {
            self.entries.insert(at, removed);
            return Err(e);
        }
        let path = file_of(&self.dir, id);
        std::fs::remove_file(&path).map_err(|e| io(&path, e))?;
        Ok(removed.0)
    }

    fn next_id(&self) -> u64 {
        self.entries.iter().map(|(e, _)| e.id).max().unwrap_or(0) + 1
    }

    fn write_index(&self) -> Result<(), StoreError> {
        let index = Index {
            format: INDEX_FORMAT.into(),
            entries: self.entries.iter().map(|(e, _)| e.clone()).collect(),
        };
        let path = self.dir.join("index.json");
        let mut bytes = serde_json::to_vec_pretty(&index).expect("the index serialises");
        bytes.push(b'\n');
        cash_proto::process::write_atomically(&path, &bytes).map_err(|e| io(&path, e))
    }
}

fn file_of(dir: &Path, id: u64) -> PathBuf {
    dir.join(format!("policy-{id:010}.safetensors"))
}

fn io(path: &Path, e: std::io::Error) -> StoreError {
    StoreError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Loads and verifies one entry's file.
fn load_entry(dir: &Path, entry: &Entry) -> Result<CachedPolicy, String> {
    let path = file_of(dir, entry.id);
    let loaded = checkpoint::load(&path).map_err(|e| e.to_string())?;
    if loaded.counters["id"] != entry.id {
        return Err(format!(
            "{} belongs to entry {}, not {}",
            path.display(),
            loaded.counters["id"],
            entry.id
        ));
    }
    let tensors = loaded
        .tensors
        .into_iter()
        .map(|(n, t)| Ok((n, t.to_device(&Device::Cpu).map_err(|e| e.to_string())?)))
        .collect::<Result<HashMap<_, _>, String>>()?;
    CachedPolicy::build(&entry.kind, entry.layout_hash, &tensors)
}

/// The store directory of a run: `cache.dir`, relative to the run directory unless absolute.
pub fn store_dir(config: &cash_proto::RunConfig, run_dir: &Path) -> PathBuf {
    run_dir.join(&config.cache.dir)
}
