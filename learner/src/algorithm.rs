//! The learner's algorithm and its replay, behind one interface for the learner loop: SAC over
//! single transitions, or TD-MPC over sub-trajectories.

use cash_model::flat::{self, FlatLayout};
use cash_model::sac::SacShape;
use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::{Device, Tensor};
use cash_proto::config::Algorithm as AlgorithmId;
use cash_proto::RunConfig;
use rand::rngs::StdRng;

use crate::replay::Replay;
use crate::sac::{Sac, UpdateStats};
use crate::sequences::{SequenceReplay, Step};
use crate::tdmpc::Tdmpc;

/// What the learner trains.
pub(crate) enum Algorithm {
    Sac {
        sac: Box<Sac>,
        replay: Replay,
    },
    Tdmpc {
        tdmpc: Box<Tdmpc>,
        replay: SequenceReplay,
    },
}

impl Algorithm {
    /// Fresh networks for a run's config and environment dimensions.
    pub(crate) fn new(
        config: &RunConfig,
        obs_dim: usize,
        act_dim: usize,
    ) -> cash_model::Result<Self> {
        let capacity = config.learner.replay_capacity;
        Ok(match config.learner.algorithm {
            AlgorithmId::Sac => {
                let shape = SacShape::from_config(obs_dim, act_dim, &config.sac);
                Self::Sac {
                    sac: Box::new(Sac::new(&shape, &config.sac, config.run.seed)?),
                    replay: Replay::new(obs_dim, act_dim, capacity),
                }
            }
            AlgorithmId::Tdmpc => {
                let shape = TdmpcShape {
                    obs_dim,
                    act_dim,
                    config: config.tdmpc.clone(),
                };
                let model = WorldModel::new(&shape, config.run.seed, &Device::Cpu)?;
                let streams = config.actor.count * config.actor.envs;
                Self::Tdmpc {
                    tdmpc: Box::new(Tdmpc::new(model, &config.tdmpc)?),
                    replay: SequenceReplay::new(obs_dim, act_dim, capacity / streams.max(1)),
                }
            }
        })
    }

    /// Layout of the published parameters (SAC: the policy; TD-MPC: the whole world model).
    pub(crate) fn layout(&self) -> FlatLayout {
        match self {
            Self::Sac { sac, .. } => sac.policy.layout(),
            Self::Tdmpc { tdmpc, .. } => tdmpc.model.layout(),
        }
    }

    /// Transitions held.
    pub(crate) fn replay_len(&self) -> usize {
        match self {
            Self::Sac { replay, .. } => replay.len(),
            Self::Tdmpc { replay, .. } => replay.len(),
        }
    }

    /// Stores one transition of `stream` (actor, env index).
    pub(crate) fn push(&mut self, stream: (u32, u32), step: Step<'_>) {
        match self {
            Self::Sac { replay, .. } => replay.push(
                step.obs,
                step.action,
                step.reward,
                step.next_obs,
                step.terminated,
            ),
            Self::Tdmpc { replay, .. } => replay.push(stream, step),
        }
    }

    /// One update on a batch of `batch_size` samples; `None` when TD-MPC's replay holds no
    /// sub-trajectory of its horizon yet. TD-MPC's losses go into SAC's report fields as
    /// `q_loss` = value, `policy_loss` = policy, `alpha` = consistency, `entropy` = reward.
    pub(crate) fn update(
        &mut self,
        batch_size: usize,
        rng: &mut StdRng,
    ) -> cash_model::Result<Option<UpdateStats>> {
        match self {
            Self::Sac { sac, replay } => {
                let batch = replay.sample(batch_size, rng)?;
                sac.update(&batch, rng).map(Some)
            }
            Self::Tdmpc { tdmpc, replay } => {
                let horizon = tdmpc.horizon();
                let Some(batch) = replay.sample(batch_size, horizon, rng)? else {
                    return Ok(None);
                };
                let s = tdmpc.update(&batch, rng)?;
                Ok(Some(UpdateStats {
                    q_loss: s.value,
                    policy_loss: s.policy,
                    alpha: s.consistency,
                    entropy: s.reward,
                }))
            }
        }
    }

    /// Appends the published parameters to `out`.
    pub(crate) fn export(&self, out: &mut Vec<f32>) -> cash_model::Result<()> {
        match self {
            Self::Sac { sac, .. } => sac.export_policy(out),
            Self::Tdmpc { tdmpc, .. } => flat::export(tdmpc.model.layout_vars(), out),
        }
    }

    /// Every tensor of the learning state, for checkpoints.
    pub(crate) fn state_tensors(&self) -> cash_model::Result<Vec<(String, Tensor)>> {
        match self {
            Self::Sac { sac, .. } => Ok(sac.state_tensors()),
            Self::Tdmpc { tdmpc, .. } => tdmpc.state_tensors(),
        }
    }

    /// Step counts of the three optimisers.
    pub(crate) fn optimizer_steps(&self) -> [u64; 3] {
        match self {
            Self::Sac { sac, .. } => sac.optimizer_steps(),
            Self::Tdmpc { tdmpc, .. } => tdmpc.optimizer_steps(),
        }
    }

    /// Restores the learning state from a checkpoint.
    pub(crate) fn restore(
        &mut self,
        checkpoint: &cash_model::checkpoint::Checkpoint,
        optimizer_steps: [u64; 3],
    ) -> cash_model::Result<()> {
        match self {
            Self::Sac { sac, .. } => sac.restore(checkpoint, optimizer_steps),
            Self::Tdmpc { tdmpc, .. } => tdmpc.restore(checkpoint, optimizer_steps),
        }
    }
}
