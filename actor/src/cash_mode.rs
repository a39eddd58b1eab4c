//! CASH in the actor (actor mode `cash`; the algorithm and both horizons are in shared/DESIGN.md,
//! the paper in shared/papers/cash-policy-cache.txt).
//!
//! Each environment of the batch follows one policy at a time: the online one (the learner's,
//! acting through the planner or π) or a cached one from the policy store. When its m steps are
//! up (or a new episode starts) it decides again:
//! 1. candidates: the online policy's action, each comparable cached policy's action, the rest
//!    sampled around the online action;
//! 2. estimates: from a snapshot of the environment, each candidate is rolled out on a scratch
//!    copy of the simulator for n steps, first the candidate, then π's mean, and bootstrapped
//!    with the online value V₀ = Q(s_n, π(s_n)): Q̂(s, a_k);
//! 3. the cache-server ranks every policy's Q_c(s, ·) against Q̂ by Kendall tau distance and
//!    names the closest; that policy acts for the next m steps (fixed, or the sound form of
//!    Lemma 3 from the answer's ε of the chosen policy and the runner-up).
//!
//! The actor reads the store itself (read-only) because the chosen policy acts on every real
//! step: an answer per step from the cache-server would add a round trip to each one.

use std::io::Write;
use std::path::Path;

use cash::horizons::{run_rollout_horizon, trust_horizon};
use cash::policy::NetworkKind;
use cash::query::ONLINE_ID;
use cash::store::Store;
use cash_proto::config::{CashConfig, FollowOnline, Selection};
use cash_proto::services::{CacheAnswer, PlanClient};
use cash_proto::RunConfig;
use cash_sim::{Env, EnvSpec};
use rand::rngs::StdRng;

use crate::estimates::{CandidateSource, Continuation, Estimator, PlannedLead, Settings};
use crate::policy::ActorPolicy;

/// Asks the cache which policy ranks the candidates as their estimates do: `(state,
/// candidates, estimates)` → the answer (the cache-server over iceoryx2, or a cache in tests).
pub(crate) type Query<'a> = dyn FnMut(&[f32], &[f32], &[f64]) -> anyhow::Result<CacheAnswer> + 'a;

/// The online policy as a decision sees it: the learner's network, the planner it acts through
/// (none when it acts with π) and the actor's env steps (the planner's schedules).
#[derive(Clone, Copy)]
pub(crate) struct Online<'a> {
    pub(crate) policy: &'a ActorPolicy,
    pub(crate) planner: Option<&'a PlanClient>,
    pub(crate) env_steps: u64,
}

/// Which policy an environment follows and for how much longer.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Following {
    /// Store id of the policy acting (0: the online one).
    pub(crate) policy: u64,
    /// Agent steps left before the next decision (0: decide now).
    pub(crate) steps_left: usize,
    /// The observation at the last decision of this episode and the agent steps since (for
    /// L_Q·d).
    last_decision: Option<(Vec<f32>, usize)>,
}

/// One decision, as the decision log records it.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Decision {
    /// The chosen policy (0: online).
    pub(crate) chosen: u64,
    /// The candidates in the networks' units, `[K, act_dim]`.
    pub(crate) candidates: Vec<f32>,
    /// Q̂ of each candidate.
    pub(crate) estimates: Vec<f64>,
    /// The cache's answer (`None`: no answer, the online policy acts).
    pub(crate) answer: Option<CacheAnswer>,
    /// m: agent steps the chosen policy acts.
    pub(crate) trust_steps: usize,
    /// Env steps simulated for the rollouts.
    pub(crate) sim_env_steps: u64,
}

/// Totals over an actor's decisions.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CashTotals {
    /// Decisions taken.
    pub decisions: u64,
    /// Decisions the cache-server did not answer (the online policy acted).
    pub unanswered: u64,
    /// Env steps simulated by the rollouts.
    pub sim_env_steps: u64,
    /// Real env steps taken by cached policies (the rest were the online policy's).
    pub cached_env_steps: u64,
}

/// The CASH controller of one actor.
pub(crate) struct Cash {
    config: CashConfig,
    /// K, σ, n and the bootstrap of every decision (candidates from both sources).
    settings: Settings,
    repeat: u64,
    act_dim: usize,
    store: Store,
    online_kind: NetworkKind,
    estimator: Estimator,
    following: Vec<Following>,
    /// Largest change of the online value per agent step seen between decisions (L_Q·d).
    value_change: f64,
    pub(crate) totals: CashTotals,
    log: Option<DecisionLog>,
}

impl Cash {
    /// The controller of an actor with `n_envs` environments of `spec`, reading the store of
    /// `run_dir` and logging decisions to `log` (none in tests).
    pub(crate) fn new(
        config: &RunConfig,
        spec: &EnvSpec,
        n_envs: usize,
        run_dir: &Path,
        log: Option<&Path>,
    ) -> anyhow::Result<Self> {
        let c = config.cash.clone();
        let repeat = u64::from(config.env.action_repeat);
        let rollout_steps = if c.rollout_steps > 0 {
            c.rollout_steps
        } else {
            run_rollout_horizon(config).min(c.rollout_max)
        };
        let dir = cash::store::store_dir(config, run_dir);
        let (store, skipped) = Store::open(&dir)?;
        for s in &skipped {
            tracing::warn!(store = %dir.display(), "{s}");
        }
        let online_kind = cash::policy::online_kind_for(config, spec)?;
        let estimator = Estimator::new(config, spec, c.candidates)?;
        tracing::info!(
            rollout_steps,
            candidates = c.candidates,
            cached = store.entries().count(),
            "CASH controller ready"
        );
        let settings = Settings {
            candidates: c.candidates,
            sample_std: c.sample_std,
            source: CandidateSource::Both,
            rollout_steps,
            bootstrap: true,
        };
        Ok(Self {
            config: c,
            settings,
            repeat,
            act_dim: spec.act_dim,
            store,
            online_kind,
            estimator,
            following: vec![Following::default(); n_envs],
            value_change: 0.0,
            totals: CashTotals::default(),
            log: log.map(DecisionLog::open).transpose()?,
        })
    }

    /// n, the rollout length in agent steps.
    #[cfg(test)]
    pub(crate) fn rollout_steps(&self) -> usize {
        self.settings.rollout_steps
    }

    /// Which policy environment `e` follows now (0: the online one).
    pub(crate) fn following(&self, e: usize) -> u64 {
        self.following[e].policy
    }

    /// Environment `e` starts a new episode: it decides at its next step.
    pub(crate) fn episode_started(&mut self, e: usize) {
        self.following[e] = Following::default();
    }

    /// Environment `e` took one agent step with the policy it follows.
    pub(crate) fn stepped(&mut self, e: usize) {
        let f = &mut self.following[e];
        f.steps_left = f.steps_left.saturating_sub(1);
        if let Some((_, steps)) = &mut f.last_decision {
            *steps += 1;
        }
        if f.policy != ONLINE_ID {
            self.totals.cached_env_steps += self.repeat;
        }
    }

    /// Decides which policy environment `e` (`env`, observing `obs`) follows when its steps are
    /// up; `query` asks the cache. Returns the decision, if one was taken. A failed query leaves
    /// the online policy in charge.
    pub(crate) fn decide_if_due(
        &mut self,
        (e, env, obs): (usize, &dyn Env, &[f32]),
        online: Online<'_>,
        rng: &mut StdRng,
        query: &mut Query<'_>,
    ) -> anyhow::Result<Option<Decision>> {
        let (policy, env_steps) = (online.policy, online.env_steps);
        if self.following[e].steps_left > 0 {
            return Ok(None);
        }
        if let Err(err) = self.store.reopen_if_changed() {
            tracing::warn!(error = %err, "policy store not reread; keeping the one loaded");
        }
        let snapshot = env.snapshot();
        let (candidates, estimates, sim_env_steps, choice) = match self.config.selection {
            Selection::Kendall => {
                let candidates = self.candidates(obs, policy, rng)?;
                let (estimates, sim) = self.estimate(&snapshot, &candidates, policy)?;
                (candidates, estimates, sim, Choice::Ask)
            }
            Selection::Return => {
                let (leads, returns, sim, chosen) = self.follow(&snapshot, obs, online)?;
                (leads, returns, sim, Choice::Chosen(chosen))
            }
        };
        self.totals.decisions += 1;
        self.totals.sim_env_steps += sim_env_steps;

        // L_Q·d: the online value's change per agent step since this episode's last decision,
        // both ends under the current parameters (so that learning is not counted as motion).
        if let Some((before, steps)) = self.following[e].last_decision.take() {
            if steps > 0 {
                let both = [before.as_slice(), obs].concat();
                let v = policy.values(&both, 2)?;
                self.value_change = self.value_change.max((v[1] - v[0]).abs() / steps as f64);
            }
        }
        let (answer, chosen) = match choice {
            Choice::Chosen(id) => (None, id),
            Choice::Ask => {
                let answer = self.ask(query, obs, &candidates, &estimates);
                self.totals.unanswered += u64::from(answer.is_none());
                let chosen = answer.as_ref().map_or(ONLINE_ID, |a| a.chosen);
                (answer, chosen)
            }
        };
        let trust_steps = match (&answer, self.config.trust_steps) {
            (Some(a), 0) => {
                let eps = |i: usize| a.ranking.get(i).map(|r| r.epsilon);
                let best = eps(0).unwrap_or(0.0);
                trust_horizon(best, eps(1), self.value_change, self.config.trust_max)
            }
            (None, 0) => self.config.trust_max,
            (_, fixed) => fixed,
        };
        self.following[e] = Following {
            policy: chosen,
            steps_left: trust_steps,
            last_decision: Some((obs.to_vec(), 0)),
        };
        let decision = Decision {
            chosen,
            candidates,
            estimates,
            answer,
            trust_steps,
            sim_env_steps,
        };
        if let Some(log) = &mut self.log {
            log.write(env_steps, e, &decision, self.value_change)?;
        }
        Ok(Some(decision))
    }

    /// Decides for each environment `e` of `envs` (observing `obs`, `[E, obs_dim]`) that
    /// `active(e)` names and whose steps are up ([`Cash::decide_if_due`]); `switched(e)` for
    /// each whose policy changed, whose
    /// planner warm start is from before the other policy acted. Training and the CASH agent's
    /// evaluation decide through it.
    pub(crate) fn decide_each(
        &mut self,
        (envs, obs): (&[Box<dyn Env>], &[f32]),
        active: impl Fn(usize) -> bool,
        online: Online<'_>,
        (rng, query): (&mut StdRng, &mut Query<'_>),
        mut switched: impl FnMut(usize),
    ) -> anyhow::Result<()> {
        let o = obs.len() / envs.len();
        for e in (0..envs.len()).filter(|&e| active(e)) {
            let before = self.following(e);
            let state = &obs[e * o..(e + 1) * o];
            self.decide_if_due((e, envs[e].as_ref(), state), online, rng, query)?;
            if before != self.following(e) {
                switched(e);
            }
        }
        Ok(())
    }

    /// [`Cash::cached_action`] of each environment (observing `obs`, `[E, obs_dim]`) that
    /// `active(e)` names, `None` for the others; `switched(e)` for each whose policy left the
    /// store, so that the online one takes over.
    pub(crate) fn cached_actions(
        &mut self,
        obs: &[f32],
        active: impl Fn(usize) -> bool,
        mut switched: impl FnMut(usize),
    ) -> anyhow::Result<Vec<Option<Vec<f32>>>> {
        let n = self.following.len();
        let o = obs.len() / n;
        let mut out = vec![None; n];
        for (e, slot) in out.iter_mut().enumerate().filter(|(e, _)| active(*e)) {
            let before = self.following(e);
            *slot = self.cached_action(e, &obs[e * o..(e + 1) * o])?;
            if before != self.following(e) {
                switched(e);
            }
        }
        Ok(out)
    }

    /// The action of the cached policy environment `e` follows at `obs`, in the networks'
    /// units; `None` when it follows the online policy. A policy removed from the store since
    /// it was chosen (another environment's decision reread the store) hands over to the online
    /// one.
    pub(crate) fn cached_action(
        &mut self,
        e: usize,
        obs: &[f32],
    ) -> anyhow::Result<Option<Vec<f32>>> {
        let id = self.following[e].policy;
        if id == ONLINE_ID {
            return Ok(None);
        }
        let Ok((_, policy)) = self.store.get(id) else {
            tracing::warn!(policy = id, "the policy acting left the store; online acts");
            self.following[e].policy = ONLINE_ID;
            return Ok(None);
        };
        let mut unit = vec![0.0; self.act_dim];
        policy.act(obs, &mut unit)?;
        Ok(Some(unit))
    }

    /// The comparable cached policies, in store order.
    fn comparable_cached(&self) -> Vec<&cash::policy::CachedPolicy> {
        self.store
            .policies()
            .iter()
            .filter(|(entry, _)| self.online_kind.comparable(&entry.kind))
            .map(|(_, p)| p)
            .collect()
    }

    /// The cache's answer to a decision, or `None` (the online policy acts) when the query
    /// failed or named a policy this actor's store does not hold.
    fn ask(
        &self,
        query: &mut Query<'_>,
        obs: &[f32],
        candidates: &[f32],
        estimates: &[f64],
    ) -> Option<CacheAnswer> {
        match query(obs, candidates, estimates) {
            Ok(a) if a.chosen == ONLINE_ID || self.store.get(a.chosen).is_ok() => Some(a),
            Ok(a) => {
                tracing::warn!(
                    chosen = a.chosen,
                    "the cache chose a policy this actor's store does not hold; online acts"
                );
                None
            }
            Err(err) => {
                tracing::warn!(error = %err, "no answer from the cache; online acts");
                None
            }
        }
    }

    /// `cash.selection = "return"`: every policy, the online one first, followed by its mean
    /// for m steps from `snapshot` (the online one through the planner with `cash.follow_online
    /// = "planner"`), then π's mean to n, bootstrapped with V₀. Returns each policy's first
    /// action at `obs` by its mean (`[P, act_dim]`, the log's candidates: π's for the online
    /// one), the returns, the env steps simulated and the id of the highest return (the first
    /// of equal ones).
    fn follow(
        &mut self,
        snapshot: &[f64],
        obs: &[f32],
        online: Online<'_>,
    ) -> anyhow::Result<(Vec<f32>, Vec<f64>, u64, u64)> {
        let policy = online.policy;
        let planned = match (self.config.follow_online, online.planner) {
            (FollowOnline::Planner, Some(client)) => {
                Some(PlannedLead::new(client, policy, online.env_steps))
            }
            _ => None,
        };
        // The store's fields borrowed apart from the estimator's, which the rollouts change.
        let (store, kind) = (&self.store, &self.online_kind);
        let mut ids = vec![ONLINE_ID];
        let mut leaders: Vec<&dyn Continuation> = vec![policy];
        for (entry, p) in store.policies() {
            if kind.comparable(&entry.kind) {
                ids.push(entry.id);
                leaders.push(p);
            }
        }
        let mut leads = Vec::with_capacity(leaders.len() * self.act_dim);
        for p in &leaders {
            leads.extend(p.mean_actions(obs, 1)?);
        }
        if let Some(planned) = &planned {
            leaders[0] = planned;
        }
        let s = self.settings;
        let (returns, sim) = self.estimator.follow(
            s.rollout_steps,
            s.bootstrap,
            snapshot,
            &leaders,
            self.config.trust_steps,
            policy,
        )?;
        let best = first_max(&returns);
        Ok((leads, returns, sim, ids[best]))
    }

    /// The K candidates at `obs`, `[K, act_dim]` in the networks' units: π's mean, each
    /// comparable cached policy's action (as many as fit after it), then samples around π's
    /// mean clipped to [-1, 1].
    fn candidates(
        &self,
        obs: &[f32],
        policy: &ActorPolicy,
        rng: &mut StdRng,
    ) -> anyhow::Result<Vec<f32>> {
        let cached = self.comparable_cached();
        self.estimator
            .candidates(&self.settings, obs, policy, &cached, rng)
    }

    /// Q̂ of each candidate from `snapshot` (the real environment's state) and the env steps
    /// simulated ([`Estimator::estimate`] with n and the bootstrap).
    fn estimate(
        &mut self,
        snapshot: &[f64],
        candidates: &[f32],
        policy: &ActorPolicy,
    ) -> anyhow::Result<(Vec<f64>, u64)> {
        let s = self.settings;
        self.estimator
            .estimate(s.rollout_steps, s.bootstrap, snapshot, candidates, policy)
    }
}

/// Who chooses at a decision: the cache-server, asked, or the rollouts themselves.
enum Choice {
    Ask,
    Chosen(u64),
}

/// Index of the first of the largest values (NaN never wins).
pub(crate) fn first_max(values: &[f64]) -> usize {
    let mut best = 0;
    for (i, &v) in values.iter().enumerate() {
        if v > values[best] || values[best].is_nan() && !v.is_nan() {
            best = i;
        }
    }
    best
}

/// `cash-decisions-<actor>.csv` in the run directory: one row per decision.
struct DecisionLog {
    file: std::io::BufWriter<std::fs::File>,
    rows: u64,
}

impl DecisionLog {
    fn open(path: &Path) -> anyhow::Result<Self> {
        let file = cash_proto::process::append_csv(path, cash::decision_log::HEADER)
            .map_err(anyhow::Error::msg)?;
        Ok(Self { file, rows: 0 })
    }

    fn write(
        &mut self,
        env_steps: u64,
        env: usize,
        d: &Decision,
        value_change: f64,
    ) -> anyhow::Result<()> {
        let ranked = |i: usize| d.answer.as_ref().and_then(|a| a.ranking.get(i));
        let field = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
        let best = d
            .estimates
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        writeln!(
            self.file,
            "{env_steps},{env},{},{},{},{},{},{},{},{},{value_change},{best},{}",
            d.chosen,
            field(ranked(0).map(|r| r.distance)),
            field(ranked(1).map(|r| r.distance)),
            field(ranked(0).map(|r| r.epsilon)),
            field(ranked(1).map(|r| r.epsilon)),
            field(d.answer.as_ref().map(|a| a.gap)),
            d.trust_steps,
            d.sim_env_steps,
            d.estimates[0],
        )?;
        self.rows += 1;
        // Rows reach the file in groups: a killed actor loses at most the last few decisions
        // of a diagnostic log, never training data.
        if self.rows.is_multiple_of(32) {
            self.file.flush()?;
        }
        Ok(())
    }
}

impl Drop for DecisionLog {
    fn drop(&mut self) {
        let _ = self.file.flush();
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use cash::horizons::rollout_horizon;
    use cash_proto::config::{ActorMode, Algorithm, EnvId};
    use cash_proto::TransitionLayout;
    use rand::SeedableRng;

    /// The online policy acting without a planner, at env step 0.
    pub(crate) fn online(policy: &ActorPolicy) -> Online<'_> {
        Online {
            policy,
            planner: None,
            env_steps: 0,
        }
    }

    /// Walker2d-v5 at action repeat 2, TD-MPC in mode `cash`: K = 5, n = `rollout_steps`, m = 3.
    pub(crate) fn walker_config(rollout_steps: usize) -> RunConfig {
        let mut config = RunConfig::default();
        config.env.id = EnvId::Walker2dV5;
        config.env.action_repeat = 2;
        config.learner.algorithm = Algorithm::Tdmpc;
        config.actor.mode = ActorMode::Cash;
        config.cache.serve = true;
        config.cash.candidates = 5;
        config.cash.rollout_steps = rollout_steps;
        config.cash.trust_steps = 3;
        config
    }

    /// An untrained policy of `kind` stored in the store of the run directory `run_dir`: the
    /// store, the policy's id and the policy.
    pub(crate) fn store_untrained(
        config: &RunConfig,
        run_dir: &Path,
        kind: NetworkKind,
    ) -> (Store, u64, cash::policy::CachedPolicy) {
        use cash::store::Entry;
        let stored = cash::policy::CachedPolicy::untrained(&kind).unwrap();
        let entry = Entry::new("walker", "t", "test", kind, stored.layout().hash());
        let (mut store, _) = Store::open(&cash::store::store_dir(config, run_dir)).unwrap();
        let id = store
            .insert(entry, stored.named_tensors().into_iter().collect())
            .unwrap();
        (store, id, stored)
    }

    fn setup(config: &RunConfig) -> (Cash, ActorPolicy, Box<dyn Env>, tempfile::TempDir) {
        let dir = tempfile::tempdir().unwrap();
        let env = cash_sim::make(config.env.id, config.env.action_repeat).unwrap();
        let spec = env.spec().clone();
        let cash = Cash::new(config, &spec, 1, dir.path(), None).unwrap();
        let policy = ActorPolicy::new(config, &spec).unwrap();
        (cash, policy, env, dir)
    }

    /// One rollout from `snapshot` on a fresh simulator, by hand: `lead`'s action while it has
    /// one, then `policy`'s mean, for `n` agent steps, plus γⁿ·V₀ unless it terminated. Returns
    /// the return and the env steps simulated.
    fn by_hand(
        config: &RunConfig,
        snapshot: &[f64],
        n: usize,
        lead: impl Fn(usize, &[f32]) -> Option<Vec<f32>>,
        policy: &ActorPolicy,
    ) -> (f64, u64) {
        let mut sim = cash_sim::make(config.env.id, 2).unwrap();
        let (o, a) = (sim.spec().obs_dim, sim.spec().act_dim);
        let mut x = vec![0.0; o];
        sim.restore(snapshot, &mut x).unwrap();
        let gamma = config.tdmpc.discount;
        let (mut expected, mut weight, mut steps) = (0.0, 1.0, 0);
        let mut rng = StdRng::seed_from_u64(0);
        let mut action = vec![0.0; a];
        let mut bootstrap = true;
        for t in 0..n {
            let unit =
                lead(t, &x).unwrap_or_else(|| policy.act_unit(&x, 1, true, &mut rng).unwrap());
            sim.spec().to_bounds(&unit, &mut action);
            let mut next = vec![0.0; o];
            let out = sim.step(&action, &mut next).unwrap();
            x = next;
            steps += 2;
            expected += weight * out.reward;
            weight *= gamma;
            if out.terminated || out.truncated {
                bootstrap = !out.terminated;
                break;
            }
        }
        if bootstrap {
            let v = policy.values(&x, 1).unwrap()[0];
            assert!(v != 0.0, "a bootstrap that adds something");
            expected += weight * v;
        }
        (expected, steps)
    }

    #[test]
    fn each_estimate_is_its_rollout_then_pi_then_the_online_value() {
        let config = walker_config(6);
        let (mut cash, mut policy, mut env, _dir) = setup(&config);
        policy.randomise(7);
        let spec = env.spec().clone();
        let (o, a) = (spec.obs_dim, spec.act_dim);
        let mut obs = vec![0.0; o];
        env.reset(3, &mut obs);
        let mut rng = StdRng::seed_from_u64(1);
        let candidates = cash.candidates(&obs, &policy, &mut rng).unwrap();
        assert_eq!(candidates.len(), 5 * a);
        let mean = policy.act_unit(&obs, 1, true, &mut rng).unwrap();
        assert_eq!(&candidates[..a], &mean[..], "π's mean comes first");
        assert!(candidates.iter().all(|u| (-1.0..=1.0).contains(u)));
        assert_ne!(&candidates[a..2 * a], &mean[..], "the rest are samples");

        let snapshot = env.snapshot();
        let (estimates, simulated) = cash.estimate(&snapshot, &candidates, &policy).unwrap();
        // Each candidate again, alone, on a fresh simulator.
        let mut steps = 0;
        for (k, &estimate) in estimates.iter().enumerate() {
            let candidate = &candidates[k * a..(k + 1) * a];
            let lead = |t: usize, _: &[f32]| (t == 0).then(|| candidate.to_vec());
            let (expected, simulated) = by_hand(&config, &snapshot, 6, lead, &policy);
            steps += simulated;
            assert!(
                (estimate - expected).abs() <= 1e-4 * expected.abs().max(1.0),
                "candidate {k}: {estimate} vs {expected}"
            );
        }
        assert_eq!(simulated, steps, "every simulated env step counted");
        // The real environment is untouched.
        assert_eq!(env.snapshot(), snapshot);
    }

    #[test]
    fn the_chosen_policy_acts_for_its_steps_and_a_failed_query_leaves_online() {
        let config = walker_config(2);
        let (mut cash, policy, mut env, _dir) = setup(&config);
        let mut obs = vec![0.0; env.spec().obs_dim];
        env.reset(0, &mut obs);
        let mut rng = StdRng::seed_from_u64(2);
        let asked = std::cell::Cell::new(0);
        let mut failing = |_: &[f32], _: &[f32], _: &[f64]| -> anyhow::Result<CacheAnswer> {
            asked.set(asked.get() + 1);
            anyhow::bail!("no cache-server")
        };
        for step in 0..7 {
            let decided = cash
                .decide_if_due(
                    (0, env.as_ref(), &obs),
                    online(&policy),
                    &mut rng,
                    &mut failing,
                )
                .unwrap();
            // trust_steps = 3: decisions at steps 0, 3 and 6.
            assert_eq!(decided.is_some(), step % 3 == 0, "step {step}");
            if let Some(d) = decided {
                assert_eq!((d.chosen, d.answer, d.trust_steps), (ONLINE_ID, None, 3));
                assert_eq!(
                    d.sim_env_steps,
                    5 * 2 * 2,
                    "5 candidates × 2 steps × repeat 2"
                );
            }
            assert_eq!(cash.cached_action(0, &obs).unwrap(), None);
            cash.stepped(0);
        }
        assert_eq!(asked.get(), 3);
        assert_eq!(cash.totals.unanswered, 3);
        assert_eq!(cash.totals.cached_env_steps, 0);
        // A new episode decides at once.
        cash.episode_started(0);
        assert!(cash
            .decide_if_due(
                (0, env.as_ref(), &obs),
                online(&policy),
                &mut rng,
                &mut failing
            )
            .unwrap()
            .is_some());
        // An answer naming a policy this actor's store does not hold leaves online in charge.
        cash.episode_started(0);
        let mut unknown = |_: &[f32], _: &[f32], _: &[f64]| {
            Ok(CacheAnswer {
                chosen: 42,
                gap: 1.0,
                params_version: 1,
                ranking: Vec::new(),
            })
        };
        let d = cash
            .decide_if_due(
                (0, env.as_ref(), &obs),
                online(&policy),
                &mut rng,
                &mut unknown,
            )
            .unwrap()
            .unwrap();
        assert_eq!((d.chosen, cash.following(0)), (ONLINE_ID, ONLINE_ID));
        assert_eq!(cash.rollout_steps(), 2);
    }

    #[test]
    fn a_cached_policy_acts_until_it_leaves_the_store() {
        let config = walker_config(2);
        let (mut cash, _, mut env, dir) = setup(&config);
        let (mut store, id, stored) =
            store_untrained(&config, dir.path(), cash.online_kind.clone());
        cash.store.reopen_if_changed().unwrap();
        let mut obs = vec![0.0; env.spec().obs_dim];
        env.reset(0, &mut obs);
        cash.following[0] = Following {
            policy: id,
            steps_left: 3,
            last_decision: None,
        };
        let mut expected = vec![0.0; env.spec().act_dim];
        stored.act(&obs, &mut expected).unwrap();
        assert_eq!(cash.cached_action(0, &obs).unwrap(), Some(expected));
        cash.stepped(0);
        assert_eq!(
            cash.totals.cached_env_steps, 2,
            "one agent step at repeat 2"
        );
        // Another process removes it; a reread store no longer holds it.
        store.remove(id).unwrap();
        cash.store.reopen_if_changed().unwrap();
        assert_eq!(cash.cached_action(0, &obs).unwrap(), None);
        assert_eq!(cash.following(0), ONLINE_ID);
    }

    #[test]
    fn a_transition_is_marked_cached_when_a_stored_policy_chose_its_action() {
        let config = walker_config(2);
        let (mut cash, policy, _, dir) = setup(&config);
        let (mut store, id, stored) =
            store_untrained(&config, dir.path(), cash.online_kind.clone());
        cash.store.reopen_if_changed().unwrap();
        let mut batch = crate::Batch::new(&config).unwrap();
        let spec = batch.envs[0].spec().clone();
        let layout = TransitionLayout {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
        };
        batch.envs[0].reset(0, &mut batch.obs);
        cash.following[0] = Following {
            policy: id,
            steps_left: 3,
            last_decision: None,
        };
        let mut rng = StdRng::seed_from_u64(0);
        let mut not_asked = |_: &[f32], _: &[f32], _: &[f64]| -> anyhow::Result<CacheAnswer> {
            panic!("no decision is due")
        };
        let mut act_and_step = |cash: &mut Cash, batch: &mut crate::Batch| {
            let ctx = online(&policy);
            crate::cash_actions(cash, batch, &spec, ctx, &mut not_asked, &mut rng).unwrap();
            let mut out = crate::Recorder::new(layout, 0, 1);
            let before = batch.obs.clone();
            batch.step(&mut out, &mut Default::default(), &mut rng);
            (before, out.records)
        };
        let (obs, record) = act_and_step(&mut cash, &mut batch);
        let mut expected = vec![0.0; spec.act_dim];
        stored.act(&obs, &mut expected).unwrap();
        assert_eq!(&record[layout.action()..layout.reward()], &expected[..]);
        assert!(layout.tags(&record).cached, "the stored policy acted");
        // It leaves the store: the online policy acts, and its transition is not marked.
        store.remove(id).unwrap();
        cash.store.reopen_if_changed().unwrap();
        let (_, record) = act_and_step(&mut cash, &mut batch);
        assert_eq!(cash.following(0), ONLINE_ID);
        assert!(!layout.tags(&record).cached, "the online policy acted");
    }

    #[test]
    fn return_selection_follows_each_policy_for_m_steps_and_the_highest_return_acts() {
        use cash::policy::CachedPolicy;
        use cash::store::Entry;
        let mut config = walker_config(6);
        config.cash.selection = Selection::Return;
        let (mut cash, mut policy, mut env, dir) = setup(&config);
        policy.randomise(7);
        let spec = env.spec().clone();
        let mut other = ActorPolicy::new(&config, &spec).unwrap();
        other.randomise(8);
        let kind = cash.online_kind.clone();
        let hash = CachedPolicy::layout_hash(&kind).unwrap();
        let (mut store, _) = Store::open(&cash::store::store_dir(&config, dir.path())).unwrap();
        let mut ids = Vec::new();
        for (name, p) in [("copy", &policy), ("other", &other)] {
            let entry = Entry::new(name, "t", "test", kind.clone(), hash);
            let tensors = p.named_tensors().into_iter().collect();
            ids.push(store.insert(entry, tensors).unwrap());
        }
        cash.store.reopen_if_changed().unwrap();
        let mut obs = vec![0.0; spec.obs_dim];
        env.reset(3, &mut obs);
        let snapshot = env.snapshot();
        let mut rng = StdRng::seed_from_u64(1);
        let mut not_asked = |_: &[f32], _: &[f32], _: &[f64]| -> anyhow::Result<CacheAnswer> {
            panic!("the cache-server is not asked")
        };
        let d = cash
            .decide_if_due(
                (0, env.as_ref(), &obs),
                online(&policy),
                &mut rng,
                &mut not_asked,
            )
            .unwrap()
            .unwrap();
        assert_eq!(d.estimates.len(), 3, "online, copy, other");
        assert_eq!(
            d.estimates[0], d.estimates[1],
            "a copy is followed as the online policy is"
        );
        // The other policy's return by hand: its mean for m = 3 steps, then π's to n = 6.
        let lead = |t: usize, x: &[f32]| {
            let mut unused = StdRng::seed_from_u64(0);
            (t < 3).then(|| other.act_unit(x, 1, true, &mut unused).unwrap())
        };
        let (expected, steps) = by_hand(&config, &snapshot, 6, lead, &policy);
        assert!(
            (d.estimates[2] - expected).abs() <= 1e-4 * expected.abs().max(1.0),
            "{} vs {expected}",
            d.estimates[2]
        );
        assert_ne!(
            d.estimates[2], d.estimates[0],
            "another policy, another return"
        );
        let best = if d.estimates[2] > d.estimates[0] {
            ids[1]
        } else {
            ONLINE_ID
        };
        assert_eq!((d.chosen, cash.following(0)), (best, best));
        assert_eq!(
            (d.answer, d.trust_steps, cash.totals.unanswered),
            (None, 3, 0)
        );
        assert!(
            d.sim_env_steps >= steps && d.sim_env_steps <= 3 * 12,
            "{}",
            d.sim_env_steps
        );
        assert_eq!(env.snapshot(), snapshot, "the real environment untouched");
        assert_eq!(
            first_max(&[1.0, f64::NAN, 3.0, 3.0]),
            2,
            "the first of the largest"
        );
        assert_eq!(first_max(&[f64::NAN, 0.5]), 1, "NaN never wins");
    }

    #[test]
    fn lemma_1_sets_the_rollout_length_when_none_is_fixed() {
        let mut config = walker_config(0);
        config.cash.rollout_cost = 1.0;
        config.cash.reward_max = 1.0;
        let (cash, ..) = setup(&config);
        // R_max per agent step = 2 (repeat 2), γ = 0.99.
        assert_eq!(cash.rollout_steps(), rollout_horizon(1.0, 2.0, 0.99));
        config.cash.rollout_max = 10;
        let (capped, ..) = setup(&config);
        assert_eq!(capped.rollout_steps(), 10);
    }
}
