//! The per-run iceoryx2 namespace: a file-name prefix for shared memory and a root directory for
//! service metadata, both derived from the run id, so two runs on one machine never see each other
//! and a finished run's leftovers can be removed by name.

use std::path::{Path, PathBuf};

use iceoryx2::config::Config;
use iceoryx2::prelude::{FileName, SemanticString};

/// Directory under which every run keeps its iceoryx2 root.
const ROOT_BASE: &str = "/tmp/cash-rl/iox2";
/// Directory where iceoryx2 places shared-memory segments on Linux.
const SHM_DIR: &str = "/dev/shm";

/// The iceoryx2 namespace of one run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunScope {
    run_id: String,
}

impl RunScope {
    /// A scope for `run_id`, which may hold ASCII letters, digits, `-` and `_` (at most 64).
    pub fn new(run_id: &str) -> Result<Self, String> {
        let valid = !run_id.is_empty()
            && run_id.len() <= 64
            && run_id
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
        if !valid {
            return Err(format!(
                "run id {run_id:?} must be 1-64 ASCII letters, digits, '-' or '_'"
            ));
        }
        Ok(Self {
            run_id: run_id.to_owned(),
        })
    }

    /// The run id this scope was made from.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// File-name prefix of every shared-memory segment of this run.
    pub fn prefix(&self) -> String {
        format!("cash_{}_", self.run_id)
    }

    /// Root directory of this run's iceoryx2 service and node metadata.
    pub fn root(&self) -> PathBuf {
        Path::new(ROOT_BASE).join(&self.run_id)
    }

    /// The iceoryx2 configuration of this run.
    pub fn iceoryx_config(&self) -> Result<Config, String> {
        let mut config = Config::default();
        config.global.prefix = FileName::new(self.prefix().as_bytes())
            .map_err(|e| format!("iceoryx2 prefix for run {:?}: {e:?}", self.run_id))?;
        let mut root = self.root().to_string_lossy().into_owned();
        root.push('/');
        let root = iceoryx2::prelude::Path::new(root.as_bytes())
            .map_err(|e| format!("iceoryx2 root for run {:?}: {e:?}", self.run_id))?;
        config.global.set_root_path(&root);
        Ok(config)
    }

    /// Paths this run left in shared memory and in its root (empty after a clean stop).
    pub fn leftovers(&self) -> Vec<PathBuf> {
        let mut found = Vec::new();
        let prefix = self.prefix();
        if let Ok(entries) = std::fs::read_dir(SHM_DIR) {
            for entry in entries.flatten() {
                if entry.file_name().to_string_lossy().starts_with(&prefix) {
                    found.push(entry.path());
                }
            }
        }
        collect_files(&self.root(), &mut found);
        found
    }

    /// Removes every shared-memory segment and metadata file of this run. Call only when no
    /// process of the run is alive any more.
    pub fn remove_resources(&self) -> std::io::Result<usize> {
        let leftovers = self.leftovers();
        for path in &leftovers {
            match std::fs::remove_file(path) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(e),
            }
        }
        match std::fs::remove_dir_all(self.root()) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
        Ok(leftovers.len())
    }
}

fn collect_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            collect_files(&path, out);
        } else {
            out.push(path);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_ids_are_validated() {
        assert!(RunScope::new("sac-pendulum_1").is_ok());
        assert!(RunScope::new("").is_err());
        assert!(RunScope::new("a/b").is_err());
        assert!(RunScope::new(&"x".repeat(65)).is_err());
    }

    #[test]
    fn scopes_of_two_runs_do_not_overlap() {
        let a = RunScope::new("a").unwrap();
        let b = RunScope::new("ab").unwrap();
        assert_ne!(a.root(), b.root());
        assert!(!b.prefix().starts_with(&a.prefix()));
        assert!(a.iceoryx_config().is_ok());
    }
}
