//! CASH's candidate actions and their rollout estimates Q̂ (steps 1 and 2 of a decision, see
//! [`crate::cash_mode`]). The actor's CASH mode decides with them, and `cash-ranking` measures
//! them against the true returns with settings the run's config does not fix ([`Settings`]), so
//! that what it measures is the estimator the actor uses.

use std::cell::Cell;

use cash::policy::CachedPolicy;
use cash_proto::config::EnvId;
use cash_proto::messages::PlanPurpose;
use cash_proto::services::PlanClient;
use cash_proto::RunConfig;
use cash_sim::{Env, EnvSpec};
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

use crate::policy::ActorPolicy;

/// The policy that acts after a rollout's candidate, by its mean, and whose value bootstraps it:
/// the online policy (CASH's rollouts) or a stored one (`cash-ranking --own-truth`).
pub(crate) trait Continuation {
    /// π's mean at each of the `k` observations (`obs` row-major), `[k, act_dim]` in [-1, 1].
    fn mean_actions(&self, obs: &[f32], k: usize) -> anyhow::Result<Vec<f32>>;
    /// V(s) = Q(s, π(s)) at each of the `k` observations.
    fn values(&self, obs: &[f32], k: usize) -> anyhow::Result<Vec<f64>>;
}

impl Continuation for ActorPolicy {
    fn mean_actions(&self, obs: &[f32], k: usize) -> anyhow::Result<Vec<f32>> {
        // The mean draws no noise: this generator is never read.
        let mut unused = <StdRng as rand::SeedableRng>::seed_from_u64(0);
        self.act_unit(obs, k, true, &mut unused)
    }

    fn values(&self, obs: &[f32], k: usize) -> anyhow::Result<Vec<f64>> {
        ActorPolicy::values(self, obs, k)
    }
}

impl Continuation for CachedPolicy {
    fn mean_actions(&self, obs: &[f32], k: usize) -> anyhow::Result<Vec<f32>> {
        Ok(self.act_rows(obs, k)?)
    }

    fn values(&self, obs: &[f32], k: usize) -> anyhow::Result<Vec<f64>> {
        Ok(CachedPolicy::values(self, obs, k)?)
    }
}

/// The online policy as it acts through the planner, followed on a scratch copy (`cash.
/// follow_online = "planner"`): each step is a plan of [`PlanPurpose::Rollout`], whose warm start
/// the planner keeps apart from the real environments' and drops at the rollout's first step.
/// Its values are π's. A plan that fails is replaced by π's mean for that step, as acting does.
pub(crate) struct PlannedLead<'a> {
    client: &'a PlanClient,
    policy: &'a ActorPolicy,
    /// The actor's env steps (the planner's horizon and std schedules).
    env_steps: u64,
    /// Whether the next plan is the rollout's first.
    first: Cell<bool>,
}

impl<'a> PlannedLead<'a> {
    pub(crate) fn new(client: &'a PlanClient, policy: &'a ActorPolicy, env_steps: u64) -> Self {
        Self {
            client,
            policy,
            env_steps,
            first: Cell::new(true),
        }
    }
}

impl Continuation for PlannedLead<'_> {
    fn mean_actions(&self, obs: &[f32], k: usize) -> anyhow::Result<Vec<f32>> {
        let reset = if self.first.replace(false) {
            crate::every_env(k)
        } else {
            0
        };
        let mut unit = vec![0.0f32; k * self.policy.act_dim()];
        let (purpose, timeout) = (PlanPurpose::Rollout, crate::PLAN_TIMEOUT);
        match (self.client).plan(obs, reset, purpose, self.env_steps, &mut unit, timeout) {
            Ok(_) => Ok(unit),
            Err(e) => {
                tracing::warn!(error = %e, "no plan for a rollout; following π's mean");
                self.policy.mean_actions(obs, k)
            }
        }
    }

    fn values(&self, obs: &[f32], k: usize) -> anyhow::Result<Vec<f64>> {
        ActorPolicy::values(self.policy, obs, k)
    }
}

/// Where a decision's candidates come from, after π's mean (always the first).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CandidateSource {
    /// Each comparable cached policy's action (as many as fit), the rest sampled around π's mean:
    /// the actor's CASH mode.
    Both,
    /// Samples around π's mean only.
    Samples,
    /// Each comparable cached policy's action only (K = 1 + the cached policies, at most K).
    Cached,
}

impl CandidateSource {
    /// The name on the command line and in tables.
    pub fn name(self) -> &'static str {
        match self {
            Self::Both => "both",
            Self::Samples => "samples",
            Self::Cached => "cached",
        }
    }
}

/// The settings of one decision's candidates and estimates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// K, the most candidates.
    pub candidates: usize,
    /// σ of the samples around π's mean, in the networks' action units.
    pub sample_std: f64,
    /// Where the candidates come from.
    pub source: CandidateSource,
    /// n, the rollout length in agent steps.
    pub rollout_steps: usize,
    /// Whether a rollout that neither ended nor diverged adds γⁿ·V₀(sₙ).
    pub bootstrap: bool,
}

/// Rolls candidates out on scratch copies of the real environment.
pub(crate) struct Estimator {
    env: EnvId,
    spec: EnvSpec,
    discount: f64,
    repeat: u32,
    /// Scratch simulators the candidates are rolled out on, one per candidate (more are made
    /// when a decision has more candidates).
    scratch: Vec<Box<dyn Env>>,
}

impl Estimator {
    /// An estimator for the run's task (`env`, whose shapes are `spec`), discounting by
    /// `tdmpc.discount`, with `k` scratch simulators to begin with.
    pub(crate) fn new(config: &RunConfig, spec: &EnvSpec, k: usize) -> anyhow::Result<Self> {
        let mut estimator = Self {
            env: config.env.id,
            spec: spec.clone(),
            discount: config.tdmpc.discount,
            repeat: config.env.action_repeat,
            scratch: Vec::new(),
        };
        estimator.ensure_scratch(k)?;
        Ok(estimator)
    }

    fn ensure_scratch(&mut self, k: usize) -> anyhow::Result<()> {
        while self.scratch.len() < k {
            let sim = cash_sim::make(self.env, self.repeat).map_err(anyhow::Error::msg)?;
            self.scratch.push(sim);
        }
        Ok(())
    }

    /// The candidates at `obs`, `[K', act_dim]` in the networks' units: π's mean, then what
    /// `settings.source` names from `cached` (the comparable cached policies) and samples around
    /// π's mean clipped to [-1, 1], up to K (K' = K except for [`CandidateSource::Cached`]).
    pub(crate) fn candidates(
        &self,
        settings: &Settings,
        obs: &[f32],
        policy: &ActorPolicy,
        cached: &[&CachedPolicy],
        rng: &mut StdRng,
    ) -> anyhow::Result<Vec<f32>> {
        let (k, a) = (settings.candidates, self.spec.act_dim);
        let online = policy.act_unit(obs, 1, true, rng)?;
        let mut out = Vec::with_capacity(k * a);
        out.extend_from_slice(&online);
        if settings.source != CandidateSource::Samples {
            for p in cached.iter().take(k - 1) {
                let start = out.len();
                out.resize(start + a, 0.0);
                p.act(obs, &mut out[start..])?;
            }
        }
        if settings.source == CandidateSource::Cached {
            anyhow::ensure!(
                out.len() >= 2 * a,
                "candidates from the cached policies alone need at least one comparable cached \
                 policy"
            );
            return Ok(out);
        }
        let noise = Normal::new(0.0, settings.sample_std)?;
        while out.len() < k * a {
            for &m in &online {
                out.push((m + noise.sample(rng) as f32).clamp(-1.0, 1.0));
            }
        }
        Ok(out)
    }

    /// Q̂ of each candidate from `snapshot` (the real environment's state) and the env steps
    /// simulated: the candidate, then π's mean, for `rollout_steps` agent steps, plus γⁿ·V₀(sₙ)
    /// when `bootstrap`. A rollout stops at termination (no bootstrap: the episode's value ends
    /// there), at truncation (bootstrapped, when `bootstrap`), or when its simulation diverges
    /// (the rewards so far, without a bootstrap).
    pub(crate) fn estimate(
        &mut self,
        rollout_steps: usize,
        bootstrap: bool,
        snapshot: &[f64],
        candidates: &[f32],
        policy: &dyn Continuation,
    ) -> anyhow::Result<(Vec<f64>, u64)> {
        let lead = Lead::Actions(candidates);
        self.rollouts(rollout_steps, bootstrap, snapshot, &lead, policy)
    }

    /// The return of following each of `leaders` for its first `follow_steps` agent steps from
    /// `snapshot`, then `policy`'s mean, as [`Self::estimate`] rolls out and bootstraps: what
    /// choosing that policy for m = `follow_steps` steps is worth (`cash.selection = "return"`).
    pub(crate) fn follow(
        &mut self,
        rollout_steps: usize,
        bootstrap: bool,
        snapshot: &[f64],
        leaders: &[&dyn Continuation],
        follow_steps: usize,
        policy: &dyn Continuation,
    ) -> anyhow::Result<(Vec<f64>, u64)> {
        let lead = Lead::Policies(leaders, follow_steps);
        self.rollouts(rollout_steps, bootstrap, snapshot, &lead, policy)
    }

    /// One rollout per row of `lead`, then `policy`'s mean (see [`Self::estimate`]).
    fn rollouts(
        &mut self,
        rollout_steps: usize,
        bootstrap: bool,
        snapshot: &[f64],
        lead: &Lead<'_>,
        policy: &dyn Continuation,
    ) -> anyhow::Result<(Vec<f64>, u64)> {
        let (o, a) = (self.spec.obs_dim, self.spec.act_dim);
        let k = lead.rows(a);
        self.ensure_scratch(k)?;
        let mut obs = vec![0.0f32; k * o];
        for (i, env) in self.scratch[..k].iter_mut().enumerate() {
            env.restore(snapshot, &mut obs[i * o..(i + 1) * o])?;
        }
        let mut returns = vec![0.0f64; k];
        // γ^t of each rollout's next reward, and whether it still runs / bootstraps at its end.
        let mut weight = vec![1.0f64; k];
        let mut running = vec![true; k];
        let mut bootstraps = vec![bootstrap; k];
        let mut simulated = 0u64;
        let mut action = vec![0.0f32; a];
        let mut next = vec![0.0f32; o];
        for t in 0..rollout_steps {
            if !running.contains(&true) {
                break;
            }
            let unit = lead.actions(t, &obs, k).unwrap_or_else(|| {
                // Every rollout's π action in one batch; the stopped ones' are ignored.
                policy.mean_actions(&obs, k)
            })?;
            for i in 0..k {
                if !running[i] {
                    continue;
                }
                self.spec.to_bounds(&unit[i * a..(i + 1) * a], &mut action);
                simulated += u64::from(self.repeat);
                match self.scratch[i].step(&action, &mut next) {
                    Ok(out) => {
                        returns[i] += weight[i] * out.reward;
                        weight[i] *= self.discount;
                        obs[i * o..(i + 1) * o].copy_from_slice(&next);
                        if out.terminated || out.truncated {
                            running[i] = false;
                            bootstraps[i] &= !out.terminated;
                        }
                    }
                    Err(err) => {
                        tracing::warn!(error = %err, candidate = i, "rollout cut short");
                        running[i] = false;
                        bootstraps[i] = false;
                    }
                }
            }
        }
        if bootstraps.contains(&true) {
            let values = policy.values(&obs, k)?;
            for i in (0..k).filter(|&i| bootstraps[i]) {
                returns[i] += weight[i] * values[i];
            }
        }
        Ok((returns, simulated))
    }
}

/// What acts first in each rollout, before the continuation's mean takes over.
enum Lead<'a> {
    /// One action per rollout, `[K, act_dim]`, for its first step.
    Actions(&'a [f32]),
    /// One policy per rollout, by its mean, for its first `usize` steps.
    Policies(&'a [&'a dyn Continuation], usize),
}

impl Lead<'_> {
    fn rows(&self, act_dim: usize) -> usize {
        match self {
            Lead::Actions(candidates) => candidates.len() / act_dim,
            Lead::Policies(leaders, _) => leaders.len(),
        }
    }

    /// The leading actions at step `t` (`obs`: the `k` rollouts' observations), or `None` once
    /// the continuation acts.
    fn actions(&self, t: usize, obs: &[f32], k: usize) -> Option<anyhow::Result<Vec<f32>>> {
        match *self {
            Lead::Actions(candidates) if t == 0 => Some(Ok(candidates.to_vec())),
            Lead::Policies(leaders, steps) if t < steps => {
                let o = obs.len() / k;
                let rows = leaders
                    .iter()
                    .enumerate()
                    .map(|(i, p)| p.mean_actions(&obs[i * o..(i + 1) * o], 1));
                Some(rows.collect::<anyhow::Result<Vec<_>>>().map(|r| r.concat()))
            }
            _ => None,
        }
    }
}
