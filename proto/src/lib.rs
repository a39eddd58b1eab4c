//! Wire protocol of a cash-rl run: the run configuration, the message layouts, and the one place
//! that owns every iceoryx2 service's settings.
//!
//! Every process of a run opens its services through [`services`], so two processes can never
//! disagree on a service's quality-of-service settings, and every message header carries a layout
//! version and the dimensions it was written with, so a mismatched peer is refused with a clear
//! error instead of being misread.

pub mod config;
pub mod messages;
pub mod process;
pub mod scope;
pub mod services;

pub use config::{ConfigError, RunConfig};
pub use messages::{
    check_finite, MetricKind, MetricsSample, ParamsHeader, ProtocolError, RecordTags,
    TransitionHeader, TransitionLayout, LAYOUT_VERSION, TRAIN_VALUES,
};
pub use scope::RunScope;
