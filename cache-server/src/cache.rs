//! The cache as the services see it: the store, the online policy, and the query over both.

use std::time::SystemTime;

use crate::kendall::MergeScratch;
use crate::policy::{CachedPolicy, NetworkKind};
use crate::query::{self, Answer, Checked, Query, QueryError, ONLINE_ID};
use crate::store::{Store, StoreError};
use crate::CacheConfig;

/// The store and the online policy of one run.
#[derive(Debug)]
pub struct Cache {
    /// The stored policies.
    pub store: Store,
    /// The run's own policy (its parameters arrive on the params service).
    pub online: CachedPolicy,
    /// The network kind of the online policy; stored policies of other shapes are not ranked.
    pub kind: NetworkKind,
    /// Version of the online parameters (0: none yet).
    pub params_version: u64,
    config: CacheConfig,
    scratch: MergeScratch,
    /// When the store's index last changed as this cache loaded it.
    index_changed: Option<SystemTime>,
}

impl Cache {
    /// A cache over `store` whose online policy is of `kind` (untrained until parameters
    /// arrive).
    pub fn new(store: Store, kind: NetworkKind, config: CacheConfig) -> Result<Self, String> {
        Ok(Self {
            index_changed: store.index_changed(),
            store,
            online: CachedPolicy::untrained(&kind)?,
            kind,
            params_version: 0,
            config,
            scratch: MergeScratch::default(),
        })
    }

    /// Reopens the store if its index changed on disk since it was loaded (another process,
    /// such as `cash-cache insert`, wrote it). Returns what reopening skipped; on an error the
    /// store in use is kept.
    pub fn refresh(&mut self) -> Result<Vec<StoreError>, StoreError> {
        let now = self.store.index_changed();
        if now == self.index_changed {
            return Ok(Vec::new());
        }
        let (store, skipped) = Store::open(self.store.dir())?;
        self.store = store;
        self.index_changed = now;
        Ok(skipped)
    }

    /// Answers a query: validated, then the online policy and every comparable stored policy
    /// ranked.
    pub fn query(&mut self, q: &Query) -> Result<Answer, QueryError> {
        let checked = q.check(&self.kind, self.config.max_candidates)?;
        self.rank(&checked)
    }

    /// Ranks the online policy and every comparable stored policy for a checked query.
    pub fn rank(&mut self, checked: &Checked<'_>) -> Result<Answer, QueryError> {
        let stored = self
            .store
            .policies()
            .iter()
            .filter(|(e, _)| comparable(&self.kind, &e.kind))
            .map(|(e, p)| (e.id, e.name.as_str(), p));
        let all = std::iter::once((ONLINE_ID, "online", &self.online)).chain(stored);
        query::rank(all, checked, self.config.tie_penalty, &mut self.scratch)
    }
}

/// Whether a stored policy is ranked in this cache's queries: same network type and the same
/// state and action lengths as the online policy.
fn comparable(online: &NetworkKind, stored: &NetworkKind) -> bool {
    std::mem::discriminant(online) == std::mem::discriminant(stored)
        && online.state_dim() == stored.state_dim()
        && online.action_dim() == stored.action_dim()
}
