//! The cache as the iceoryx2 loop and the HTTP server share it.

use std::sync::{Arc, Mutex};

use cash::cache::Cache;

/// The cache shared by the iceoryx2 loop and the HTTP server.
pub type SharedCache = Arc<Mutex<Cache>>;

/// The cache, even if a thread panicked while holding it (the cache is never left half
/// updated: every mutation replaces whole values).
pub fn lock(shared: &SharedCache) -> std::sync::MutexGuard<'_, Cache> {
    shared
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The cache with its store current: locked, then the store reopened if another process
/// changed it (what reopening skipped is logged; on an error the loaded policies are kept).
pub fn lock_current(shared: &SharedCache) -> std::sync::MutexGuard<'_, Cache> {
    let mut cache = lock(shared);
    match cache.refresh() {
        Ok(skipped) => {
            for s in skipped {
                tracing::warn!("{s}");
            }
        }
        Err(e) => {
            tracing::error!(error = %e, "store not reloaded; serving the policies loaded before")
        }
    }
    cache
}
