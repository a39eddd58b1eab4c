//! CASH (policy caching with Kendall-tau ranking) as a library, shared by the processes that use
//! it: the actor's CASH mode decides with it, the cache-server serves it over iceoryx2 and HTTP,
//! and the study tools read its decision logs. No process crate holds any of it.
//!
//! - [`kendall`]: Kendall tau distances between rankings, in O(K log K);
//! - [`policy`]: a cached policy (its network kind, its Q over a state's candidates);
//! - [`store`]: the policy store on disk, written atomically and checked on open;
//! - [`query`]: the ranking of stored policies and the online one against rollout estimates;
//! - [`cache`]: the store, the online policy and the query over both;
//! - [`horizons`]: the paper's rollout horizon n* (Lemma 1) and trust horizon m (Lemma 3);
//! - [`decision_log`]: the columns of the actor's per-decision CSV.

pub mod cache;
pub mod decision_log;
pub mod horizons;
pub mod kendall;
pub mod policy;
pub mod query;
pub mod store;

pub use cash_proto::config::CacheConfig;
