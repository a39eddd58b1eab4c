//! The policy cache service of CASH: stored policies ranked by Kendall tau distance against a
//! state's rollout estimates.

pub mod kendall;

pub use cash_proto::config::CacheConfig;
