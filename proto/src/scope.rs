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

    /// The run's short name in iceoryx2's files: the id's first 8 characters and 8 hex digits
    /// of its FNV-1a hash. Why not the whole id: iceoryx2 makes each event listener a Unix socket
    /// at `<root><prefix><listener id><suffix>`, and a socket path holds at most 108 bytes; with
    /// the id in both the root and the prefix, every process of a run whose id had more than 23
    /// characters (the default `<name>-<time>` ids among them) failed to open its listeners.
    fn key(&self) -> String {
        let mut hash = 0xcbf2_9ce4_8422_2325u64;
        for b in self.run_id.bytes() {
            hash ^= u64::from(b);
            hash = hash.wrapping_mul(0x0100_0000_01b3);
        }
        let head: String = self.run_id.chars().take(8).collect();
        format!("{head}-{:08x}", hash as u32 ^ (hash >> 32) as u32)
    }

    /// File-name prefix of every shared-memory segment of this run.
    pub fn prefix(&self) -> String {
        format!("cash_{}_", self.key())
    }

    /// Root directory of this run's iceoryx2 service and node metadata.
    pub fn root(&self) -> PathBuf {
        Path::new(ROOT_BASE).join(self.key())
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
        for (a, b) in [("a", "ab"), ("tdmpc-walker2d-1", "tdmpc-walker2d-2")] {
            let (a, b) = (RunScope::new(a).unwrap(), RunScope::new(b).unwrap());
            assert_ne!(a.root(), b.root());
            assert!(!b.prefix().starts_with(&a.prefix()));
            assert!(!a.prefix().starts_with(&b.prefix()));
            assert!(a.iceoryx_config().is_ok());
        }
    }

    #[test]
    fn a_run_id_of_the_longest_length_opens_its_services() {
        use crate::services::{self, Sizing, TransitionsIn};
        // 64 characters, the longest id allowed (the default `<name>-<time>` ids run to 51).
        let scope = RunScope::new(&format!("tlong{}-{}", std::process::id(), "x".repeat(64))[..64])
            .unwrap();
        let node = services::node(&scope, "test").unwrap();
        let layout = crate::TransitionLayout {
            obs_dim: 3,
            act_dim: 1,
        };
        // A subscriber and the event listener beside it: the listener is a Unix socket, whose
        // path is what a long id used to overflow.
        let opened = TransitionsIn::open(&node, Sizing { actors: 1 }, layout);
        assert!(opened.is_ok(), "{:?}", opened.err());
        drop((opened, node));
        scope.remove_resources().unwrap();
        assert!(scope.leftovers().is_empty());
    }
}
