//! Networks of cash-rl on candle: layers initialised from a seeded generator (runs are
//! reproducible), a flat parameter layout with a hash (what the learner publishes and readers
//! load), Adam with inspectable state, and atomic checkpoints.

pub mod adam;
pub mod checkpoint;
pub mod flat;
pub mod layers;
pub mod mlp;
pub mod sac;
pub mod tdmpc;
pub mod twohot;

pub use candle_core::{DType, Device, Tensor, Var};

/// Errors of this crate; candle's are wrapped with what was being done.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A tensor operation failed.
    #[error("{0}")]
    Candle(#[from] candle_core::Error),
    /// A flat parameter slice does not fit the layout.
    #[error("parameters: {0}")]
    Layout(String),
    /// A checkpoint could not be written or read.
    #[error("checkpoint {file}: {message}")]
    Checkpoint {
        /// The checkpoint file.
        file: String,
        /// What is wrong.
        message: String,
    },
}

/// Result of this crate.
pub type Result<T> = std::result::Result<T, ModelError>;
