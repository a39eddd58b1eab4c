//! The cache query service's messages (actors → cache-server → actors).
//!
//! A query's slice is `[f64]`: the state, then K candidate actions (`K × act_dim`), then their K
//! rollout estimates Q̂ (f64 because ranking close returns must not lose their order to
//! rounding). An answer's slice is the ranking, closest policy first.

use iceoryx2::prelude::ZeroCopySend;

use super::{expect, expect_request, ProtocolError};

/// Header of a cache query.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct CacheQueryHeader {
    /// [`LAYOUT_VERSION`] of the writer.
    pub layout_version: u32,
    /// State length; the slice starts with the state.
    pub state_dim: u32,
    /// Action length.
    pub act_dim: u32,
    /// Candidate actions K.
    pub candidates: u32,
    /// Asking actor.
    pub actor: u32,
}

impl CacheQueryHeader {
    /// The slice length this header announces.
    pub fn slice_len(&self) -> u64 {
        let k = u64::from(self.candidates);
        u64::from(self.state_dim) + k * u64::from(self.act_dim) + k
    }

    /// Checks the header against the server's state and action lengths, its candidate limit and
    /// the slice it came with.
    pub fn validate(
        &self,
        state_dim: usize,
        act_dim: usize,
        max_candidates: usize,
        slice_len: usize,
    ) -> Result<(), ProtocolError> {
        const S: &str = "cache query";
        expect_request(S, self.layout_version, self.actor)?;
        expect(S, "state_dim", state_dim as u64, self.state_dim.into())?;
        expect(S, "act_dim", act_dim as u64, self.act_dim.into())?;
        expect(
            S,
            "candidates (2 to cache.max_candidates)",
            1,
            u64::from((2..=max_candidates).contains(&(self.candidates as usize))),
        )?;
        expect(
            S,
            "state + K × (act_dim + 1) (slice length)",
            slice_len as u64,
            self.slice_len(),
        )
    }
}

/// Header of a cache answer.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct CacheAnswerHeader {
    /// [`LAYOUT_VERSION`] of the writer.
    pub layout_version: u32,
    /// 0: the slice holds the ranking; otherwise a [`CacheRefusal`] code and an empty slice.
    pub status: u32,
    /// Id of the chosen (closest) policy; 0 is the online policy.
    pub chosen: u64,
    /// Runner-up's distance minus the chosen one's.
    pub gap: f64,
    /// Version of the online policy's parameters that ranked (0: none received yet).
    pub params_version: u64,
}

/// One policy's place in an answer.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct CacheRanked {
    /// Store id (0: the online policy).
    pub id: u64,
    /// Kendall tau distance to the estimates.
    pub distance: f64,
    /// Mean |Q̂ − Q_c| over the candidates.
    pub epsilon: f64,
}

/// Why the cache-server refused a query (a [`CacheAnswerHeader::status`]); the server logs the
/// details.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum CacheRefusal {
    /// The header did not fit the server's shapes or the slice.
    BadHeader = 1,
    /// The state is not finite or not a valid index.
    InvalidState = 2,
    /// A candidate action is not finite or not a valid index.
    InvalidCandidates = 3,
    /// An estimate is not finite.
    InvalidEstimates = 4,
    /// A cached network failed to evaluate.
    Evaluation = 5,
}

impl CacheRefusal {
    /// The refusal a status code stands for (`None` for 0 or an unknown code).
    pub fn from_status(status: u32) -> Option<Self> {
        [
            Self::BadHeader,
            Self::InvalidState,
            Self::InvalidCandidates,
            Self::InvalidEstimates,
            Self::Evaluation,
        ]
        .into_iter()
        .find(|r| *r as u32 == status)
    }
}
