//! A run's policy rolled out as its evaluations act — planned through the model for TD-MPC
//! (MPPI) and LOOP (ARC), without exploration noise and warm-started step to step; SAC's policy
//! mean — from one of the run's checkpoints. `cash-video` draws such rollouts and `cash-values`
//! checks the model's predictions along them; with `--prior`, TD-MPC's policy prior acts instead
//! of its plan.

use std::path::PathBuf;

use anyhow::Context;
use cash_model::checkpoint::{self, Checkpoint};
use cash_model::flat;
use cash_model::sac::{Policy, SacShape};
use cash_model::tdmpc::WorldModel;
use cash_model::{Device, Tensor};
use cash_proto::config::Algorithm;
use cash_proto::RunConfig;

use crate::method::Method;
use crate::sampling::WarmStart;

/// How the rollout acts.
enum Acting {
    /// TD-MPC's MPPI or LOOP's ARC, without exploration noise, warm-started step to step.
    Planned {
        method: Box<Method>,
        warm: Vec<WarmStart>,
        run_steps: u64,
    },
    /// TD-MPC's policy prior mean π(h(s)) instead of the plan (`--prior`).
    Prior(Box<WorldModel>),
    /// SAC's policy mean.
    Mean(Policy),
}

/// Which run, checkpoint and episodes a rollout tool plays (its command-line arguments).
#[derive(Debug, Clone, clap::Args)]
pub struct RolloutArgs {
    /// The run directory (runs/<run-id>: its config.toml and checkpoints/).
    pub run_dir: PathBuf,
    /// A checkpoint file of the run; its newest valid one by default.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Most env steps per episode (the task's limit by default).
    #[arg(long)]
    pub max_steps: Option<u32>,
    /// Seed of the first episode's initial state (the next ones count up).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// TD-MPC only: act with the policy prior's mean π(h(s)) instead of planning, to tell
    /// what the planner adds from what the learnt value and policy already do.
    #[arg(long)]
    pub prior: bool,
}

/// A run's configuration, one of its checkpoints and the policy that acts from it.
pub struct RunPolicy {
    /// The run's config.toml.
    pub config: RunConfig,
    /// The checkpoint file the networks come from.
    pub checkpoint: PathBuf,
    acting: Acting,
}

impl RunPolicy {
    /// Opens the run and checkpoint of `args` (the run's newest valid learner checkpoint when
    /// none is named) and makes the run's environment.
    pub fn open(args: &RolloutArgs) -> anyhow::Result<(Self, Box<dyn cash_sim::Env>)> {
        let config_path = args.run_dir.join("config.toml");
        let config = RunConfig::load(&config_path).map_err(|e| anyhow::anyhow!("{e}"))?;
        let (path, ckpt, _) = checkpoint::of_run(&args.run_dir, args.checkpoint.as_deref())?;
        let env =
            cash_sim::make(config.env.id, config.env.action_repeat).map_err(anyhow::Error::msg)?;
        let acting = Acting::load(&config, env.spec(), &ckpt, args.prior)
            .with_context(|| format!("{}: loading the networks", path.display()))?;
        Ok((
            Self {
                config,
                checkpoint: path,
                acting,
            },
            env,
        ))
    }

    /// Acts at `obs` and steps `env` with that action (mapped to its bounds); `obs` becomes the
    /// next observation. Returns the action in [-1, 1] and the step's outcome.
    pub fn step(
        &mut self,
        env: &mut dyn cash_sim::Env,
        obs: &mut [f32],
    ) -> anyhow::Result<(Vec<f32>, cash_sim::StepOutcome)> {
        let unit = self.act(obs)?;
        let mut action = vec![0.0f32; unit.len()];
        env.spec().to_bounds(&unit, &mut action);
        let outcome = env.step(&action, obs)?;
        Ok((unit, outcome))
    }

    /// The action at `obs`, in [-1, 1].
    fn act(&mut self, obs: &[f32]) -> anyhow::Result<Vec<f32>> {
        let row = || Tensor::from_slice(obs, (1, obs.len()), &Device::Cpu);
        let mean = match &mut self.acting {
            Acting::Planned {
                method,
                warm,
                run_steps,
            } => return method.plan(&self.config, obs, warm, (*run_steps, false), 1),
            Acting::Prior(model) => model.pi_mean(&model.encode(&row()?)?)?,
            Acting::Mean(policy) => policy.mean_action(&row()?)?,
        };
        Ok(mean.flatten_all()?.to_vec1()?)
    }

    /// A new episode begins: the plans' warm starts are cleared.
    pub fn episode_started(&mut self) {
        if let Acting::Planned { warm, .. } = &mut self.acting {
            warm.iter_mut().for_each(WarmStart::reset);
        }
    }

    /// TD-MPC's world model, which the plans are made with; `None` for SAC and LOOP.
    pub fn world_model(&self) -> Option<&WorldModel> {
        match &self.acting {
            Acting::Planned { method, .. } => match method.as_ref() {
                Method::Mppi { model, .. } => Some(model),
                Method::Arc { .. } => None,
            },
            Acting::Prior(model) => Some(model),
            Acting::Mean(_) => None,
        }
    }
}

impl Acting {
    /// The run's acting networks, their values from `checkpoint`.
    fn load(
        config: &RunConfig,
        spec: &cash_sim::EnvSpec,
        ckpt: &Checkpoint,
        prior: bool,
    ) -> anyhow::Result<Self> {
        // The env steps the checkpoint had seen set TD-MPC's planner schedules, as in the run.
        let run_steps = ckpt.actor_env_steps().iter().sum();
        let algorithm = config.learner.algorithm;
        if prior && algorithm != Algorithm::Tdmpc {
            anyhow::bail!(
                "--prior: only a TD-MPC run has a policy prior; this run's learner.algorithm is \"{}\"",
                algorithm.name()
            );
        }
        Ok(match algorithm {
            Algorithm::Sac => {
                let shape = SacShape::from_config(spec.obs_dim, spec.act_dim, &config.sac);
                let policy = Policy::new(&shape, 0, &Device::Cpu)?;
                let layout = policy.layout();
                flat::import(&layout, policy.vars(), &ckpt.flat(&layout)?)?;
                Self::Mean(policy)
            }
            Algorithm::Tdmpc | Algorithm::Loop => {
                let mut method = Method::new(config, spec)?;
                method.load_checkpoint(config, spec, ckpt)?;
                let method = match (prior, method) {
                    (true, Method::Mppi { model, .. }) => return Ok(Self::Prior(model)),
                    (_, method) => method,
                };
                let warm = vec![WarmStart::new(
                    method.horizon(config),
                    spec.act_dim,
                    config.run.seed,
                )];
                Self::Planned {
                    method: Box::new(method),
                    warm,
                    run_steps,
                }
            }
        })
    }
}
