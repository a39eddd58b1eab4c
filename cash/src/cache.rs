//! The cache as the services see it: the store, the online policy, and the query over both.

use crate::kendall::MergeScratch;
use crate::policy::{CachedPolicy, NetworkKind};
use crate::query::{self, Answer, Checked, Query, QueryError, ONLINE_ID};
use crate::store::{Store, StoreError};
use crate::CacheConfig;
use cash_proto::ParamsHeader;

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
    /// Whether the online policy holds parameters: until it does, its Q is an untrained
    /// network's, and it is left out of every ranking (see [`Self::load_online`]).
    pub online_loaded: bool,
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
            params_version: 0,
            online_loaded: false,
            config,
            scratch: MergeScratch::default(),
        })
    }

    /// Reopens the store if another process changed it ([`Store::reopen_if_changed`]).
    pub fn refresh(&mut self) -> Result<Vec<StoreError>, StoreError> {
        self.store.reopen_if_changed()
    }

    /// Loads the online policy's published parameters; from now on it ranks.
    pub fn load_online(&mut self, header: &ParamsHeader, values: &[f32]) -> Result<(), String> {
        self.online.load_published(header, values)?;
        self.params_version = header.version;
        self.online_loaded = true;
        Ok(())
    }

    /// Answers a query: validated, then the online policy (once it has parameters) and every
    /// comparable stored policy ranked.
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
            .filter(|(e, _)| self.kind.comparable(&e.kind))
            .map(|(e, p)| (e.id, e.name.as_str(), p));
        let online = self
            .online_loaded
            .then_some((ONLINE_ID, "online", &self.online));
        query::rank(
            online.into_iter().chain(stored),
            checked,
            query::RankSettings::of(&self.config),
            &mut self.scratch,
        )
    }
}
