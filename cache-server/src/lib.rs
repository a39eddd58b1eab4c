//! The policy cache service of CASH: stored policies ranked by Kendall tau distance against a
//! state's rollout estimates.

pub mod cache;
pub mod horizons;
pub mod http;
pub mod kendall;
pub mod policy;
pub mod query;
pub mod service;
pub mod store;
pub mod study;

pub use cash_proto::config::CacheConfig;
