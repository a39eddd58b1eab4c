//! Message layouts shared by every process of a run.
//!
//! Data travels as `[f32]` slices with a fixed-size `#[repr(C)]` user header. The header carries
//! [`LAYOUT_VERSION`] and the dimensions the writer used; readers check both with the `validate`
//! methods and refuse a mismatched peer with a [`ProtocolError`] that names the field.

use iceoryx2::prelude::ZeroCopySend;

/// Version of every layout in this module; bump it whenever one of them changes (4: a
/// transition's action is in [-1, 1], as decided, not in the environment's bounds; 5: a
/// transition says whether a cached policy chose its action; 6: a plan request says what it is for,
/// [`PlanPurpose`], where it said only whether to explore).
pub const LAYOUT_VERSION: u32 = 6;

/// Most actors a run may have (the params header counts env steps per actor).
pub const MAX_ACTORS: usize = 32;

/// Why a message was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    /// A header field differs from what this process expects.
    #[error("{service}: header field `{field}` is {got}, expected {expected} (peer built from another layout or config?)")]
    Mismatch {
        /// Service the message came on.
        service: &'static str,
        /// The offending header field.
        field: &'static str,
        /// What this process expects.
        expected: u64,
        /// What the peer sent.
        got: u64,
    },
    /// The payload holds a NaN or infinite value.
    #[error("{service}: non-finite value {value} at index {index}")]
    NonFinite {
        /// Service or source of the data.
        service: &'static str,
        /// Index of the first bad value.
        index: usize,
        /// The bad value.
        value: f32,
    },
}

fn expect(
    service: &'static str,
    field: &'static str,
    expected: u64,
    got: u64,
) -> Result<(), ProtocolError> {
    if expected == got {
        Ok(())
    } else {
        Err(ProtocolError::Mismatch {
            service,
            field,
            expected,
            got,
        })
    }
}

/// The checks every request header shares: the writer's layout version, and an actor index in
/// range.
fn expect_request(
    service: &'static str,
    layout_version: u32,
    actor: u32,
) -> Result<(), ProtocolError> {
    expect(
        service,
        "layout_version",
        LAYOUT_VERSION.into(),
        layout_version.into(),
    )?;
    expect(
        service,
        "actor (< MAX_ACTORS)",
        1,
        u64::from((actor as usize) < MAX_ACTORS),
    )
}

/// Returns the first non-finite value of `values` as an error.
pub fn check_finite(service: &'static str, values: &[f32]) -> Result<(), ProtocolError> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(index) => Err(ProtocolError::NonFinite {
            service,
            index,
            value: values[index],
        }),
    }
}

/// Layout of one transition record inside a transitions slice:
/// `obs[obs_dim] | action[act_dim] | reward | next_obs[obs_dim] | terminated | truncated | env |
/// cached`, the action in [-1, 1] (the networks' units; the actor maps it to the environment's
/// bounds).
///
/// `env` is the index of the environment inside its actor's batch, so the learner can rebuild
/// per-environment trajectories; `terminated`, `truncated` and `cached` are 0.0 or 1.0
/// ([`RecordTags`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TransitionLayout {
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub act_dim: usize,
}

impl TransitionLayout {
    /// Floats per record.
    pub fn stride(&self) -> usize {
        2 * self.obs_dim + self.act_dim + 5
    }
    /// Offset of the action.
    pub fn action(&self) -> usize {
        self.obs_dim
    }
    /// Offset of the reward.
    pub fn reward(&self) -> usize {
        self.obs_dim + self.act_dim
    }
    /// Offset of the next observation.
    pub fn next_obs(&self) -> usize {
        self.reward() + 1
    }
    /// Offset of the `terminated` flag.
    pub fn terminated(&self) -> usize {
        self.next_obs() + self.obs_dim
    }
    /// Offset of the `truncated` flag.
    pub fn truncated(&self) -> usize {
        self.terminated() + 1
    }
    /// Offset of the environment index.
    pub fn env(&self) -> usize {
        self.truncated() + 1
    }

    /// Offset of the `cached` flag.
    pub fn cached(&self) -> usize {
        self.env() + 1
    }

    /// Appends one record to `out`.
    pub fn push(
        &self,
        out: &mut Vec<f32>,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        tags: RecordTags,
    ) {
        debug_assert_eq!(obs.len(), self.obs_dim);
        debug_assert_eq!(action.len(), self.act_dim);
        debug_assert_eq!(next_obs.len(), self.obs_dim);
        out.extend_from_slice(obs);
        out.extend_from_slice(action);
        out.push(reward);
        out.extend_from_slice(next_obs);
        out.push(f32::from(u8::from(tags.terminated)));
        out.push(f32::from(u8::from(tags.truncated)));
        out.push(tags.env as f32);
        out.push(f32::from(u8::from(tags.cached)));
    }

    /// The tags of `record` (one record of this layout).
    pub fn tags(&self, record: &[f32]) -> RecordTags {
        RecordTags {
            terminated: record[self.terminated()] != 0.0,
            truncated: record[self.truncated()] != 0.0,
            env: record[self.env()] as usize,
            cached: record[self.cached()] != 0.0,
        }
    }
}

/// What a transition record says besides its vectors and reward.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RecordTags {
    /// s' is terminal.
    pub terminated: bool,
    /// The time limit cut the episode at s'.
    pub truncated: bool,
    /// Index of the environment inside its actor's batch.
    pub env: usize,
    /// A stored policy of the cache chose the action (actor mode `cash`), not the online policy
    /// or the seed phase's uniform draw: `tdmpc.behaviour_on = "cached"` imitates these only.
    pub cached: bool,
}

/// Header of a transitions sample: `count` records of [`TransitionLayout`].
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct TransitionHeader {
    /// [`LAYOUT_VERSION`] of the writer.
    pub layout_version: u32,
    /// Observation length of every record.
    pub obs_dim: u32,
    /// Action length of every record.
    pub act_dim: u32,
    /// Number of records in the slice.
    pub count: u32,
    /// Index of the actor that wrote the sample.
    pub actor: u32,
    /// Agent steps of this sample's span that carry no record (an environment whose physics
    /// diverged): the sample spans `(count + skipped) × action_repeat` env steps ending at
    /// `actor_env_steps`, which tells the learner where it starts.
    pub skipped: u32,
    /// The actor's env-step counter after the last record of this sample.
    pub actor_env_steps: u64,
}

impl TransitionHeader {
    /// Checks the header against this process's layout and the slice it came with.
    pub fn validate(
        &self,
        layout: TransitionLayout,
        slice_len: usize,
    ) -> Result<(), ProtocolError> {
        const S: &str = "transitions";
        expect(
            S,
            "layout_version",
            LAYOUT_VERSION.into(),
            self.layout_version.into(),
        )?;
        expect(S, "obs_dim", layout.obs_dim as u64, self.obs_dim.into())?;
        expect(S, "act_dim", layout.act_dim as u64, self.act_dim.into())?;
        expect(
            S,
            "actor (< MAX_ACTORS)",
            1,
            u64::from((self.actor as usize) < MAX_ACTORS),
        )?;
        expect(
            S,
            "count × stride (slice length)",
            slice_len as u64,
            u64::from(self.count) * layout.stride() as u64,
        )
    }
}

/// Header of a params sample: one flat `f32` slice of a network set.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct ParamsHeader {
    /// [`LAYOUT_VERSION`] of the writer.
    pub layout_version: u32,
    /// Number of floats in the slice.
    pub len: u32,
    /// Hash of the parameter layout (names, shapes, order) the slice follows.
    pub layout_hash: u64,
    /// Publication counter, 1 for the first.
    pub version: u64,
    /// Gradient updates the learner had made when it published.
    pub updates: u64,
    /// Total env steps that the actors together may have taken before the next publication:
    /// the learner's rate limit, so that the update-to-data ratio holds however fast actors are.
    pub env_steps_budget: u64,
    /// Env steps the learner has received from each actor.
    pub actor_env_steps: [u64; MAX_ACTORS],
    /// Bit `i` set: the learner heard from actor `i` in the last few seconds. The budget not yet
    /// used is split among these, so that an actor absent (an actors host that joins later,
    /// or an actor that has finished its share) does not hold back the others.
    pub active_actors: u64,
}

impl Default for ParamsHeader {
    fn default() -> Self {
        Self {
            layout_version: LAYOUT_VERSION,
            len: 0,
            layout_hash: 0,
            version: 0,
            updates: 0,
            env_steps_budget: 0,
            actor_env_steps: [0; MAX_ACTORS],
            active_actors: 0,
        }
    }
}

impl ParamsHeader {
    /// Checks the header against the layout this process expects and the slice it came with.
    pub fn validate(
        &self,
        layout_hash: u64,
        len: usize,
        slice_len: usize,
    ) -> Result<(), ProtocolError> {
        const S: &str = "params";
        expect(
            S,
            "layout_version",
            LAYOUT_VERSION.into(),
            self.layout_version.into(),
        )?;
        expect(S, "layout_hash", layout_hash, self.layout_hash)?;
        expect(S, "len", len as u64, self.len.into())?;
        expect(S, "len (slice length)", slice_len as u64, self.len.into())
    }
}

/// What a [`MetricsSample`] reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum MetricKind {
    /// A finished training episode of an actor.
    Episode = 1,
    /// The mean return of deterministic evaluation episodes.
    Eval = 2,
    /// Learner statistics over the last reporting interval.
    Train = 3,
    /// Actor mode `cash`: the mean return of deterministic evaluation episodes of the CASH agent
    /// itself, each episode deciding between the online and the cached policies as training
    /// does (an [`MetricKind::Eval`] of the same actor measures the online policy alone).
    CashEval = 4,
}

impl MetricKind {
    /// The kind with this wire code.
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::Episode),
            2 => Some(Self::Eval),
            3 => Some(Self::Train),
            4 => Some(Self::CashEval),
            _ => None,
        }
    }
    /// Name used in metrics.csv.
    pub fn name(self) -> &'static str {
        match self {
            Self::Episode => "episode",
            Self::Eval => "eval",
            Self::Train => "train",
            Self::CashEval => "eval_cash",
        }
    }
}

/// Most algorithm-specific values a train [`MetricsSample`] carries (TD-MPC's five losses); each
/// algorithm names its own with [`crate::config::Algorithm::train_columns`].
pub const TRAIN_VALUES: usize = 5;

/// One metrics record, fixed size so it travels without a slice.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct MetricsSample {
    /// [`LAYOUT_VERSION`] of the writer.
    pub layout_version: u32,
    /// [`MetricKind`] code.
    pub kind: u32,
    /// Actor index for episode/eval records; 0 for the learner.
    pub source: u32,
    /// Length of the episode(s) in env steps (episode/eval), 0 otherwise.
    pub episode_length: u32,
    /// Env steps of the whole run at the time of the record, as known to the writer.
    pub env_steps: u64,
    /// Learner updates at the time of the record.
    pub updates: u64,
    /// Train: transitions the learner's replay holds.
    pub replay_len: u64,
    /// Episode return (episode/eval).
    pub episode_return: f32,
    /// Train: learner updates per second over the interval.
    pub updates_per_s: f32,
    /// Train: the interval's means of the algorithm's values, in the order of its
    /// `train_columns`; NaN where there were none (and in the slots past its columns).
    pub values: [f32; TRAIN_VALUES],
}

impl MetricsSample {
    /// The record's kind, checking the layout version.
    pub fn kind(&self) -> Result<MetricKind, ProtocolError> {
        expect(
            "metrics",
            "layout_version",
            LAYOUT_VERSION.into(),
            self.layout_version.into(),
        )?;
        MetricKind::from_code(self.kind).ok_or(ProtocolError::Mismatch {
            service: "metrics",
            field: "kind (1..=4)",
            expected: 1,
            got: self.kind.into(),
        })
    }
}

/// Environments one plan request may hold (one bit each in [`PlanRequestHeader::reset_mask`]).
pub const MAX_PLAN_ENVS: usize = 32;

/// What a plan request is for. Each purpose keeps its own warm starts in the planner, so that
/// an actor's evaluation episodes and its CASH rollouts never move the plans of its training
/// environments.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PlanPurpose {
    /// Act on the plan (an evaluation episode).
    Evaluate = 0,
    /// Add the plan's std as exploration noise (a training step).
    Train = 1,
    /// Act on the plan in a rollout on a scratch copy of an environment (CASH's
    /// `cash.follow_online = "planner"`): what the online policy would do if it were followed.
    Rollout = 2,
}

impl PlanPurpose {
    /// Every purpose, in the order the planner plans their groups.
    pub const ALL: [Self; 3] = [Self::Train, Self::Evaluate, Self::Rollout];

    /// The purpose a header's `purpose` field names, or `None` for an unknown value.
    pub fn from_u32(v: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|p| *p as u32 == v)
    }

    /// Whether the planner adds its std as exploration noise.
    pub fn explores(self) -> bool {
        self == Self::Train
    }
}

/// Header of a plan request: the observations of one actor's environment batch.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct PlanRequestHeader {
    /// [`LAYOUT_VERSION`] of the writer.
    pub layout_version: u32,
    /// Observation length.
    pub obs_dim: u32,
    /// Environments in the request (1 to [`MAX_PLAN_ENVS`]); the slice holds `envs × obs_dim`
    /// observations.
    pub envs: u32,
    /// Bit i set: environment i has just been reset (its warm start is dropped).
    pub reset_mask: u32,
    /// Requesting actor.
    pub actor: u32,
    /// What the plans are for: a [`PlanPurpose`] as its `u32`.
    pub purpose: u32,
    /// The actor's env steps so far (for the planner's horizon and std schedules).
    pub env_steps: u64,
}

impl PlanRequestHeader {
    /// Checks the header against the planner's observation length and the slice it came with.
    pub fn validate(&self, obs_dim: usize, slice_len: usize) -> Result<(), ProtocolError> {
        const S: &str = "plan request";
        expect_request(S, self.layout_version, self.actor)?;
        expect(S, "obs_dim", obs_dim as u64, self.obs_dim.into())?;
        expect(
            S,
            "envs (1 to MAX_PLAN_ENVS)",
            1,
            u64::from((1..=MAX_PLAN_ENVS).contains(&(self.envs as usize))),
        )?;
        expect(
            S,
            "purpose (0 evaluate, 1 train, 2 rollout)",
            1,
            u64::from(PlanPurpose::from_u32(self.purpose).is_some()),
        )?;
        expect(
            S,
            "envs × obs_dim (slice length)",
            slice_len as u64,
            u64::from(self.envs) * u64::from(self.obs_dim),
        )
    }
}

/// Header of a plan response: the actions, or why there are none.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct PlanResponseHeader {
    /// [`LAYOUT_VERSION`] of the writer.
    pub layout_version: u32,
    /// 0: the slice holds `envs × act_dim` actions in [-1, 1]; otherwise a [`PlanRefusal`] code and
    /// an empty slice.
    pub status: u32,
    /// Action length.
    pub act_dim: u32,
    /// Environments answered.
    pub envs: u32,
    /// Version of the parameters the plan used (0: none received yet).
    pub params_version: u64,
}

/// Why the planner refused a request (a [`PlanResponseHeader::status`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PlanRefusal {
    /// The request's header did not fit (the planner logs which field).
    BadHeader = 1,
    /// An observation was NaN or infinite.
    NonFinite = 2,
    /// The planner has no parameters yet.
    NoParameters = 3,
}

impl PlanRefusal {
    /// The refusal a status code stands for (`None` for 0 or an unknown code).
    pub fn from_status(status: u32) -> Option<Self> {
        [Self::BadHeader, Self::NonFinite, Self::NoParameters]
            .into_iter()
            .find(|r| *r as u32 == status)
    }
}

mod cache;
pub use cache::{CacheAnswerHeader, CacheQueryHeader, CacheRanked, CacheRefusal};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transition_records_round_trip_through_the_layout() {
        let layout = TransitionLayout {
            obs_dim: 3,
            act_dim: 1,
        };
        let mut out = Vec::new();
        layout.push(
            &mut out,
            &[1., 2., 3.],
            &[0.5],
            -1.0,
            &[4., 5., 6.],
            RecordTags {
                terminated: true,
                truncated: false,
                env: 7,
                cached: true,
            },
        );
        assert_eq!(out.len(), layout.stride());
        assert_eq!(out[layout.action()], 0.5);
        assert_eq!(out[layout.reward()], -1.0);
        assert_eq!(
            &out[layout.next_obs()..layout.next_obs() + 3],
            &[4., 5., 6.]
        );
        assert_eq!(out[layout.terminated()], 1.0);
        assert_eq!(out[layout.truncated()], 0.0);
        assert_eq!(out[layout.env()], 7.0);
        assert_eq!(out[layout.cached()], 1.0);
        assert_eq!(
            layout.tags(&out),
            RecordTags {
                terminated: true,
                truncated: false,
                env: 7,
                cached: true
            }
        );
    }

    #[test]
    fn mismatched_headers_are_refused_naming_the_field() {
        let layout = TransitionLayout {
            obs_dim: 3,
            act_dim: 1,
        };
        let good = TransitionHeader {
            layout_version: LAYOUT_VERSION,
            obs_dim: 3,
            act_dim: 1,
            count: 2,
            ..Default::default()
        };
        assert!(good.validate(layout, 2 * layout.stride()).is_ok());
        let wrong_dim = TransitionHeader {
            obs_dim: 17,
            ..good
        };
        let err = wrong_dim.validate(layout, 2 * layout.stride()).unwrap_err();
        assert!(err.to_string().contains("obs_dim"), "{err}");
        let short = good.validate(layout, layout.stride()).unwrap_err();
        assert!(short.to_string().contains("slice length"), "{short}");
        let old = TransitionHeader {
            layout_version: 0,
            ..good
        };
        assert!(old.validate(layout, 2 * layout.stride()).is_err());

        let params = ParamsHeader {
            len: 10,
            layout_hash: 42,
            ..Default::default()
        };
        assert!(params.validate(42, 10, 10).is_ok());
        let err = params.validate(43, 10, 10).unwrap_err();
        assert!(err.to_string().contains("layout_hash"), "{err}");

        // A plan request names its purpose; an unknown one is refused by name.
        let plan = PlanRequestHeader {
            layout_version: LAYOUT_VERSION,
            obs_dim: 3,
            envs: 2,
            purpose: PlanPurpose::Rollout as u32,
            ..Default::default()
        };
        assert!(plan.validate(3, 6).is_ok());
        for p in PlanPurpose::ALL {
            assert_eq!(PlanPurpose::from_u32(p as u32), Some(p));
            assert_eq!(p.explores(), p == PlanPurpose::Train);
        }
        let unknown = PlanRequestHeader { purpose: 3, ..plan };
        let err = unknown.validate(3, 6).unwrap_err();
        assert!(err.to_string().contains("purpose"), "{err}");
    }

    #[test]
    fn non_finite_values_are_found() {
        assert!(check_finite("x", &[1.0, 2.0]).is_ok());
        let err = check_finite("x", &[1.0, f32::NAN]).unwrap_err();
        assert_eq!(err.to_string(), "x: non-finite value NaN at index 1");
        assert!(check_finite("x", &[f32::INFINITY]).is_err());
    }
}
