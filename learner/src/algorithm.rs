//! The learner's algorithm and its replay, behind one interface for the learner loop: SAC over
//! single transitions, TD-MPC over sub-trajectories, or LOOP (SAC and its dynamics ensemble)
//! over single transitions.

use cash_model::flat::{self, FlatLayout};
use cash_model::sac::SacShape;
use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::{Device, Tensor};
use cash_proto::config::Algorithm as AlgorithmId;
use cash_proto::{RunConfig, TRAIN_VALUES};
use rand::rngs::StdRng;

use crate::loop_sac::LoopSac;
use crate::replay::Replay;
use crate::sac::Sac;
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
    Loop {
        loop_sac: Box<LoopSac>,
        replay: Replay,
    },
}

/// The first `N` optimiser step counts of a checkpoint, or an error naming how many it holds.
fn steps<const N: usize>(optimizer_steps: &[u64]) -> cash_model::Result<[u64; N]> {
    optimizer_steps.try_into().map_err(|_| {
        cash_model::ModelError::Layout(format!(
            "checkpoint counters hold {} optimizer step counts, this algorithm has {N}",
            optimizer_steps.len()
        ))
    })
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
                    replay: SequenceReplay::new(
                        obs_dim,
                        act_dim,
                        capacity / streams.max(1),
                        config.tdmpc.windows_end_at_terminations,
                    ),
                }
            }
            AlgorithmId::Loop => {
                let shape = SacShape::from_config(obs_dim, act_dim, &config.sac);
                Self::Loop {
                    loop_sac: Box::new(LoopSac::new(
                        &shape,
                        &config.sac,
                        &config.loop_sac,
                        config.env.action_repeat,
                        config.run.seed,
                    )?),
                    replay: Replay::new(obs_dim, act_dim, capacity),
                }
            }
        })
    }

    /// Layout of the published parameters (SAC: the policy; TD-MPC: the whole world model;
    /// LOOP: the policy, Q₁ and the ensemble).
    pub(crate) fn layout(&self) -> FlatLayout {
        match self {
            Self::Sac { sac, .. } => sac.policy.layout(),
            Self::Tdmpc { tdmpc, .. } => tdmpc.model.layout(),
            Self::Loop { loop_sac, .. } => loop_sac.layout(),
        }
    }

    /// Transitions held.
    pub(crate) fn replay_len(&self) -> usize {
        match self {
            Self::Sac { replay, .. } | Self::Loop { replay, .. } => replay.len(),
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
            Self::Loop { loop_sac, replay } => {
                loop_sac.stored();
                replay.push(
                    step.obs,
                    step.action,
                    step.reward,
                    step.next_obs,
                    step.terminated,
                );
            }
        }
    }

    /// One update on a batch of `batch_size` samples, reported as the values of a train record
    /// (named by the algorithm's `train_columns`); `None` when TD-MPC's replay holds no
    /// sub-trajectory of its horizon yet.
    pub(crate) fn update(
        &mut self,
        batch_size: usize,
        rng: &mut StdRng,
    ) -> cash_model::Result<Option<[f32; TRAIN_VALUES]>> {
        match self {
            Self::Sac { sac, replay } => {
                let batch = replay.sample(batch_size, rng)?;
                Ok(Some(sac.update(&batch, rng)?.values()))
            }
            Self::Tdmpc { tdmpc, replay } => {
                let Some(batch) = replay.sample(batch_size, tdmpc.window_steps(), rng)? else {
                    return Ok(None);
                };
                Ok(Some(tdmpc.update(&batch, rng)?.values()))
            }
            Self::Loop { loop_sac, replay } => {
                Ok(Some(loop_sac.update(replay, batch_size, rng)?.values()))
            }
        }
    }

    /// LOOP: transitions stored since the ensemble's last retraining; 0 for the others.
    pub(crate) fn retrain_clock(&self) -> u64 {
        match self {
            Self::Loop { loop_sac, .. } => loop_sac.since_retrain(),
            Self::Sac { .. } | Self::Tdmpc { .. } => 0,
        }
    }

    /// Sets what [`Self::retrain_clock`] reads (a resumed learner's, from its checkpoint).
    pub(crate) fn set_retrain_clock(&mut self, transitions: u64) {
        if let Self::Loop { loop_sac, .. } = self {
            loop_sac.set_since_retrain(transitions);
        }
    }

    /// Appends the published parameters to `out`.
    pub(crate) fn export(&self, out: &mut Vec<f32>) -> cash_model::Result<()> {
        match self {
            Self::Sac { sac, .. } => sac.export_policy(out),
            Self::Tdmpc { tdmpc, .. } => flat::export(tdmpc.model.layout_vars(), out),
            Self::Loop { loop_sac, .. } => loop_sac.export(out),
        }
    }

    /// Every tensor of the learning state, for checkpoints.
    pub(crate) fn state_tensors(&self) -> cash_model::Result<Vec<(String, Tensor)>> {
        match self {
            Self::Sac { sac, .. } => Ok(sac.state_tensors()),
            Self::Tdmpc { tdmpc, .. } => tdmpc.state_tensors(),
            Self::Loop { loop_sac, .. } => Ok(loop_sac.state_tensors()),
        }
    }

    /// Step counts of the optimisers.
    pub(crate) fn optimizer_steps(&self) -> Vec<u64> {
        match self {
            Self::Sac { sac, .. } => sac.optimizer_steps().to_vec(),
            Self::Tdmpc { tdmpc, .. } => tdmpc.optimizer_steps().to_vec(),
            Self::Loop { loop_sac, .. } => loop_sac.optimizer_steps().to_vec(),
        }
    }

    /// Restores the learning state from a checkpoint.
    pub(crate) fn restore(
        &mut self,
        checkpoint: &cash_model::checkpoint::Checkpoint,
        optimizer_steps: &[u64],
    ) -> cash_model::Result<()> {
        match self {
            Self::Sac { sac, .. } => sac.restore(checkpoint, steps(optimizer_steps)?),
            Self::Tdmpc { tdmpc, .. } => tdmpc.restore(checkpoint, steps(optimizer_steps)?),
            Self::Loop { loop_sac, .. } => loop_sac.restore(checkpoint, steps(optimizer_steps)?),
        }
    }
}
