//! Networks of cash-rl on candle: layers initialised from a seeded generator (runs are
//! reproducible), a flat parameter layout with a hash (what the learner publishes and readers
//! load), Adam with inspectable state, and atomic checkpoints.

pub mod adam;
pub mod batch_renorm;
pub mod blas;
pub mod checkpoint;
pub mod ensemble;
pub mod flat;
pub mod fused;
pub mod layers;
pub mod loop_sac;
pub mod mlp;
pub mod sac;
pub mod tanh_gaussian;
pub mod tdmpc;
pub mod twohot;

pub use candle_core::{DType, Device, Tensor, Var, D};

/// Errors of this crate; candle's are wrapped with what was being done.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A tensor operation failed.
    #[error("{0}")]
    Candle(#[from] candle_core::Error),
    /// A flat parameter slice does not fit the layout.
    #[error("parameters: {0}")]
    Layout(String),
    /// A published parameter set's header does not fit the layout.
    #[error(transparent)]
    Protocol(#[from] cash_proto::ProtocolError),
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

/// A tensor of shape `dims` of standard normal draws from `rng` (row-major order), the noise of
/// every reparameterised sample in the project, so that a seed fixes it.
pub fn standard_normal(rng: &mut impl rand::Rng, dims: &[usize]) -> Result<Tensor> {
    use rand_distr::Distribution;
    let n = dims.iter().product();
    let eps: Vec<f32> = (0..n)
        .map(|_| rand_distr::StandardNormal.sample(rng))
        .collect();
    Ok(Tensor::from_vec(eps, dims, &Device::Cpu)?)
}

/// The value of a one-element tensor as f32.
pub fn scalar(t: &Tensor) -> Result<f32> {
    Ok(t.to_dtype(DType::F32)?.to_scalar::<f32>()?)
}
