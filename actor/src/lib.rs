//! The rollout actor: steps a batch of environments, acts randomly during the seed phase and then
//! with the latest policy it received, publishes transitions in batches and episode statistics.
//!
//! In mode `cash` each environment follows the policy the cache chose for it ([`cash`]).
//!
//! The actor never runs ahead of the learner's budget: each parameter publication carries the
//! number of env steps the actors may have taken by then (the update-to-data ratio), and an actor
//! that reaches its share flushes what it holds and sleeps on the params event until the next one.

mod cash_mode;
mod policy;

use std::path::Path;
use std::time::Duration;

use anyhow::Context;
use cash_proto::config::ActorMode;
use cash_proto::messages::MAX_ACTORS;
use cash_proto::process::{share, ProcessArgs};
use cash_proto::services::{
    self, CacheClient, Ipc, MetricsOut, ParamsIn, PlanClient, Sizing, TransitionsOut,
};
use cash_proto::{
    MetricKind, MetricsSample, RunConfig, RunScope, TransitionLayout, LAYOUT_VERSION,
};
use cash_sim::Env;
use iceoryx2::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use cash_mode::Cash;
pub use cash_mode::CashTotals;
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
const PLAN_TIMEOUT: Duration = Duration::from_secs(30);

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
pub fn run_process(args: &ProcessArgs, index: usize) -> anyhow::Result<()> {
    let (config, scope) = args.load().map_err(anyhow::Error::msg)?;
    let summary = run(&config, &scope, &args.run_dir, index)?;
    tracing::info!(?summary, "actor finished");
    Ok(())
}

struct Batch {
    envs: Vec<Box<dyn Env>>,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    actions: Vec<f32>,
    returns: Vec<f64>,
    lengths: Vec<u32>,
    /// Environments reset since the last plan (their planner warm starts are dropped).
    just_reset: Vec<bool>,
    /// Env steps per agent step (`env.action_repeat`): what one step of the batch adds to the
    /// step count of each environment.
    repeat: u64,
}

impl Batch {
    /// `just_reset` as a plan request's bit mask.
    fn reset_mask(&self) -> u32 {
        self.just_reset
            .iter()
            .enumerate()
            .fold(0, |m, (e, &r)| if r { m | (1 << e) } else { m })
    }
}

/// Runs actor `index` of a run (directory `run_dir`) until its share of `run.total_env_steps`
/// is done or it is told to stop (SIGTERM/SIGINT).
pub fn run(
    config: &RunConfig,
    scope: &RunScope,
    run_dir: &Path,
    index: usize,
) -> anyhow::Result<ActorSummary> {
    anyhow::ensure!(
        index < config.actor.count.min(MAX_ACTORS),
        "actor index {index} is not below actor.count = {}",
        config.actor.count
    );
    let node = services::node(scope, &format!("actor-{index}"))?;
    let sizing = Sizing {
        actors: config.actor.count,
    };
    let n_envs = config.actor.envs;
    let mut batch = Batch {
        envs: (0..n_envs)
            .map(|_| cash_sim::make(config.env.id, config.env.action_repeat))
            .collect::<Result<_, _>>()
            .map_err(anyhow::Error::msg)?,
        obs: Vec::new(),
        next_obs: Vec::new(),
        actions: Vec::new(),
        returns: vec![0.0; n_envs],
        lengths: vec![0; n_envs],
        just_reset: vec![true; n_envs],
        repeat: u64::from(config.env.action_repeat),
    };
    let spec = batch.envs[0].spec().clone();
    let layout = TransitionLayout {
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
    };
    let mut transitions = TransitionsOut::open(
        &node,
        sizing,
        layout,
        index as u32,
        config.actor.publish_batch + n_envs,
    )?;
    let params = ParamsIn::open(&node, sizing)?;
    let metrics = MetricsOut::open(&node, sizing)?;
    let waitset = WaitSetBuilder::new()
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("creating the actor's wait set: {e:?}"))?;
    let _params_guard = waitset
        .attach_notification(params.ready.port())
        .map_err(|e| anyhow::anyhow!("attaching the params listener: {e:?}"))?;
    let mut policy = ActorPolicy::new(config, &spec)?;
    let planner = if config.plans() {
        Some(PlanClient::open(
            &node,
            sizing,
            index as u32,
            (spec.obs_dim, spec.act_dim, config.actor.plan_request_envs()),
        )?)
    } else {
        None
    };
    let mut cash = match config.actor.mode {
        ActorMode::Cash => {
            let log = run_dir.join(cash::decision_log::file_name(index));
            let client = CacheClient::open(
                &node,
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
    let mut unit = vec![0.0f32; n_envs * spec.act_dim];

    let base_seed = config.run.seed.wrapping_add(1000 * index as u64);
    let my_total = share(config.run.total_env_steps, config.actor.count, index);
    let my_seed_steps = share(config.actor.seed_steps, config.actor.count, index);

    // A restarted actor resumes its count from what the learner received from it.
    services::sleep_until_woken(&waitset, RESUME_WAIT)?;
    params.ready.clear();
    policy.take_latest(&params)?;
    if policy.header.is_some_and(|h| h.actor_env_steps[index] > 0) {
        await_fresh_count(&waitset, &params, &mut policy)?;
    }
    let mut summary = ActorSummary {
        env_steps: policy
            .header
            .map_or(0, |h| h.actor_env_steps[index])
            .min(my_total),
        ..Default::default()
    };
    if summary.env_steps > 0 {
        tracing::info!(env_steps = summary.env_steps, "resuming after a restart");
    }
    // A resumed actor's generator is seeded by where it resumes too, so that it does not draw
    // again what its predecessor drew from the start (a fresh actor: the seed alone, as before).
    let mut rng =
        StdRng::seed_from_u64(base_seed ^ summary.env_steps.wrapping_mul(0x9e37_79b9_7f4a_7c15));

    batch.obs.resize(n_envs * spec.obs_dim, 0.0);
    batch.next_obs.resize(n_envs * spec.obs_dim, 0.0);
    batch.actions.resize(n_envs * spec.act_dim, 0.0);
    for (e, env) in batch.envs.iter_mut().enumerate() {
        env.reset(
            rng.random(),
            &mut batch.obs[e * spec.obs_dim..(e + 1) * spec.obs_dim],
        );
    }
    let mut records: Vec<f32> =
        Vec::with_capacity((config.actor.publish_batch + n_envs) * layout.stride());
    // Agent steps recorded as bad as of the last sample sent: the next sample's span covers the
    // ones since, which carry no record.
    let mut bad_sent = summary.bad_steps;
    let mut flush = |transitions: &mut TransitionsOut,
                     records: &mut Vec<f32>,
                     summary: &ActorSummary|
     -> anyhow::Result<()> {
        let skipped = (summary.bad_steps - bad_sent) as u32;
        transitions.send(records, skipped, summary.env_steps)?;
        bad_sent = summary.bad_steps;
        records.clear();
        Ok(())
    };
    let evaluates = index == 0 && config.actor.eval_every > 0;
    let mut next_eval =
        (summary.env_steps / config.actor.eval_every.max(1) + 1) * config.actor.eval_every;
    let mut eval_rng = StdRng::seed_from_u64(base_seed ^ 0x5eed_e7a1);

    loop {
        if node.wait(Duration::ZERO).is_err() {
            tracing::info!("termination requested");
            break;
        }
        take_and_confirm(&mut policy, &params, &mut transitions, index)?;
        transitions.resend_stale()?;
        if summary.env_steps >= my_total {
            break;
        }
        let limit = match policy.header {
            Some(h) => share(h.env_steps_budget, config.actor.count, index).max(my_seed_steps),
            None => my_seed_steps,
        };
        if summary.env_steps >= limit {
            tracing::debug!(
                steps = summary.env_steps,
                limit,
                version = policy.header.map(|h| h.version),
                "waiting for budget"
            );
            // Even an empty sample carries this actor's step count: a restarted learner learns
            // where the actor is and grants budget from there.
            flush(&mut transitions, &mut records, &summary)?;
            if !services::sleep_until_woken(&waitset, BUDGET_WAIT)? {
                break;
            }
            params.ready.clear();
            continue;
        }

        if summary.env_steps < my_seed_steps || policy.header.is_none() {
            for (i, a) in batch.actions.iter_mut().enumerate() {
                let d = i % spec.act_dim;
                *a = rng.random_range(spec.action_low[d]..=spec.action_high[d]);
            }
        } else if let Some((cash, client)) = &mut cash {
            let timeout = Duration::from_millis(config.cash.query_timeout_ms);
            let mut query = |state: &[f32], candidates: &[f32], estimates: &[f64]| {
                Ok(client.query(state, candidates, estimates, timeout)?)
            };
            let ctx = (&policy, planner.as_ref(), summary.env_steps);
            cash_actions(
                cash, &mut batch, &spec, ctx, &mut query, &mut rng, &mut unit,
            )?;
        } else {
            online_actions(
                &mut batch,
                &policy,
                planner.as_ref(),
                summary.env_steps,
                &mut rng,
                &mut unit,
            )?;
        }
        step_batch(
            &mut batch,
            &spec,
            layout,
            index,
            &mut records,
            &mut summary,
            &mut |sample| metrics.send(sample),
            &mut rng,
        );
        if let Some((cash, _)) = &mut cash {
            for e in 0..n_envs {
                cash.stepped(e);
                if batch.lengths[e] == 0 {
                    cash.episode_started(e);
                }
            }
        }
        if records.len() >= config.actor.publish_batch * layout.stride() {
            flush(&mut transitions, &mut records, &summary)?;
        }
        if evaluates && summary.env_steps >= next_eval && policy.header.is_some() {
            next_eval += config.actor.eval_every;
            let (mean, length) = evaluate(
                config,
                &policy,
                planner.as_ref(),
                summary.env_steps,
                &mut eval_rng,
            )
            .context("evaluation")?;
            metrics.send(MetricsSample {
                layout_version: LAYOUT_VERSION,
                kind: MetricKind::Eval as u32,
                source: index as u32,
                episode_length: length,
                env_steps: summary.env_steps,
                updates: policy.header.map_or(0, |h| h.updates),
                episode_return: mean as f32,
                ..Default::default()
            });
            tracing::info!(
                env_steps = summary.env_steps,
                eval_return = mean,
                cash = ?cash.as_ref().map(|(c, _)| &c.totals),
                "evaluation"
            );
        }
    }
    summary.cash = cash.map(|(c, _)| c.totals);
    flush(&mut transitions, &mut records, &summary)?;
    wait_until_received(
        (&waitset, &params, &mut transitions),
        &mut policy,
        index,
        summary.env_steps,
    );
    Ok(summary)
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
    policy: &ActorPolicy,
    planner: Option<&PlanClient>,
    env_steps: u64,
    rng: &mut StdRng,
    unit: &mut [f32],
) -> anyhow::Result<()> {
    let n_envs = batch.envs.len();
    if let Some(client) = planner {
        let mask = batch.reset_mask();
        match client.plan(&batch.obs, mask, true, env_steps, unit, PLAN_TIMEOUT) {
            Ok(_) => {
                policy.to_bounds(unit, &mut batch.actions);
                batch.just_reset.fill(false);
                return Ok(());
            }
            Err(e) => tracing::warn!(error = %e, "no plan; acting with the policy network"),
        }
    }
    policy.act(&batch.obs, n_envs, false, rng, &mut batch.actions)
}

/// Mode `cash`: each environment whose steps are up decides which policy it follows, then the
/// online policy acts for those that follow it and each cached policy for its own. `ctx` is the
/// online policy, the planner and the actor's env steps.
fn cash_actions(
    cash: &mut Cash,
    batch: &mut Batch,
    spec: &cash_sim::EnvSpec,
    (policy, planner, env_steps): (&ActorPolicy, Option<&PlanClient>, u64),
    query: &mut cash_mode::Query<'_>,
    rng: &mut StdRng,
    unit: &mut [f32],
) -> anyhow::Result<()> {
    let (o, a) = (spec.obs_dim, spec.act_dim);
    let n_envs = batch.envs.len();
    for e in 0..n_envs {
        let before = cash.following(e);
        let obs = &batch.obs[e * o..(e + 1) * o];
        cash.decide_if_due(
            e,
            batch.envs[e].as_ref(),
            obs,
            env_steps,
            policy,
            rng,
            query,
        )?;
        if before != cash.following(e) {
            // The planner's warm start of this environment is from before the cached policy
            // acted.
            batch.just_reset[e] = true;
        }
    }
    // Cached actions first: a policy that left the store hands its environment to the online one.
    let mut cached = vec![None; n_envs];
    for (e, slot) in cached.iter_mut().enumerate() {
        let before = cash.following(e);
        *slot = cash.cached_action(e, &batch.obs[e * o..(e + 1) * o])?;
        batch.just_reset[e] |= before != cash.following(e);
    }
    if cached.iter().any(Option::is_none) {
        online_actions(batch, policy, planner, env_steps, rng, unit)?;
    }
    for (e, u) in cached.iter().enumerate() {
        if let Some(u) = u {
            policy.to_bounds(u, &mut batch.actions[e * a..(e + 1) * a]);
        }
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

/// Steps every environment once with `batch.actions`, records the transitions and finished
/// episodes, counts the env steps, and resets environments whose episode ended or whose
/// simulation diverged (that step is not recorded).
#[allow(clippy::too_many_arguments)]
fn step_batch(
    batch: &mut Batch,
    spec: &cash_sim::EnvSpec,
    layout: TransitionLayout,
    index: usize,
    records: &mut Vec<f32>,
    summary: &mut ActorSummary,
    on_episode: &mut dyn FnMut(MetricsSample),
    rng: &mut StdRng,
) {
    let (o, a) = (spec.obs_dim, spec.act_dim);
    for e in 0..batch.envs.len() {
        let action = &batch.actions[e * a..(e + 1) * a];
        let next = &mut batch.next_obs[e * o..(e + 1) * o];
        let obs = &mut batch.obs[e * o..(e + 1) * o];
        let outcome = match batch.envs[e].step(action, next) {
            Ok(out) => out,
            Err(err @ cash_sim::EnvError::Diverged { .. }) => {
                // The physics blew up (MuJoCo reset its data): the transition is meaningless,
                // so it is not recorded and the episode starts over.
                summary.bad_steps += 1;
                tracing::warn!(error = %err, env = e, "episode ended and not recorded");
                batch.envs[e].reset(rng.random(), obs);
                batch.returns[e] = 0.0;
                batch.lengths[e] = 0;
                batch.just_reset[e] = true;
                continue;
            }
            Err(err) => {
                summary.bad_steps += 1;
                tracing::error!(error = %err, env = e, "step refused");
                continue;
            }
        };
        layout.push(
            records,
            obs,
            action,
            outcome.reward as f32,
            next,
            outcome.terminated,
            outcome.truncated,
            e,
        );
        batch.returns[e] += outcome.reward;
        batch.lengths[e] += 1;
        obs.copy_from_slice(next);
        if outcome.terminated || outcome.truncated {
            summary.episodes += 1;
            on_episode(MetricsSample {
                layout_version: LAYOUT_VERSION,
                kind: MetricKind::Episode as u32,
                source: index as u32,
                episode_length: batch.lengths[e],
                env_steps: summary.env_steps + (e as u64 + 1) * batch.repeat,
                updates: 0,
                episode_return: batch.returns[e] as f32,
                ..Default::default()
            });
            batch.envs[e].reset(rng.random(), obs);
            batch.returns[e] = 0.0;
            batch.lengths[e] = 0;
            batch.just_reset[e] = true;
        }
    }
    // Every environment of the batch took one agent step, diverged ones included: their physics
    // ran too.
    summary.env_steps += batch.envs.len() as u64 * batch.repeat;
}

/// Mean return and mean length of `actor.eval_episodes` episodes with the deterministic policy, on
/// environments of its own (their steps are not counted as training steps). The episodes run side
/// by side, so that in planner mode each step is one plan request for all of them (evaluation
/// costs as many plans as the episodes have steps, and batching them keeps it one call per step);
/// `env_steps` (the actor's training steps so far) sets the planner's schedules.
fn evaluate(
    config: &RunConfig,
    policy: &ActorPolicy,
    planner: Option<&PlanClient>,
    env_steps: u64,
    rng: &mut StdRng,
) -> anyhow::Result<(f64, u32)> {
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
    let mut actions = vec![0.0; n * a];
    let mut unit = vec![0.0f32; n * a];
    let (mut returns, mut lengths) = (vec![0.0f64; n], vec![0u64; n]);
    let mut running = vec![true; n];
    // Every environment has just been reset (n ≤ 32, checked by the config).
    let mut mask = u32::MAX >> (32 - n);
    while running.iter().any(|&r| r) {
        // In planner mode the evaluation acts on the plan without exploration noise; a finished
        // episode's environment stays in the request (frozen) so that every environment keeps its
        // warm start, and its plan is ignored.
        let planned = planner
            .map(|client| client.plan(&obs, mask, false, env_steps, &mut unit, PLAN_TIMEOUT));
        match planned {
            Some(Ok(_)) => policy.to_bounds(&unit, &mut actions),
            Some(Err(e)) => {
                tracing::warn!(error = %e, "no plan for the evaluation; acting with the policy");
                policy.act(&obs, n, true, rng, &mut actions)?;
            }
            None => policy.act(&obs, n, true, rng, &mut actions)?,
        }
        mask = 0;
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
        }
    }
    let mean = returns.iter().sum::<f64>() / n as f64;
    Ok((mean, (lengths.iter().sum::<u64>() / n as u64) as u32))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cash_proto::config::EnvId;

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
            actions: vec![0.1; 2 * a],
            returns: vec![0.0; 2],
            lengths: vec![0; 2],
            just_reset: vec![true; 2],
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
        let (mut records, mut summary) = (Vec::new(), ActorSummary::default());
        let mut episodes = Vec::new();
        let mut rng = StdRng::seed_from_u64(0);
        let mut step = |batch: &mut Batch, records: &mut Vec<f32>, summary: &mut ActorSummary| {
            step_batch(
                batch,
                &spec,
                layout,
                0,
                records,
                summary,
                &mut |m| episodes.push(m),
                &mut rng,
            )
        };
        step(&mut batch, &mut records, &mut summary);
        assert_eq!(summary.bad_steps, 1);
        assert_eq!(records.len(), layout.stride(), "only env 0's transition");
        assert!(batch.obs.iter().all(|x| x.is_finite()));
        step(&mut batch, &mut records, &mut summary);
        assert_eq!((summary.bad_steps, records.len()), (1, 3 * layout.stride()));
        assert_eq!(batch.lengths, vec![2, 1]);
        assert_eq!(
            summary.env_steps, 8,
            "2 envs × 2 agent steps × action repeat 2"
        );
        assert!(episodes.is_empty());
    }
}
