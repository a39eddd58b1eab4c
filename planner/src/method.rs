//! The planning method of a run, in-process: MPPI over TD-MPC's world model or ARC over LOOP's
//! dynamics ensemble, loaded from the learner's flat parameters. The planner process serves it
//! to the actors ([`crate::service`]); `cash-video` plans with it directly.

use anyhow::Context;
use cash_model::checkpoint::Checkpoint;
use cash_model::flat::{self, FlatLayout};
use cash_model::loop_sac::{published_from_checkpoint, FrozenLoop, LoopNetworks};
use cash_model::sac::SacShape;
use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::{Device, Tensor, Var};
use cash_proto::config::Algorithm;
use cash_proto::RunConfig;
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::arc::{self, ArcStep};
use crate::mppi::{self, PlanStep};
use crate::sampling::WarmStart;

/// How a run plans: MPPI over TD-MPC's world model, or ARC over LOOP's networks.
pub enum Method {
    /// TD-MPC's MPPI.
    Mppi {
        /// The world model the parameters are imported into.
        model: Box<WorldModel>,
        /// Draws the two Qs of each plan's value estimate.
        q_pair: Box<StdRng>,
    },
    /// LOOP's ARC.
    Arc {
        /// What the parameters are imported into.
        nets: Box<LoopNetworks>,
        /// Their plain copies, which ARC plans with (taken at each load, not at each plan).
        frozen: Box<FrozenLoop>,
        /// The task's rule for terminal observations, applied to imagined states.
        terminal: Option<fn(&[f32]) -> bool>,
    },
}

impl Method {
    /// The method the run's learner algorithm publishes parameters for.
    pub fn new(config: &RunConfig, spec: &cash_sim::EnvSpec) -> anyhow::Result<Self> {
        let (obs_dim, act_dim) = (spec.obs_dim, spec.act_dim);
        Ok(match config.learner.algorithm {
            Algorithm::Tdmpc => {
                let shape = TdmpcShape {
                    obs_dim,
                    act_dim,
                    config: config.tdmpc.clone(),
                };
                Self::Mppi {
                    model: Box::new(WorldModel::new(&shape, config.run.seed, &Device::Cpu)?),
                    q_pair: Box::new(StdRng::seed_from_u64(config.run.seed ^ 0x9e37_79b9)),
                }
            }
            Algorithm::Loop => {
                let nets = LoopNetworks::from_config(
                    obs_dim,
                    act_dim,
                    &config.sac,
                    &config.loop_sac,
                    &Device::Cpu,
                )?;
                Self::Arc {
                    frozen: Box::new(nets.frozen()?),
                    nets: Box::new(nets),
                    terminal: cash_sim::terminal_observation(config.env.id),
                }
            }
            Algorithm::Sac => anyhow::bail!(
                "the planner plans for learner.algorithm = \"tdmpc\" or \"loop\"; SAC publishes no model"
            ),
        })
    }

    /// The flat layout of the parameters the method plans with.
    pub fn layout(&self) -> FlatLayout {
        match self {
            Self::Mppi { model, .. } => model.layout(),
            Self::Arc { nets, .. } => nets.layout(),
        }
    }

    /// The variables of [`Method::layout`], in its order, to import parameters into.
    pub fn layout_vars(&self) -> Vec<&Var> {
        match self {
            Self::Mppi { model, .. } => model.layout_vars(),
            Self::Arc { nets, .. } => nets.layout_vars(),
        }
    }

    /// Takes the parameters the learner would publish from one of its checkpoints (`cash-video`):
    /// each tensor by its name, LOOP's folded Q₁ rebuilt from the checkpoint's critic
    /// ([`published_from_checkpoint`]).
    pub fn load_checkpoint(
        &mut self,
        config: &RunConfig,
        spec: &cash_sim::EnvSpec,
        checkpoint: &Checkpoint,
    ) -> anyhow::Result<()> {
        let layout = self.layout();
        let values = match self {
            Self::Arc { nets, .. } => {
                let shape = SacShape::from_config(spec.obs_dim, spec.act_dim, &config.sac);
                published_from_checkpoint(checkpoint, nets, &shape, &config.sac)?
            }
            Self::Mppi { .. } => checkpoint.flat(&layout)?,
        };
        flat::import(&layout, self.layout_vars(), &values)?;
        Ok(self.loaded()?)
    }

    /// After a parameter set was imported: ARC's plain copies follow it.
    pub fn loaded(&mut self) -> cash_model::Result<()> {
        if let Self::Arc { nets, frozen, .. } = self {
            **frozen = nets.frozen()?;
        }
        Ok(())
    }

    /// Length of the plans each warm start keeps.
    pub fn horizon(&self, config: &RunConfig) -> usize {
        match self {
            Self::Mppi { .. } => config.tdmpc.horizon,
            Self::Arc { .. } => config.loop_sac.horizon,
        }
    }

    /// First actions `[rows · act_dim]` for the observations `obs` (`[rows · obs_dim]`), one warm
    /// start per row; `run_steps` are the run's env steps so far (TD-MPC's schedules). The rows
    /// are planned in up to `threads` shares at once ([`plan_in_shares`]).
    pub fn plan(
        &mut self,
        config: &RunConfig,
        obs: &[f32],
        warm: &mut [WarmStart],
        (run_steps, explore): (u64, bool),
        threads: usize,
    ) -> anyhow::Result<Vec<f32>> {
        match self {
            Self::Mppi { model, q_pair } => {
                let (horizon, min_std) = config.planner.scheduled(config.tdmpc.horizon, run_steps);
                let step = PlanStep {
                    horizon,
                    min_std,
                    discount: config.tdmpc.discount,
                    explore,
                };
                // One pair for every share, as for one call.
                let pair = mppi::draw_q_pair(model, q_pair);
                let model: &WorldModel = model;
                let obs_dim = model.shape.obs_dim;
                plan_in_shares(threads, (obs, obs_dim), warm, |obs, warm| {
                    let obs = Tensor::from_slice(obs, (warm.len(), obs_dim), &Device::Cpu)?;
                    let (actions, _) =
                        mppi::plan_with_pair(model, &obs, warm, &config.planner, step, pair)
                            .context("planning a batch")?;
                    Ok(actions)
                })
            }
            Self::Arc {
                frozen, terminal, ..
            } => {
                let step = ArcStep {
                    discount: config.sac.gamma,
                    explore,
                    terminal: *terminal,
                };
                let frozen: &FrozenLoop = frozen;
                let obs_dim = frozen.obs_dim();
                plan_in_shares(threads, (obs, obs_dim), warm, |obs, warm| {
                    Ok(arc::plan(frozen, obs, warm, &config.loop_sac, step).actions)
                })
            }
        }
    }
}

/// Plans the rows of `obs` (`obs_dim` values each, one per warm start) in up to `threads`
/// contiguous shares, each on a thread of its own, `plan_rows` planning a share, and returns
/// their actions in row order. A row's plan depends only on its observation and warm start, so
/// the shares plan what one call would, up to the products' rounding (batching never changes a
/// plan: tests/mppi.rs, tests/arc.rs). Each thread's products run on that thread alone: the
/// process's BLAS and candle keep one thread each, since their own worker threads spin between
/// the small products of a plan (measured in docs/results.md: two threads made the learner's
/// update 2.3× slower), while a share is a whole plan of its rows.
pub fn plan_in_shares<F>(
    threads: usize,
    (obs, obs_dim): (&[f32], usize),
    warm: &mut [WarmStart],
    plan_rows: F,
) -> anyhow::Result<Vec<f32>>
where
    F: Fn(&[f32], &mut [WarmStart]) -> anyhow::Result<Vec<f32>> + Sync,
{
    let rows = warm.len();
    let threads = threads.clamp(1, rows.max(1));
    if threads == 1 {
        return plan_rows(obs, warm);
    }
    let per_share = rows.div_ceil(threads);
    let plan_rows = &plan_rows;
    std::thread::scope(|scope| {
        let shares: Vec<_> = obs
            .chunks(per_share * obs_dim)
            .zip(warm.chunks_mut(per_share))
            .map(|(obs, warm)| scope.spawn(move || plan_rows(obs, warm)))
            .collect();
        let mut actions = Vec::new();
        for share in shares {
            let planned = share
                .join()
                .map_err(|_| anyhow::anyhow!("a planning thread panicked"))?;
            actions.extend(planned?);
        }
        Ok(actions)
    })
}
