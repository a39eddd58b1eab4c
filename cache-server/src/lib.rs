//! The `cash-cache-server` process: the run's policy store and online policy (the `cash`
//! library's [`cash::cache::Cache`]), served to the actors over iceoryx2 ([`service`]) and to
//! other tools over HTTP ([`http`]), both on one cache ([`shared`]).

pub mod http;
pub mod service;
pub mod shared;

pub use cash_proto::config::CacheConfig;
