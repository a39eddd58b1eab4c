//! The learner: drains the actors' transitions into a replay, trains SAC or TD-MPC, broadcasts
//! the policy (SAC) or world model (TD-MPC) parameters every `learner.publish_every` updates, and checkpoints so that a restarted learner
//! resumes where the last checkpoint left it.
//!
//! It also enforces the update-to-data ratio: each publication grants the actors an env-step
//! budget, and the learner never sleeps without having granted every step it can train on.

mod algorithm;
pub mod loop_sac;
mod pace;
pub mod replay;
pub mod sac;
pub mod sequences;
pub mod tdmpc;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use cash_model::checkpoint;
use cash_proto::process::ProcessArgs;
use cash_proto::services::{self, Ipc, MetricsOut, ParamsOut, Sizing, TransitionsIn};
use cash_proto::{
    check_finite, MetricKind, MetricsSample, ParamsHeader, RunConfig, RunScope, TransitionHeader,
    TransitionLayout, LAYOUT_VERSION,
};
use iceoryx2::prelude::*;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use algorithm::Algorithm;
use pace::Pace;
use sac::UpdateStats;
use sequences::Step;

/// File stem of the learner's checkpoints in `<run>/checkpoints/`.
pub const CHECKPOINT_STEM: &str = "learner";
/// Longest sleep waiting for transitions before the learner checks for termination again.
const IDLE_WAIT: Duration = Duration::from_millis(500);
/// An idle learner republishes its parameters this often (see the idle branch of `run`).
const REPUBLISH_IDLE: Duration = Duration::from_secs(1);

/// Counters a checkpoint keeps beside the tensors.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Gradient updates made.
    pub updates: u64,
    /// Env steps received from each actor.
    pub actor_env_steps: Vec<u64>,
    /// Parameter publications made.
    pub publications: u64,
    /// Step counts of the optimisers (SAC: policy, Q, temperature; TD-MPC: encoder, model,
    /// policy; LOOP: SAC's three, then the ensemble's).
    pub optimizer_steps: Vec<u64>,
    /// Hash of the published parameter layout.
    pub layout_hash: u64,
}

/// What the learner did, returned when it stops.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LearnerSummary {
    /// Updates made (resumed ones included).
    pub updates: u64,
    /// Env steps received from all actors.
    pub env_steps: u64,
    /// Transitions refused (non-finite values) and samples refused (mismatched header).
    pub refused: u64,
    /// Env steps whose transitions never arrived (gaps in an actor's step counter).
    pub lost: u64,
    /// The checkpoint this learner resumed from, if any.
    pub resumed_from: Option<PathBuf>,
}

/// Entry point of the `cash-learner` binary.
pub fn run_process(args: &ProcessArgs) -> anyhow::Result<()> {
    let (config, scope) = args.load().map_err(anyhow::Error::msg)?;
    let summary = run(&config, &scope, &args.run_dir.join("checkpoints"))?;
    tracing::info!(?summary, "learner finished");
    Ok(())
}

struct Learner<'a> {
    config: &'a RunConfig,
    algorithm: Algorithm,
    layout: TransitionLayout,
    act_low: Vec<f32>,
    act_high: Vec<f32>,
    counters: Counters,
    pace: Pace,
    rng: StdRng,
    refused: u64,
    lost: u64,
    flat: Vec<f32>,
    /// Budget granted by the last publication.
    granted: u64,
    /// Env steps received as of the last publication (actors wait for it before exiting).
    confirmed: u64,
    last_publish: Instant,
}

/// Runs the learner of a run until SIGTERM/SIGINT, keeping checkpoints in `checkpoint_dir`.
pub fn run(
    config: &RunConfig,
    scope: &RunScope,
    checkpoint_dir: &Path,
) -> anyhow::Result<LearnerSummary> {
    std::fs::create_dir_all(checkpoint_dir).map_err(|e| {
        anyhow::anyhow!(
            "{}: cannot create checkpoint directory: {e}",
            checkpoint_dir.display()
        )
    })?;
    let spec = cash_sim::make(config.env.id, config.env.action_repeat)
        .map_err(anyhow::Error::msg)?
        .spec()
        .clone();
    let algorithm = Algorithm::new(config, spec.obs_dim, spec.act_dim)?;
    let layout_hash = algorithm.layout().hash();
    let mut learner = Learner {
        config,
        algorithm,
        layout: TransitionLayout {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
        },
        act_low: spec.action_low.clone(),
        act_high: spec.action_high.clone(),
        counters: Counters {
            actor_env_steps: vec![0; config.actor.count],
            layout_hash,
            ..Default::default()
        },
        pace: Pace::new(config),
        rng: StdRng::seed_from_u64(config.run.seed),
        refused: 0,
        lost: 0,
        flat: Vec::new(),
        granted: 0,
        confirmed: 0,
        last_publish: Instant::now(),
    };
    let resumed_from = learner.resume(checkpoint_dir)?;

    let node = services::node(scope, "learner")?;
    let sizing = Sizing {
        actors: config.actor.count,
    };
    let transitions = TransitionsIn::open(&node, sizing, learner.layout)?;
    let params = ParamsOut::open(&node, sizing, learner.algorithm.layout().len())?;
    let metrics = MetricsOut::open(&node, sizing)?;
    let waitset = WaitSetBuilder::new()
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("creating the learner's wait set: {e:?}"))?;
    let _guard = waitset
        .attach_notification(transitions.ready.port())
        .map_err(|e| anyhow::anyhow!("attaching the transitions listener: {e:?}"))?;

    learner.publish(&params)?;
    let mut window = Window::new(learner.counters.updates);
    loop {
        if node.wait(Duration::ZERO).is_err() {
            tracing::info!("termination requested");
            break;
        }
        let mut refused_samples = 0;
        transitions.drain(
            |header, records| learner.accept(header, records),
            |e| {
                refused_samples += 1;
                tracing::error!(error = %e, "transitions sample refused");
            },
        )?;
        learner.refused += refused_samples;
        tracing::debug!(
            received = learner.received(),
            replay = learner.algorithm.replay_len(),
            updates = learner.counters.updates,
            granted = learner.granted,
            "loop"
        );
        let stats = if learner.can_train() {
            learner
                .algorithm
                .update(config.learner.batch_size, &mut learner.rng)?
        } else {
            None
        };
        if let Some(stats) = stats {
            learner.counters.updates += 1;
            window.add(stats);
            let updates = learner.counters.updates;
            if updates.is_multiple_of(config.learner.publish_every) {
                learner.publish(&params)?;
            }
            if updates.is_multiple_of(config.learner.metrics_every) {
                metrics.send(window.report(&learner));
            }
            if updates.is_multiple_of(config.learner.checkpoint_every) {
                learner.checkpoint(checkpoint_dir)?;
            }
        } else {
            // Republish when idle for a while too: a reader whose connection to this publisher
            // was not yet established (a learner restarted while actors waited) gets the
            // parameters, and its budget, through the next send.
            if learner.budget() > learner.granted
                || learner.received() > learner.confirmed
                || learner.last_publish.elapsed() >= REPUBLISH_IDLE
            {
                learner.publish(&params)?;
            }
            params.welcome_new_readers();
            if !services::sleep_until_woken(&waitset, IDLE_WAIT)? {
                break;
            }
            transitions.ready.clear();
        }
    }
    learner.checkpoint(checkpoint_dir)?;
    Ok(LearnerSummary {
        updates: learner.counters.updates,
        env_steps: learner.received(),
        refused: learner.refused,
        lost: learner.lost,
        resumed_from,
    })
}

impl Learner<'_> {
    fn received(&self) -> u64 {
        self.counters.actor_env_steps.iter().sum()
    }

    fn can_train(&self) -> bool {
        self.pace.may_update(
            self.counters.updates,
            self.received(),
            self.algorithm.replay_len(),
        )
    }

    fn budget(&self) -> u64 {
        self.pace.budget(
            self.counters.updates,
            self.received(),
            self.algorithm.replay_len(),
        )
    }

    /// Takes one validated transitions sample into the replay, refusing non-finite records.
    fn accept(&mut self, header: &TransitionHeader, records: &[f32]) {
        if header.actor as usize >= self.counters.actor_env_steps.len() {
            self.refused += 1;
            tracing::error!(
                actor = header.actor,
                actors = self.config.actor.count,
                "transitions from an actor index beyond actor.count refused"
            );
            return;
        }
        let layout = self.layout;
        let (o, a) = (layout.obs_dim, layout.act_dim);
        let mut action = vec![0.0f32; a];
        for record in records.chunks_exact(layout.stride()) {
            if let Err(e) = check_finite("transitions", record) {
                self.refused += 1;
                tracing::warn!(error = %e, actor = header.actor, "transition refused");
                continue;
            }
            for (d, x) in action.iter_mut().enumerate() {
                let (lo, hi) = (self.act_low[d], self.act_high[d]);
                let env_action = record[layout.action() + d].clamp(lo, hi);
                *x = 2.0 * (env_action - lo) / (hi - lo) - 1.0;
            }
            self.algorithm.push(
                (header.actor, record[layout.env()] as u32),
                Step {
                    obs: &record[..o],
                    action: &action,
                    reward: record[layout.reward()],
                    next_obs: &record[layout.next_obs()..layout.next_obs() + o],
                    terminated: record[layout.terminated()] != 0.0,
                    truncated: record[layout.truncated()] != 0.0,
                },
            );
        }
        let actor = header.actor as usize;
        let slot = &mut self.counters.actor_env_steps[actor];
        // Each record is one agent step, `action_repeat` env steps, so a jump in the actor's
        // counter larger than the records carried means transitions that never arrived (sent to
        // a learner that died, or steps the actor refused). Counted and logged, never silent.
        let advanced = self
            .pace
            .transitions_in(header.actor_env_steps.saturating_sub(*slot));
        let missing = advanced.saturating_sub(u64::from(header.count));
        if *slot > 0 && missing > 0 {
            self.lost += missing;
            tracing::warn!(
                actor,
                missing,
                lost_total = self.lost,
                "gap in the transitions stream"
            );
        }
        *slot = (*slot).max(header.actor_env_steps);
    }

    fn publish(&mut self, params: &ParamsOut) -> anyhow::Result<()> {
        self.flat.clear();
        self.algorithm.export(&mut self.flat)?;
        if let Err(e) = check_finite("parameters", &self.flat) {
            anyhow::bail!("the networks diverged, not publishing them: {e}");
        }
        self.counters.publications += 1;
        let budget = self.budget();
        let mut header = ParamsHeader {
            layout_version: LAYOUT_VERSION,
            layout_hash: self.counters.layout_hash,
            version: self.counters.publications,
            updates: self.counters.updates,
            env_steps_budget: budget,
            ..Default::default()
        };
        for (slot, steps) in header
            .actor_env_steps
            .iter_mut()
            .zip(&self.counters.actor_env_steps)
        {
            *slot = *steps;
        }
        params.send(header, &self.flat)?;
        tracing::debug!(
            version = header.version,
            budget,
            updates = header.updates,
            "published"
        );
        self.granted = budget;
        self.confirmed = self.received();
        self.last_publish = Instant::now();
        Ok(())
    }

    fn checkpoint(&mut self, dir: &Path) -> anyhow::Result<()> {
        self.counters.optimizer_steps = self.algorithm.optimizer_steps();
        let path = checkpoint::path_of(dir, CHECKPOINT_STEM, self.counters.updates);
        checkpoint::save(
            &path,
            &self.algorithm.state_tensors()?,
            &serde_json::to_value(&self.counters)?,
        )?;
        checkpoint::prune(dir, CHECKPOINT_STEM, self.config.learner.keep_checkpoints)?;
        tracing::info!(path = %path.display(), updates = self.counters.updates, "checkpoint written");
        Ok(())
    }

    /// Restores the newest loadable checkpoint; damaged newer ones are reported and skipped.
    fn resume(&mut self, dir: &Path) -> anyhow::Result<Option<PathBuf>> {
        let (found, skipped) = checkpoint::latest_valid(dir, CHECKPOINT_STEM);
        for e in &skipped {
            tracing::error!(error = %e, "checkpoint skipped");
        }
        let Some((path, ckpt)) = found else {
            return Ok(None);
        };
        let counters: Counters = serde_json::from_value(ckpt.counters.clone())
            .map_err(|e| anyhow::anyhow!("{}: counters: {e}", path.display()))?;
        anyhow::ensure!(
            counters.layout_hash == self.counters.layout_hash
                && counters.actor_env_steps.len() == self.config.actor.count,
            "{}: written for another network layout or actor count than this config's",
            path.display()
        );
        self.algorithm.restore(&ckpt, &counters.optimizer_steps)?;
        self.rng = StdRng::seed_from_u64(self.config.run.seed ^ counters.updates);
        tracing::info!(path = %path.display(), updates = counters.updates, "resumed from checkpoint");
        self.counters = counters;
        Ok(Some(path))
    }
}

/// Loss means and update rate over the last reporting interval.
struct Window {
    started: Instant,
    start_updates: u64,
    sum: UpdateStats,
    n: u32,
}

impl Window {
    fn new(updates: u64) -> Self {
        Self {
            started: Instant::now(),
            start_updates: updates,
            sum: UpdateStats::default(),
            n: 0,
        }
    }

    fn add(&mut self, s: UpdateStats) {
        self.sum.q_loss += s.q_loss;
        self.sum.policy_loss += s.policy_loss;
        self.sum.entropy += s.entropy;
        self.sum.alpha = s.alpha;
        self.n += 1;
    }

    fn report(&mut self, learner: &Learner<'_>) -> MetricsSample {
        let n = self.n.max(1) as f32;
        let elapsed = self.started.elapsed().as_secs_f32().max(1e-6);
        let rate = (learner.counters.updates - self.start_updates) as f32 / elapsed;
        let record = MetricsSample {
            layout_version: LAYOUT_VERSION,
            kind: MetricKind::Train as u32,
            source: 0,
            episode_length: 0,
            env_steps: learner.received(),
            updates: learner.counters.updates,
            episode_return: 0.0,
            values: [
                self.sum.q_loss / n,
                self.sum.policy_loss / n,
                self.sum.alpha,
                self.sum.entropy / n,
                rate,
                learner.algorithm.replay_len() as f32,
            ],
        };
        *self = Window::new(learner.counters.updates);
        record
    }
}
