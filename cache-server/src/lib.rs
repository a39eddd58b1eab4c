//! The policy cache service of CASH (Kendall-tau ranking of stored policies).
//!
//! Only its settings exist so far, in the run config's `[cache]` section; the service itself
//! comes with the CASH issue. Nothing here pretends to rank.

pub use cash_proto::config::CacheConfig;
