//! The rollout actor: steps a batch of environments, acts randomly during the seed phase and then
//! with the latest policy it received, publishes transitions in batches and episode statistics.
//!
//! In mode `cash` each environment follows the policy the cache chose for it ([`cash`]).
//!
//! The actor never runs ahead of the learner's budget: each parameter publication carries the
//! number of env steps the actors may have taken by then (the update-to-data ratio), and an actor
//! that reaches its share flushes what it holds and sleeps on the params event until the next one.

mod cash_mode;
mod estimates;
mod policy;
pub mod ranking;

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use cash_proto::config::{ActorMode, HostRole};
use cash_proto::messages::{PlanPurpose, MAX_ACTORS};
use cash_proto::process::{share, ProcessArgs, LEARNING_FINISHED};
use cash_proto::services::{
    self, CacheClient, Ipc, MetricsOut, ParamsIn, PlanClient, Sizing, TransitionsOut,
};
use cash_proto::{
    MetricKind, MetricsSample, ParamsHeader, RecordTags, RunConfig, RunScope, TransitionLayout,
    LAYOUT_VERSION,
};
use cash_sim::Env;
use iceoryx2::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

pub use cash_mode::CashTotals;
use cash_mode::{Cash, Online};
pub use estimates::{CandidateSource, Settings};
use policy::ActorPolicy;

/// How long a fresh actor waits for the learner's latest parameters, which tell a restarted actor
/// how many env steps it had already contributed.
const RESUME_WAIT: Duration = Duration::from_millis(1500);
/// How long a restarted actor waits for two publications newer than the one it found: the count
/// in the found one may predate samples its killed predecessor delivered but the learner had not
/// yet taken; a publication made after this actor started was made after they were taken (two,
/// because the first may have been computed before the learner's last drain).
const FRESH_COUNT_WAIT: Duration = Duration::from_secs(10);
/// Longest sleep while waiting for budget, after which the actor checks for termination again.
const BUDGET_WAIT: Duration = Duration::from_millis(500);
/// Longest wait for the planner's answer before the actor acts with the policy network instead.
pub(crate) const PLAN_TIMEOUT: Duration = Duration::from_secs(30);

/// A plan request's reset mask with each of its `envs` environments (1 to 32) just reset.
pub(crate) fn every_env(envs: usize) -> u32 {
    u32::MAX >> (32 - envs)
}

/// What an actor did, returned when it finishes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActorSummary {
    /// Env steps this actor took (its share of the run, resumed ones included).
    pub env_steps: u64,
    /// Episodes it finished.
    pub episodes: u64,
    /// Steps refused or episodes ended because of non-finite actions or observations.
    pub bad_steps: u64,
    /// Mode `cash`: what the decisions did.
    pub cash: Option<CashTotals>,
}

/// Entry point of the `cash-actor` binary.
pub fn run_process(
    args: &ProcessArgs,
    index: usize,
    await_learner: bool,
    evaluated_through: u64,
) -> anyhow::Result<()> {
    let (config, scope) = args.load().map_err(anyhow::Error::msg)?;
    let summary = run(
        &config,
        &scope,
        &args.run_dir,
        index,
        (await_learner, evaluated_through),
    )?;
    tracing::info!(?summary, "actor finished");
    Ok(())
}

struct Batch {
    envs: Vec<Box<dyn Env>>,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    /// The actions decided for the next step, in [-1, 1]: what the transitions record.
    unit: Vec<f32>,
    /// The same actions in the environment's bounds, what it is stepped with.
    actions: Vec<f32>,
    returns: Vec<f64>,
    lengths: Vec<u32>,
    /// Environments reset since the last plan (their planner warm starts are dropped).
    just_reset: Vec<bool>,
    /// Environments whose next action a cached policy chose (mode `cash`): what the
    /// transitions' `cached` flag records.
    cached: Vec<bool>,
    /// Env steps per agent step (`env.action_repeat`): what one step of the batch adds to the
    /// step count of each environment.
    repeat: u64,
}

impl Batch {
    /// `actor.envs` environments of the run's task, not reset yet.
    fn new(config: &RunConfig) -> anyhow::Result<Self> {
        let n = config.actor.envs;
        let envs: Vec<Box<dyn Env>> = (0..n)
            .map(|_| cash_sim::make(config.env.id, config.env.action_repeat))
            .collect::<Result<_, _>>()
            .map_err(anyhow::Error::msg)?;
        let spec = envs[0].spec().clone();
        Ok(Self {
            envs,
            obs: vec![0.0; n * spec.obs_dim],
            next_obs: vec![0.0; n * spec.obs_dim],
            unit: vec![0.0; n * spec.act_dim],
            actions: vec![0.0; n * spec.act_dim],
            returns: vec![0.0; n],
            lengths: vec![0; n],
            just_reset: vec![true; n],
            cached: vec![false; n],
            repeat: u64::from(config.env.action_repeat),
        })
    }

    /// `just_reset` as a plan request's bit mask.
    fn reset_mask(&self) -> u32 {
        self.just_reset
            .iter()
            .enumerate()
            .fold(0, |m, (e, &r)| if r { m | (1 << e) } else { m })
    }
}

/// Runs actor `index` of a run (directory `run_dir`) until its share of `run.total_env_steps`
/// is done or it is told to stop (SIGTERM/SIGINT). `(await_learner, evaluated_through)`: see
/// the binary's flags of those names.
pub fn run(
    config: &RunConfig,
    scope: &RunScope,
    run_dir: &Path,
    index: usize,
    (await_learner, evaluated_through): (bool, u64),
) -> anyhow::Result<ActorSummary> {
    anyhow::ensure!(
        index < config.actor.count.min(MAX_ACTORS),
        "actor index {index} is not below actor.count = {}",
        config.actor.count
    );
    let node = services::node(scope, &format!("actor-{index}"))?;
    let params = ParamsIn::open(
        &node,
        Sizing {
            actors: config.actor.count,
        },
    )?;
    let waitset = WaitSetBuilder::new()
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("creating the actor's wait set: {e:?}"))?;
    let _params_guard = waitset
        .attach_notification(params.ready.port())
        .map_err(|e| anyhow::anyhow!("attaching the params listener: {e:?}"))?;
    let mut actor = Actor::open(config, index, run_dir, (&node, &waitset, &params))?;
    if !actor.resume(await_learner, evaluated_through)? {
        return Ok(actor.summary);
    }
    actor.run_to_end()?;
    actor.finish()
}

/// One actor: its environments, its services, and where it stands in the run.
struct Actor<'a> {
    config: &'a RunConfig,
    index: usize,
    /// Sleeps on the params event (budget, confirmations).
    waitset: &'a WaitSet<Ipc>,
    params: &'a ParamsIn,
    transitions: TransitionsOut,
    metrics: MetricsOut,
    planner: Option<PlanClient>,
    /// Mode `cash`: the decisions and the cache's client.
    cash: Option<(Cash, CacheClient)>,
    /// Mode `cash` with `cash.evaluate_agent`: the controller of the CASH agent's evaluation
    /// episodes, apart from training's (its own scratch copies; nothing logged).
    eval_cash: Option<Cash>,
    policy: ActorPolicy,
    spec: cash_sim::EnvSpec,
    batch: Batch,
    recorder: Recorder,
    summary: ActorSummary,
    /// Agent steps recorded as bad as of the last sample sent: the next sample's span covers
    /// the ones since, which carry no record.
    bad_sent: u64,
    /// This actor's share of the run's env steps and of the seed phase.
    total: u64,
    seed_steps: u64,
    base_seed: u64,
    rng: StdRng,
    eval_rng: StdRng,
    next_eval: u64,
    /// The run's [`LEARNING_FINISHED`] file.
    learning_finished: PathBuf,
}

/// The first multiple of `every` past both `steps`, where an actor stands, and
/// `evaluated_through`, where it last evaluated: where it evaluates next. The learner's count
/// that a resumed actor starts from may be a few steps short of the evaluation its predecessor
/// made (transitions in flight at the stop), hence the count at that evaluation beside it.
fn next_evaluation(steps: u64, evaluated_through: u64, every: u64) -> u64 {
    (steps.max(evaluated_through) / every.max(1) + 1) * every
}

/// How an actor's wait for the learner's first publication ended.
enum FirstPublication {
    /// Parameters taken (or, for a fresh run's actor, none within `RESUME_WAIT`).
    Taken,
    /// Told to stop while waiting.
    Stopped,
    /// The learner had already finished the run's learning: every env step was taken.
    LearningFinished,
}

impl<'a> Actor<'a> {
    /// Builds the environments and opens the services besides `params`.
    fn open(
        config: &'a RunConfig,
        index: usize,
        run_dir: &Path,
        (node, waitset, params): (&'a Node<Ipc>, &'a WaitSet<Ipc>, &'a ParamsIn),
    ) -> anyhow::Result<Self> {
        let sizing = Sizing {
            actors: config.actor.count,
        };
        let batch = Batch::new(config)?;
        let spec = batch.envs[0].spec().clone();
        let n_envs = batch.envs.len();
        let layout = TransitionLayout {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
        };
        let transitions = TransitionsOut::open(
            node,
            sizing,
            layout,
            index as u32,
            config.actor.publish_batch + n_envs,
        )?;
        let metrics = MetricsOut::open(node, sizing)?;
        let policy = ActorPolicy::new(config, &spec)?;
        let planner = if config.plans() {
            Some(PlanClient::open(
                node,
                sizing,
                index as u32,
                (spec.obs_dim, spec.act_dim, config.actor.plan_request_envs()),
            )?)
        } else {
            None
        };
        let cash = match config.actor.mode {
            ActorMode::Cash => {
                let log = run_dir.join(cash::decision_log::file_name(index));
                let client = CacheClient::open(
                    node,
                    sizing,
                    index as u32,
                    (spec.obs_dim, spec.act_dim, config.cash.candidates),
                )?;
                Some((
                    Cash::new(config, &spec, n_envs, run_dir, Some(&log))?,
                    client,
                ))
            }
            ActorMode::Policy | ActorMode::Planner => None,
        };
        let eval_cash = match config.actor.mode {
            ActorMode::Cash if config.cash.evaluate_agent && index == 0 => Some(Cash::new(
                config,
                &spec,
                config.actor.eval_episodes,
                run_dir,
                None,
            )?),
            _ => None,
        };
        let base_seed = config.run.seed.wrapping_add(1000 * index as u64);
        Ok(Self {
            config,
            index,
            waitset,
            params,
            transitions,
            metrics,
            planner,
            cash,
            eval_cash,
            policy,
            recorder: Recorder::new(layout, index, config.actor.publish_batch + n_envs),
            spec,
            batch,
            summary: ActorSummary::default(),
            bad_sent: 0,
            total: share(config.run.total_env_steps, config.actor.count, index),
            seed_steps: share(config.actor.seed_steps, config.actor.count, index),
            base_seed,
            rng: StdRng::seed_from_u64(base_seed),
            eval_rng: StdRng::seed_from_u64(base_seed ^ 0x5eed_e7a1),
            next_eval: 0,
            learning_finished: run_dir.join(LEARNING_FINISHED),
        })
    }

    /// Finds where this actor stands (a restarted actor resumes its count from what the learner
    /// received from it), seeds its generator, resets its environments and schedules its next
    /// evaluation past `evaluated_through` too. `Ok(false)` when there is nothing left to do:
    /// told to stop, or the run's learning already over.
    fn resume(&mut self, await_learner: bool, evaluated_through: u64) -> anyhow::Result<bool> {
        match self.await_first_publication(await_learner)? {
            FirstPublication::Taken => {}
            FirstPublication::Stopped => return Ok(false),
            FirstPublication::LearningFinished => {
                tracing::info!(
                    "the run's learning finished before this actor heard from its learner: its share was taken"
                );
                self.summary.env_steps = self.total;
                return Ok(false);
            }
        }
        if self
            .policy
            .header
            .is_some_and(|h| h.actor_env_steps[self.index] > 0)
        {
            await_fresh_count(self.waitset, self.params, &mut self.policy)?;
        }
        let steps = self
            .policy
            .header
            .map_or(0, |h| h.actor_env_steps[self.index])
            .min(self.total);
        self.summary.env_steps = steps;
        self.next_eval = next_evaluation(steps, evaluated_through, self.config.actor.eval_every);
        if steps > 0 {
            tracing::info!(
                env_steps = steps,
                evaluated_through,
                next_evaluation = self.next_eval,
                "resuming after a restart"
            );
        }
        // A resumed actor's generator is seeded by where it resumes too, so that it does not
        // draw again what its predecessor drew from the start (a fresh actor: the seed alone).
        self.rng =
            StdRng::seed_from_u64(self.base_seed ^ steps.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let o = self.spec.obs_dim;
        for (e, env) in self.batch.envs.iter_mut().enumerate() {
            env.reset(self.rng.random(), &mut self.batch.obs[e * o..(e + 1) * o]);
        }
        self.bad_sent = self.summary.bad_steps;
        Ok(true)
    }

    /// Takes the learner's first publication. A fresh run's actor waits for it up to
    /// `RESUME_WAIT`, then starts its seed phase meanwhile. Two actors wait as long as it takes:
    /// one on an actors host (`link.role = "actors"`), where the count of env steps it already
    /// contributed lives only on the learner host, which may still be connecting or restarting;
    /// and one told `await_learner` (a resumed run, or a restarted actor), whose learner may need
    /// seconds to restore a large replay, or may be failing to start. Either, started from zero,
    /// would redo its share and log episodes from env step 0 again. A learner that has finished
    /// the run publishes nothing more, and says so in [`LEARNING_FINISHED`], which the wait
    /// reads on each wake-up: at most every `BUDGET_WAIT`, only while no parameters came.
    fn await_first_publication(&mut self, await_learner: bool) -> anyhow::Result<FirstPublication> {
        let wait_always = await_learner || self.config.link.role == HostRole::Actors;
        let deadline = std::time::Instant::now() + RESUME_WAIT;
        let mut announced = false;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            let timeout = if wait_always { BUDGET_WAIT } else { left };
            if !services::sleep_until_woken(self.waitset, timeout)? {
                return Ok(FirstPublication::Stopped);
            }
            self.params.ready.clear();
            self.policy.take_latest(self.params)?;
            if self.policy.header.is_some() || !wait_always && left.is_zero() {
                return Ok(FirstPublication::Taken);
            }
            if self.learning_finished.is_file() {
                return Ok(FirstPublication::LearningFinished);
            }
            if wait_always && !announced && left.is_zero() {
                tracing::info!("waiting for the learner's parameters");
                announced = true;
            }
        }
    }

    /// Acts, steps and publishes until this actor's share is done or it is told to stop.
    fn run_to_end(&mut self) -> anyhow::Result<()> {
        let publish_at = self.config.actor.publish_batch * self.recorder.layout.stride();
        loop {
            if services::stop_requested() {
                tracing::info!("termination requested");
                return Ok(());
            }
            take_and_confirm(
                &mut self.policy,
                self.params,
                &mut self.transitions,
                self.index,
            )?;
            self.transitions.resend_stale()?;
            if self.summary.env_steps >= self.total {
                return Ok(());
            }
            let limit = self.budget();
            if self.summary.env_steps >= limit {
                tracing::debug!(
                    steps = self.summary.env_steps,
                    limit,
                    version = self.policy.header.map(|h| h.version),
                    "waiting for budget"
                );
                // Even an empty sample carries this actor's step count: a restarted learner
                // learns where the actor is and grants budget from there.
                self.flush()?;
                if !services::sleep_until_woken(self.waitset, BUDGET_WAIT)? {
                    return Ok(());
                }
                self.params.ready.clear();
                continue;
            }
            self.act()?;
            self.step();
            if self.recorder.records.len() >= publish_at {
                self.flush()?;
            }
            self.evaluate_if_due()?;
        }
    }

    /// The env steps this actor may have taken by now: its share of the learner's budget, and
    /// the seed phase in any case.
    fn budget(&self) -> u64 {
        let (count, index) = (self.config.actor.count, self.index);
        match self.policy.header {
            // Across hosts, hosts come and go: the present actors take up an absent one's part.
            // On one host the supervisor starts and restarts every actor, and each keeps its
            // fixed share (so that no actor finishes its share of the run long before another).
            Some(h) if self.config.link.enabled() => {
                budget_share(&h, count, index).max(self.seed_steps)
            }
            Some(h) => share(h.env_steps_budget, count, index).max(self.seed_steps),
            None => self.seed_steps,
        }
    }

    /// Sends the recorded transitions (possibly none: the sample still carries the count).
    fn flush(&mut self) -> anyhow::Result<()> {
        let skipped = (self.summary.bad_steps - self.bad_sent) as u32;
        self.transitions
            .send(&self.recorder.records, skipped, self.summary.env_steps)?;
        self.bad_sent = self.summary.bad_steps;
        self.recorder.records.clear();
        Ok(())
    }

    /// The batch's actions: random in the seed phase, then the cache's choices (mode `cash`)
    /// or the online policy's.
    fn act(&mut self) -> anyhow::Result<()> {
        let env_steps = self.summary.env_steps;
        if env_steps < self.seed_steps || self.policy.header.is_none() {
            // Uniform over the action box, as the references' seed phase.
            for u in &mut self.batch.unit {
                *u = self.rng.random_range(-1.0..=1.0);
            }
            self.batch.cached.fill(false);
            return Ok(());
        }
        let online = Online {
            policy: &self.policy,
            planner: self.planner.as_ref(),
            env_steps,
        };
        if let Some((cash, client)) = &mut self.cash {
            let timeout = Duration::from_millis(self.config.cash.query_timeout_ms);
            let mut query = |state: &[f32], candidates: &[f32], estimates: &[f64]| {
                Ok(client.query(state, candidates, estimates, timeout)?)
            };
            let (batch, spec, rng) = (&mut self.batch, &self.spec, &mut self.rng);
            cash_actions(cash, batch, spec, online, &mut query, rng)
        } else {
            online_actions(&mut self.batch, online, &mut self.rng)
        }
    }

    /// One step of every environment; finished episodes are reported, and mode `cash` counts
    /// the steps of each environment's choice.
    fn step(&mut self) {
        self.batch
            .step(&mut self.recorder, &mut self.summary, &mut self.rng);
        for episode in self.recorder.episodes.drain(..) {
            self.metrics.send(episode);
        }
        if let Some((cash, _)) = &mut self.cash {
            for e in 0..self.batch.envs.len() {
                cash.stepped(e);
                if self.batch.lengths[e] == 0 {
                    cash.episode_started(e);
                }
            }
        }
    }

    /// Actor 0 evaluates every `actor.eval_every` env steps once it holds a policy.
    fn evaluate_if_due(&mut self) -> anyhow::Result<()> {
        let every = self.config.actor.eval_every;
        let due = self.index == 0 && every > 0 && self.summary.env_steps >= self.next_eval;
        if !due || self.policy.header.is_none() {
            return Ok(());
        }
        self.next_eval += every;
        let env_steps = self.summary.env_steps;
        let online = Online {
            policy: &self.policy,
            planner: self.planner.as_ref(),
            env_steps,
        };
        let (mean, length) =
            evaluate(self.config, online, None, &mut self.eval_rng).context("evaluation")?;
        self.send_evaluation(MetricKind::Eval, mean, length);
        tracing::info!(
            env_steps,
            eval_return = mean,
            cash = ?self.cash.as_ref().map(|(c, _)| &c.totals),
            "evaluation"
        );
        let Some((agent, (_, client))) = self.eval_cash.as_mut().zip(self.cash.as_mut()) else {
            return Ok(());
        };
        let timeout = Duration::from_millis(self.config.cash.query_timeout_ms);
        let mut query = |state: &[f32], candidates: &[f32], estimates: &[f64]| {
            Ok(client.query(state, candidates, estimates, timeout)?)
        };
        // The evaluation's controller counts one evaluation at a time.
        agent.totals = CashTotals::default();
        let (mean, length) = evaluate(
            self.config,
            online,
            Some((&mut *agent, &mut query)),
            &mut self.eval_rng,
        )
        .context("evaluation of the CASH agent")?;
        tracing::info!(
            env_steps,
            eval_return = mean,
            cash = ?agent.totals,
            "evaluation of the CASH agent"
        );
        self.send_evaluation(MetricKind::CashEval, mean, length);
        Ok(())
    }

    /// Reports an evaluation (`kind` `Eval` or `CashEval`) begun at this actor's env steps.
    fn send_evaluation(&self, kind: MetricKind, mean: f64, length: u32) {
        self.metrics.send(MetricsSample {
            layout_version: LAYOUT_VERSION,
            kind: kind as u32,
            source: self.index as u32,
            episode_length: length,
            env_steps: self.summary.env_steps,
            updates: self.policy.header.map_or(0, |h| h.updates),
            episode_return: mean as f32,
            ..Default::default()
        });
    }

    /// Sends what is left and waits for the learner to confirm it; the actor's summary.
    fn finish(mut self) -> anyhow::Result<ActorSummary> {
        self.flush()?;
        wait_until_received(
            (self.waitset, self.params, &mut self.transitions),
            &mut self.policy,
            self.index,
            self.summary.env_steps,
        );
        let mut summary = self.summary;
        summary.cash = self.cash.map(|(c, _)| c.totals);
        Ok(summary)
    }
}

/// The env steps actor `index` of `count` of a multi-host run may have taken by the next
/// publication: what it has
/// delivered plus its part of the budget not yet used, split among the actors the learner hears
/// from (this one counted), so that the present actors take up the part of one that is absent
/// (an actors host that joins later, an actor that has finished its share) and the actors
/// together stay within the budget. With every actor present and level, each gets its fixed
/// share, `budget / count`.
fn budget_share(h: &ParamsHeader, count: usize, index: usize) -> u64 {
    let count = count.min(MAX_ACTORS);
    let delivered: u64 = h.actor_env_steps[..count].iter().sum();
    let present = (h.active_actors | 1 << index) & ((1u64 << count) - 1);
    let unused = h.env_steps_budget.saturating_sub(delivered);
    h.actor_env_steps[index] + unused.div_ceil(u64::from(present.count_ones()))
}

/// Takes the latest parameters; a new publication confirms this actor's samples up to the
/// learner's count of its env steps.
fn take_and_confirm(
    policy: &mut ActorPolicy,
    params: &ParamsIn,
    transitions: &mut TransitionsOut,
    index: usize,
) -> Result<(), services::ServiceError> {
    let before = policy.header.map(|h| h.version);
    policy.take_latest(params)?;
    if let Some(h) = policy.header.filter(|h| Some(h.version) != before) {
        transitions.publication_seen();
        transitions.confirm(h.actor_env_steps[index]);
    }
    Ok(())
}

/// Waits (at most `FRESH_COUNT_WAIT`) for two publications newer than the one `policy` holds.
fn await_fresh_count(
    waitset: &WaitSet<Ipc>,
    params: &ParamsIn,
    policy: &mut ActorPolicy,
) -> anyhow::Result<()> {
    let found = policy.header.map_or(0, |h| h.version);
    let deadline = std::time::Instant::now() + FRESH_COUNT_WAIT;
    while policy.header.is_some_and(|h| h.version < found + 2) {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        if left.is_zero() {
            tracing::warn!("no fresh publication from the learner; resuming from the count found");
            break;
        }
        if !services::sleep_until_woken(waitset, left.min(BUDGET_WAIT))? {
            break;
        }
        params.ready.clear();
        policy.take_latest(params)?;
    }
    Ok(())
}

/// The online policy's actions for the whole batch: planned (the environments in
/// `batch.just_reset` drop their warm starts), or from π when there is no planner or no plan.
fn online_actions(
    batch: &mut Batch,
    Online {
        policy,
        planner,
        env_steps,
    }: Online<'_>,
    rng: &mut StdRng,
) -> anyhow::Result<()> {
    let n_envs = batch.envs.len();
    if let Some(client) = planner {
        let mask = batch.reset_mask();
        match client.plan(
            &batch.obs,
            mask,
            PlanPurpose::Train,
            env_steps,
            &mut batch.unit,
            PLAN_TIMEOUT,
        ) {
            Ok(_) => {
                batch.just_reset.fill(false);
                return Ok(());
            }
            Err(e) => tracing::warn!(error = %e, "no plan; acting with the policy network"),
        }
    }
    let unit = policy.act_unit(&batch.obs, n_envs, false, rng)?;
    batch.unit.copy_from_slice(&unit);
    Ok(())
}

/// Mode `cash`: each environment whose steps are up decides which policy it follows, then the
/// online policy acts for those that follow it and each cached policy for its own.
fn cash_actions(
    cash: &mut Cash,
    batch: &mut Batch,
    spec: &cash_sim::EnvSpec,
    online: Online<'_>,
    query: &mut cash_mode::Query<'_>,
    rng: &mut StdRng,
) -> anyhow::Result<()> {
    let a = spec.act_dim;
    let all = |_: usize| true;
    let just_reset = &mut batch.just_reset;
    cash.decide_each((&batch.envs, &batch.obs), all, online, (rng, query), |e| {
        just_reset[e] = true
    })?;
    // Cached actions first: a policy that left the store hands its environment to the online one.
    let cached = cash.cached_actions(&batch.obs, all, |e| just_reset[e] = true)?;
    if cached.iter().any(Option::is_none) {
        online_actions(batch, online, rng)?;
    }
    for (e, u) in cached.iter().enumerate() {
        if let Some(u) = u {
            batch.unit[e * a..(e + 1) * a].copy_from_slice(u);
        }
        batch.cached[e] = u.is_some();
    }
    Ok(())
}

/// Most time a finishing actor waits for the learner to confirm its last transitions.
const FINAL_WAIT: Duration = Duration::from_secs(10);

/// Waits until the learner's parameters show that it received all `steps` of this actor: a
/// publisher that exits while its samples are still unread in the learner's buffer takes them
/// with it. Unconfirmed samples are sent again meanwhile, as in the run.
fn wait_until_received(
    (waitset, params, transitions): (&WaitSet<Ipc>, &ParamsIn, &mut TransitionsOut),
    policy: &mut ActorPolicy,
    index: usize,
    steps: u64,
) {
    let deadline = std::time::Instant::now() + FINAL_WAIT;
    while policy
        .header
        .is_none_or(|h| h.actor_env_steps[index] < steps)
    {
        if std::time::Instant::now() >= deadline {
            tracing::warn!(
                steps,
                "the learner did not confirm the last transitions in time"
            );
            return;
        }
        if !services::sleep_until_woken(waitset, BUDGET_WAIT).unwrap_or(false) {
            return;
        }
        params.ready.clear();
        if let Err(e) = take_and_confirm(policy, params, transitions, index) {
            tracing::warn!(error = %e, "receiving parameters failed");
        }
        if let Err(e) = transitions.resend_stale() {
            tracing::warn!(error = %e, "sending transitions again failed");
        }
    }
}

/// What stepping the batch produces for the actor to send: transitions and finished episodes.
struct Recorder {
    layout: TransitionLayout,
    /// The actor's index, the episodes' `source`.
    source: u32,
    /// Transitions recorded since the last sample sent.
    records: Vec<f32>,
    /// Episodes finished in the last step, to report.
    episodes: Vec<MetricsSample>,
}

impl Recorder {
    /// A recorder for actor `index`, with room for `capacity` transitions.
    fn new(layout: TransitionLayout, index: usize, capacity: usize) -> Self {
        Self {
            layout,
            source: index as u32,
            records: Vec::with_capacity(capacity * layout.stride()),
            episodes: Vec::new(),
        }
    }
}

impl Batch {
    /// Steps every environment once with `unit` (mapped to the bounds), records the transitions
    /// (their actions as decided, in [-1, 1]) and finished episodes, counts the env steps, and
    /// resets environments whose episode ended or whose simulation diverged (that step is not
    /// recorded).
    fn step(&mut self, out: &mut Recorder, summary: &mut ActorSummary, rng: &mut StdRng) {
        let (o, a) = (out.layout.obs_dim, out.layout.act_dim);
        self.envs[0].spec().to_bounds(&self.unit, &mut self.actions);
        for e in 0..self.envs.len() {
            let action = &self.actions[e * a..(e + 1) * a];
            let next = &mut self.next_obs[e * o..(e + 1) * o];
            let obs = &mut self.obs[e * o..(e + 1) * o];
            let outcome = match self.envs[e].step(action, next) {
                Ok(out) => out,
                Err(err @ cash_sim::EnvError::Diverged { .. }) => {
                    // The physics blew up (MuJoCo reset its data): the transition is
                    // meaningless, so it is not recorded and the episode starts over.
                    summary.bad_steps += 1;
                    tracing::warn!(error = %err, env = e, "episode ended and not recorded");
                    self.envs[e].reset(rng.random(), obs);
                    self.returns[e] = 0.0;
                    self.lengths[e] = 0;
                    self.just_reset[e] = true;
                    continue;
                }
                Err(err) => {
                    summary.bad_steps += 1;
                    tracing::error!(error = %err, env = e, "step refused");
                    continue;
                }
            };
            out.layout.push(
                &mut out.records,
                obs,
                &self.unit[e * a..(e + 1) * a],
                outcome.reward as f32,
                next,
                RecordTags {
                    terminated: outcome.terminated,
                    truncated: outcome.truncated,
                    env: e,
                    cached: self.cached[e],
                },
            );
            self.returns[e] += outcome.reward;
            self.lengths[e] += 1;
            obs.copy_from_slice(next);
            if outcome.terminated || outcome.truncated {
                summary.episodes += 1;
                out.episodes.push(MetricsSample {
                    layout_version: LAYOUT_VERSION,
                    kind: MetricKind::Episode as u32,
                    source: out.source,
                    episode_length: self.lengths[e],
                    env_steps: summary.env_steps + (e as u64 + 1) * self.repeat,
                    updates: 0,
                    episode_return: self.returns[e] as f32,
                    ..Default::default()
                });
                self.envs[e].reset(rng.random(), obs);
                self.returns[e] = 0.0;
                self.lengths[e] = 0;
                self.just_reset[e] = true;
            }
        }
        // Every environment of the batch took one agent step, diverged ones included: their
        // physics ran too.
        summary.env_steps += self.envs.len() as u64 * self.repeat;
    }
}

/// Mean return and mean length of `actor.eval_episodes` episodes with the deterministic policy, on
/// environments of its own (their steps are not counted as training steps). The episodes run side
/// by side, so that in planner mode each step is one plan request for all of them (evaluation
/// costs as many plans as the episodes have steps, and batching them keeps it one call per step);
/// `online` is the policy, the planner and the actor's training env steps (which set the
/// planner's schedules). With `agent` (mode `cash`) the episodes are the CASH agent's: each
/// decides which policy it follows as training does, the online one acting through the plan and
/// each cached one by its mean.
fn evaluate(
    config: &RunConfig,
    online: Online<'_>,
    mut agent: Option<(&mut Cash, &mut cash_mode::Query<'_>)>,
    rng: &mut StdRng,
) -> anyhow::Result<(f64, u32)> {
    let Online {
        policy,
        planner,
        env_steps,
    } = online;
    let n = config.actor.eval_episodes;
    let mut envs = (0..n)
        .map(|_| cash_sim::make(config.env.id, config.env.action_repeat))
        .collect::<Result<Vec<_>, _>>()
        .map_err(anyhow::Error::msg)?;
    let spec = envs[0].spec().clone();
    let (o, a) = (spec.obs_dim, spec.act_dim);
    let mut obs = vec![0.0; n * o];
    for (e, env) in envs.iter_mut().enumerate() {
        env.reset(rng.random(), &mut obs[e * o..(e + 1) * o]);
    }
    if let Some((cash, _)) = &mut agent {
        (0..n).for_each(|e| cash.episode_started(e));
    }
    let mut actions = vec![0.0; n * a];
    let mut unit = vec![0.0f32; n * a];
    let (mut returns, mut lengths) = (vec![0.0f64; n], vec![0u64; n]);
    let mut running = vec![true; n];
    // Every environment has just been reset (n ≤ 32, checked by the config).
    let mut mask = every_env(n);
    while running.iter().any(|&r| r) {
        if let Some((cash, query)) = &mut agent {
            // Decisions first: an environment handed back to the online policy plans afresh.
            let active = |e: usize| running[e];
            cash.decide_each((&envs, &obs), active, online, (rng, *query), |e| {
                mask |= 1 << e
            })?;
        }
        // In planner mode the evaluation acts on the plan without exploration noise; a finished
        // episode's environment stays in the request (frozen) so that every environment keeps its
        // warm start, and its plan is ignored.
        let planned = planner.map(|client| {
            client.plan(
                &obs,
                mask,
                PlanPurpose::Evaluate,
                env_steps,
                &mut unit,
                PLAN_TIMEOUT,
            )
        });
        match planned {
            Some(Ok(_)) => spec.to_bounds(&unit, &mut actions),
            Some(Err(e)) => {
                tracing::warn!(error = %e, "no plan for the evaluation; acting with the policy");
                policy.act(&obs, n, true, rng, &mut actions)?;
            }
            None => policy.act(&obs, n, true, rng, &mut actions)?,
        }
        mask = 0;
        if let Some((cash, _)) = &mut agent {
            let cached = cash.cached_actions(&obs, |e| running[e], |e| mask |= 1 << e)?;
            for (e, u) in cached.iter().enumerate() {
                if let Some(u) = u {
                    spec.to_bounds(u, &mut actions[e * a..(e + 1) * a]);
                }
            }
        }
        for (e, env) in envs.iter_mut().enumerate() {
            if !running[e] {
                continue;
            }
            let (action, next) = (&actions[e * a..(e + 1) * a], &mut obs[e * o..(e + 1) * o]);
            match env.step(action, next) {
                Ok(out) => {
                    returns[e] += out.reward;
                    lengths[e] += 1;
                    running[e] = !(out.terminated || out.truncated);
                }
                Err(err @ cash_sim::EnvError::Diverged { .. }) => {
                    tracing::warn!(error = %err, "evaluation episode cut short");
                    running[e] = false;
                }
                Err(err) => return Err(err.into()),
            }
            if let Some((cash, _)) = &mut agent {
                cash.stepped(e);
            }
        }
    }
    let mean = returns.iter().sum::<f64>() / n as f64;
    Ok((mean, (lengths.iter().sum::<u64>() / n as u64) as u32))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cash_proto::config::EnvId;

    fn header(budget: u64, steps: &[u64], active: u64) -> ParamsHeader {
        let mut h = ParamsHeader {
            env_steps_budget: budget,
            active_actors: active,
            ..Default::default()
        };
        h.actor_env_steps[..steps.len()].copy_from_slice(steps);
        h
    }

    #[test]
    fn present_actors_take_up_the_budget_of_an_absent_one() {
        // Two actors, both present and level: each its half, as with fixed shares.
        let level = header(4000, &[1000, 1000], 0b11);
        assert_eq!(budget_share(&level, 2, 0), 2000);
        assert_eq!(budget_share(&level, 2, 1), 2000);
        // Actor 1 absent (its host not up yet): actor 0 may take all that is unused.
        let alone = header(4000, &[2000, 0], 0b01);
        assert_eq!(budget_share(&alone, 2, 0), 4000);
        // Actor 1 joins: each gets half of what is left, and the two stay within the budget.
        let joined = header(6000, &[4000, 0], 0b11);
        assert_eq!(budget_share(&joined, 2, 0), 5000);
        assert_eq!(budget_share(&joined, 2, 1), 1000);
        // An actor not yet heard from counts itself present.
        assert_eq!(budget_share(&header(4000, &[2000, 0], 0b01), 2, 1), 1000);
        // One actor: the whole budget, whatever the mask says.
        assert_eq!(budget_share(&header(900, &[300], 0), 1, 0), 900);
    }

    #[test]
    fn a_resumed_actor_evaluates_next_past_both_its_count_and_its_last_evaluation() {
        // Fresh: the first evaluation at eval_every.
        assert_eq!(next_evaluation(0, 0, 10_000), 10_000);
        // Resumed 24 steps short of an evaluation that was not made: it is made.
        assert_eq!(next_evaluation(69_976, 60_000, 10_000), 70_000);
        // ... and one that was made (the seed-2 walker-run case): the next one, not it again.
        assert_eq!(next_evaluation(69_976, 70_000, 10_000), 80_000);
        // An evaluation made a few steps past its multiple (a batch of environments).
        assert_eq!(next_evaluation(20_010, 20_016, 10_000), 30_000);
        // Resumed past the last evaluation: the next multiple of its own count.
        assert_eq!(next_evaluation(34_000, 30_000, 10_000), 40_000);
    }

    #[test]
    fn a_diverged_environment_is_reset_and_its_step_not_recorded() {
        let spec = cash_sim::make(EnvId::Walker2dV5, 1).unwrap().spec().clone();
        let (o, a) = (spec.obs_dim, spec.act_dim);
        let mut batch = Batch {
            envs: (0..2)
                .map(|_| cash_sim::make(EnvId::Walker2dV5, 2).unwrap())
                .collect(),
            obs: vec![0.0; 2 * o],
            next_obs: vec![0.0; 2 * o],
            unit: vec![0.1; 2 * a],
            actions: vec![0.0; 2 * a],
            returns: vec![0.0; 2],
            lengths: vec![0; 2],
            just_reset: vec![true; 2],
            cached: vec![false, true],
            repeat: 2,
        };
        for (e, env) in batch.envs.iter_mut().enumerate() {
            env.reset(e as u64, &mut batch.obs[e * o..(e + 1) * o]);
        }
        // Env 1's velocities beyond MuJoCo's limit: its next step diverges.
        let mut blown = batch.envs[1].snapshot();
        let joints = batch.envs[1].joint_state().len();
        blown[2..2 + joints].fill(1e12);
        batch.envs[1]
            .restore(&blown, &mut batch.obs[o..2 * o])
            .unwrap();
        let layout = TransitionLayout {
            obs_dim: o,
            act_dim: a,
        };
        let mut out = Recorder::new(layout, 0, 4);
        let mut summary = ActorSummary::default();
        let mut rng = StdRng::seed_from_u64(0);
        batch.step(&mut out, &mut summary, &mut rng);
        assert_eq!(summary.bad_steps, 1);
        assert_eq!(
            out.records.len(),
            layout.stride(),
            "only env 0's transition"
        );
        assert!(batch.obs.iter().all(|x| x.is_finite()));
        batch.step(&mut out, &mut summary, &mut rng);
        assert_eq!(
            (summary.bad_steps, out.records.len()),
            (1, 3 * layout.stride())
        );
        assert_eq!(batch.lengths, vec![2, 1]);
        assert_eq!(
            summary.env_steps, 8,
            "2 envs × 2 agent steps × action repeat 2"
        );
        assert!(out.episodes.is_empty());
    }

    #[test]
    fn a_transition_records_the_decided_action_and_the_env_steps_in_its_bounds() {
        // Humanoid's bounds are [-0.4, 0.4]: 0.5 decided is 0.2 applied.
        let mut batch = Batch {
            envs: vec![cash_sim::make(EnvId::HumanoidV5, 1).unwrap()],
            obs: Vec::new(),
            next_obs: Vec::new(),
            unit: vec![0.5; 17],
            actions: vec![0.0; 17],
            returns: vec![0.0],
            lengths: vec![0],
            just_reset: vec![true],
            cached: vec![false],
            repeat: 1,
        };
        let spec = batch.envs[0].spec().clone();
        let (o, a) = (spec.obs_dim, spec.act_dim);
        batch.obs = vec![0.0; o];
        batch.next_obs = vec![0.0; o];
        batch.envs[0].reset(3, &mut batch.obs);
        let mut reference = cash_sim::make(EnvId::HumanoidV5, 1).unwrap();
        let mut expected = vec![0.0; o];
        reference.reset(3, &mut expected);
        let mut applied = vec![0.0; a];
        spec.to_bounds(&[0.5; 17], &mut applied);
        assert!(
            applied.iter().all(|x| (x - 0.2).abs() < 1e-6),
            "{applied:?}"
        );
        reference.step(&applied, &mut expected).unwrap();

        let layout = TransitionLayout {
            obs_dim: o,
            act_dim: a,
        };
        let mut out = Recorder::new(layout, 0, 1);
        let mut rng = StdRng::seed_from_u64(0);
        batch.step(&mut out, &mut ActorSummary::default(), &mut rng);
        let record = &out.records[..layout.stride()];
        assert_eq!(&record[layout.action()..layout.reward()], &[0.5; 17][..]);
        let next = &record[layout.next_obs()..layout.next_obs() + o];
        assert_eq!(next, &expected[..], "stepped with 0.2");
    }

    #[test]
    fn the_cash_agent_s_evaluation_acts_with_the_policy_its_decisions_choose() {
        use cash::query::ONLINE_ID;
        use cash_proto::config::OnlineActs;
        use cash_proto::services::CacheAnswer;
        let mut config = cash_mode::tests::walker_config(2);
        config.actor.eval_episodes = 2;
        config.cash.online = OnlineActs::Policy;
        let spec = cash_sim::make(EnvId::Walker2dV5, 2).unwrap().spec().clone();
        let dir = tempfile::tempdir().unwrap();
        let kind = cash::policy::online_kind_for(&config, &spec).unwrap();
        let (_store, id, stored) = cash_mode::tests::store_untrained(&config, dir.path(), kind);
        let mut cash = Cash::new(&config, &spec, 2, dir.path(), None).unwrap();
        let mut policy = ActorPolicy::new(&config, &spec).unwrap();
        policy.randomise(7);
        let answer = |chosen| {
            move |_: &[f32], _: &[f32], _: &[f64]| {
                Ok(CacheAnswer {
                    chosen,
                    gap: 1.0,
                    params_version: 1,
                    ranking: Vec::new(),
                })
            }
        };
        let online = cash_mode::tests::online(&policy);
        let evaluation = |agent: Option<(&mut Cash, &mut cash_mode::Query<'_>)>| {
            evaluate(&config, online, agent, &mut StdRng::seed_from_u64(5)).unwrap()
        };

        // Every decision chooses the stored policy: the episodes are its mean's, by hand.
        let by_stored = evaluation(Some((&mut cash, &mut answer(id))));
        let mut rng = StdRng::seed_from_u64(5);
        let mut envs: Vec<_> = (0..2)
            .map(|_| cash_sim::make(EnvId::Walker2dV5, 2).unwrap())
            .collect();
        let (o, a) = (spec.obs_dim, spec.act_dim);
        let mut obs = vec![vec![0.0; o]; 2];
        for (env, x) in envs.iter_mut().zip(&mut obs) {
            env.reset(rng.random(), x);
        }
        let (mut returns, mut steps) = (vec![0.0f64; 2], 0);
        for ((env, x), ret) in envs.iter_mut().zip(&mut obs).zip(&mut returns) {
            let (mut unit, mut action) = (vec![0.0; a], vec![0.0; a]);
            loop {
                stored.act(x, &mut unit).unwrap();
                spec.to_bounds(&unit, &mut action);
                let out = env.step(&action, x).unwrap();
                *ret += out.reward;
                steps += 1;
                if out.terminated || out.truncated {
                    break;
                }
            }
        }
        assert_eq!(
            by_stored,
            (returns.iter().sum::<f64>() / 2.0, (steps / 2) as u32)
        );

        // Every decision chooses online: the online policy's own evaluation, to the bit.
        let by_online = evaluation(Some((&mut cash, &mut answer(ONLINE_ID))));
        assert_eq!(by_online, evaluation(None));
        assert_ne!(by_online.0, by_stored.0, "two policies that act apart");
        assert!(cash.totals.decisions > 0 && cash.totals.cached_env_steps > 0);
    }
}
