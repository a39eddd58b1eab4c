//! The planner process: answers every actor's plan requests with MPPI over the latest world
//! model (learner algorithm `tdmpc`) or ARC over the latest dynamics ensemble (`loop`). Each
//! wake-up it takes all requests that are waiting, validates them, plans all their environments
//! in one batched call, and answers each; parameters are swapped in between two batches as they
//! arrive, so planning never waits on the learner.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use cash_model::flat;
use cash_proto::messages::{PlanPurpose, PlanRefusal};
use cash_proto::process::ProcessArgs;
use cash_proto::services::{self, Ipc, ParamsIn, PlanRequest, PlanServer, Sizing};
use cash_proto::{check_finite, RunConfig, RunScope};
use iceoryx2::prelude::*;

use crate::method::Method;
use crate::sampling::WarmStart;

/// How long the planner sleeps at most before it looks at stop signals again.
const IDLE_WAKE: Duration = Duration::from_secs(1);

/// What a planner did, for its log and for tests.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PlannerSummary {
    /// Requests answered with actions.
    pub answered: u64,
    /// Requests refused (bad header, non-finite observations, no parameters yet).
    pub refused: u64,
    /// Batched planning calls.
    pub batches: u64,
    /// Environments planned over all batches.
    pub envs_planned: u64,
    /// Of those, the ones planned for CASH rollouts ([`PlanPurpose::Rollout`]).
    pub rollout_envs_planned: u64,
    /// Parameter sets loaded.
    pub params_loaded: u64,
}

impl PlannerSummary {
    /// Mean number of requests per batched planning call.
    pub fn mean_batch_requests(&self) -> f64 {
        self.answered as f64 / self.batches.max(1) as f64
    }
}

/// Loads the config and runs the planner until it is told to stop.
pub fn run_process(args: &ProcessArgs) -> anyhow::Result<()> {
    let (config, scope) = args.load().map_err(anyhow::Error::msg)?;
    let summary = run(&config, &scope)?;
    tracing::info!(
        ?summary,
        mean_batch = summary.mean_batch_requests(),
        "planner stopped"
    );
    Ok(())
}

/// The planner's loop (see the module comment).
pub fn run(config: &RunConfig, scope: &RunScope) -> anyhow::Result<PlannerSummary> {
    let spec = cash_sim::make(config.env.id, config.env.action_repeat)
        .map_err(anyhow::Error::msg)?
        .spec()
        .clone();
    let method = Method::new(config, &spec)?;
    let layout = method.layout();
    let node = services::node(scope, "planner")?;
    let sizing = Sizing {
        actors: config.actor.count,
    };
    let max_envs = config.actor.plan_request_envs();
    let server = PlanServer::open(&node, sizing, spec.act_dim, max_envs)?;
    let params = ParamsIn::open(&node, sizing)?;
    let waitset = WaitSetBuilder::new()
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("creating the planner's wait set: {e:?}"))?;
    let _plan_guard = waitset
        .attach_notification(server.ready().port())
        .map_err(|e| anyhow::anyhow!("attaching the plan listener: {e:?}"))?;
    let _params_guard = waitset
        .attach_notification(params.ready.port())
        .map_err(|e| anyhow::anyhow!("attaching the params listener: {e:?}"))?;

    let mut planner = Batcher {
        method,
        config,
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        params_version: 0,
        eval_threads: config.planner.evaluation_threads(),
        warm: HashMap::new(),
        summary: PlannerSummary::default(),
    };
    let mut last_report = Instant::now();
    tracing::info!(
        obs_dim = spec.obs_dim,
        act_dim = spec.act_dim,
        params = layout.len(),
        "planner ready"
    );
    while services::sleep_until_woken(&waitset, IDLE_WAKE)? {
        server.ready().clear();
        params.ready.clear();
        // Newest parameters first, so that this batch plans with them.
        let loaded = params.latest(|header, values| {
            flat::import_published(&layout, planner.method.layout_vars(), header, values)?;
            planner.method.loaded()?;
            Ok::<_, cash_model::ModelError>(header.version)
        })?;
        match loaded {
            Some(Ok(version)) => {
                planner.params_version = version;
                planner.summary.params_loaded += 1;
            }
            Some(Err(e)) => {
                tracing::error!(error = %e, "parameters refused; planning with the previous ones")
            }
            None => {}
        }
        let requests = server.receive_all()?;
        if requests.is_empty() {
            continue;
        }
        planner.answer_batch(&server, requests)?;
        if last_report.elapsed() > Duration::from_secs(10) {
            last_report = Instant::now();
            let summary = &planner.summary;
            tracing::info!(
                ?summary,
                mean_batch = summary.mean_batch_requests(),
                "planning"
            );
        }
    }
    Ok(planner.summary)
}

/// The planner's state between batches.
struct Batcher<'c> {
    method: Method,
    config: &'c RunConfig,
    obs_dim: usize,
    act_dim: usize,
    /// Version of the loaded parameters (0: none yet).
    params_version: u64,
    /// Threads for a group of evaluation requests (`planner.eval_threads` resolved at start).
    eval_threads: usize,
    /// Warm start of every (actor, environment, purpose) seen: an actor's evaluation episodes
    /// and CASH rollouts plan apart from its training environments.
    warm: HashMap<(u32, u32, PlanPurpose), WarmStart>,
    summary: PlannerSummary,
}

impl Batcher<'_> {
    /// Validates `requests`, refuses the bad ones, plans the rest and answers them.
    fn answer_batch(
        &mut self,
        server: &PlanServer,
        requests: Vec<PlanRequest>,
    ) -> anyhow::Result<()> {
        let mut valid = Vec::new();
        for request in requests {
            let header = *request.user_header();
            let refusal = if let Err(e) = header.validate(self.obs_dim, request.payload().len()) {
                tracing::error!(error = %e, actor = header.actor, "plan request refused");
                Some(PlanRefusal::BadHeader)
            } else if let Err(e) = check_finite("plan request", request.payload()) {
                tracing::error!(error = %e, actor = header.actor, "plan request refused");
                Some(PlanRefusal::NonFinite)
            } else if self.params_version == 0 {
                Some(PlanRefusal::NoParameters)
            } else {
                None
            };
            match refusal {
                Some(r) => {
                    self.summary.refused += 1;
                    server.answer(request, Err(r), self.params_version)?;
                }
                None => valid.push(request),
            }
        }
        // Training requests explore, the others do not: one batched call for each purpose.
        // `validate` has refused unknown purposes.
        for purpose in PlanPurpose::ALL {
            let group: Vec<_>;
            (group, valid) = valid
                .into_iter()
                .partition(|r| r.user_header().purpose == purpose as u32);
            if !group.is_empty() {
                self.plan_group(server, group, purpose)?;
            }
        }
        server.notify_answered();
        Ok(())
    }

    /// Plans every environment of `group` in one call and answers each request.
    fn plan_group(
        &mut self,
        server: &PlanServer,
        group: Vec<PlanRequest>,
        purpose: PlanPurpose,
    ) -> anyhow::Result<()> {
        let explore = purpose.explores();
        // One row per environment of every request; their warm starts in the same order.
        let horizon = self.method.horizon(self.config);
        let act_dim = self.act_dim;
        let mut obs = Vec::new();
        let mut keys = Vec::new();
        // The group's warm starts are taken out of the map for the call and put back after it.
        let mut batch = Vec::new();
        for request in &group {
            let h = request.user_header();
            obs.extend_from_slice(request.payload());
            for e in 0..h.envs {
                let key = (h.actor, e, purpose);
                let seed = self.config.run.seed ^ (u64::from(h.actor) << 32) ^ u64::from(e);
                let mut w = self
                    .warm
                    .remove(&key)
                    .unwrap_or_else(|| WarmStart::new(horizon, act_dim, seed));
                if h.reset_mask & (1 << e) != 0 {
                    w.reset();
                }
                keys.push(key);
                batch.push(w);
            }
        }
        // The schedules run on the run's env steps: the requests carry their actor's, and the
        // actors share the run's steps evenly.
        let actor_steps = group.iter().map(|r| r.user_header().env_steps).max();
        let run_steps = actor_steps.unwrap_or(0) * self.config.actor.count as u64;
        let rows = keys.len();
        // Evaluation requests may use every core: see `planner.eval_threads`. A CASH rollout's
        // plans come one at a time beside training, which has the cores.
        let threads = match purpose {
            PlanPurpose::Evaluate => self.eval_threads,
            PlanPurpose::Train | PlanPurpose::Rollout => 1,
        };
        let actions =
            self.method
                .plan(self.config, &obs, &mut batch, (run_steps, explore), threads)?;
        self.warm.extend(keys.iter().copied().zip(batch));
        self.summary.batches += 1;
        self.summary.envs_planned += rows as u64;
        if purpose == PlanPurpose::Rollout {
            self.summary.rollout_envs_planned += rows as u64;
        }
        let mut row = 0;
        for request in group {
            let envs = request.user_header().envs as usize;
            let answer = &actions[row * act_dim..(row + envs) * act_dim];
            server.answer(request, Ok(answer), self.params_version)?;
            row += envs;
            self.summary.answered += 1;
        }
        Ok(())
    }
}
