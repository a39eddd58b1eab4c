//! The cache as the services see it: the store, the online policy, and the query over both.

use crate::kendall::MergeScratch;
use crate::policy::{CachedPolicy, NetworkKind};
use crate::query::{self, Answer, Query, QueryError, ONLINE_ID};
use crate::store::Store;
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
    config: CacheConfig,
    scratch: MergeScratch,
}

impl Cache {
    /// A cache over `store` whose online policy is of `kind` (untrained until parameters
    /// arrive).
    pub fn new(store: Store, kind: NetworkKind, config: CacheConfig) -> Result<Self, String> {
        Ok(Self {
            store,
            online: CachedPolicy::untrained(&kind)?,
            kind,
            config,
            scratch: MergeScratch::default(),
        })
    }

    /// Whether a stored policy is ranked in this cache's queries: same network type and the
    /// same state and action lengths as the online policy.
    pub fn comparable(&self, kind: &NetworkKind) -> bool {
        comparable(&self.kind, kind)
    }

    /// Answers a query: validated, then the online policy and every comparable stored policy
    /// ranked.
    pub fn query(&mut self, q: &Query) -> Result<Answer, QueryError> {
        let checked = q.check(&self.kind, self.config.max_candidates)?;
        let stored = self
            .store
            .policies()
            .iter()
            .filter(|(e, _)| comparable(&self.kind, &e.kind))
            .map(|(e, p)| (e.id, e.name.as_str(), p));
        let all = std::iter::once((ONLINE_ID, "online", &self.online)).chain(stored);
        query::rank(all, &checked, self.config.tie_penalty, &mut self.scratch)
    }
}

fn comparable(online: &NetworkKind, stored: &NetworkKind) -> bool {
    std::mem::discriminant(online) == std::mem::discriminant(stored)
        && online.state_dim() == stored.state_dim()
        && online.action_dim() == stored.action_dim()
}
