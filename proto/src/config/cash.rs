//! CASH's settings (actor mode `cash`): how candidates are formed and rolled out, and how long
//! the chosen policy acts. The algorithm and both horizons are in shared/DESIGN.md; the cache it
//! queries is `[cache]`.

use serde::{Deserialize, Serialize};

/// How the online policy acts when the cache chooses it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OnlineActs {
    /// Through the planner process (TD-MPC's MPPI): CASH with an empty or useless cache acts as
    /// TD-MPC does.
    #[default]
    Planner,
    /// With the policy network π alone (no planner process is started).
    Policy,
}

/// How a decision chooses the policy that acts next.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Selection {
    /// The paper's: the cache-server ranks every policy's Q over the K candidates against their
    /// rollout estimates Q̂ by Kendall tau distance, and the closest acts.
    #[default]
    Kendall,
    /// Ours, where learned Qs do not order nearby actions (docs/cash-study.md part 4): each
    /// policy (the online one and every comparable cached one) is followed by its mean for m =
    /// `trust_steps` agent steps on a scratch copy, then π's mean to n, bootstrapped with V₀;
    /// the highest return acts (online first on equal returns). No Q of a cached policy is read
    /// and the cache-server is not asked.
    Return,
}

/// What the return rule's rollouts follow for the online policy's m steps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FollowOnline {
    /// π's mean, as every continuation is (the runs of docs/cash-study.md up to its sixth
    /// reading).
    #[default]
    Prior,
    /// The planner, as the online policy acts when chosen with `cash.online = "planner"`: each of
    /// the m steps is a plan of its own (the planner keeps a rollout's warm start apart from the
    /// real environments'). Where the planner does much better than π's mean, following π's mean
    /// undervalues the online policy against the cached ones (docs/cash-study.md, the seventh
    /// reading). Costs min(m, n) plans a decision.
    Planner,
}

/// The CASH control loop of actor mode `cash`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CashConfig {
    /// Candidate actions per decision (K): the online policy's action, each comparable cached
    /// policy's action (as many as fit), the rest sampled around the online action.
    pub candidates: usize,
    /// Standard deviation of the samples around the online action, in the networks' action
    /// units ([-1, 1] per dimension; samples are clipped to it).
    pub sample_std: f64,
    /// Rollout length in agent steps (n: the candidate, then the online policy, then the
    /// bootstrap V₀ = the online Q). 0: n* of Lemma 1 from `rollout_cost`, `reward_max` and
    /// `tdmpc.discount`, at most `rollout_max`.
    pub rollout_steps: usize,
    /// Lemma 1's c: the cost of one simulated agent step, in reward units.
    pub rollout_cost: f64,
    /// Lemma 1's R_max: the largest |reward| of one env step (an agent step's bound is this
    /// times `env.action_repeat`).
    pub reward_max: f64,
    /// Upper bound of Lemma 1's n*.
    pub rollout_max: usize,
    /// Agent steps the chosen policy acts before the next decision (m). 0: the sound form of
    /// Lemma 3, (ε_runner-up − ε_chosen) / (2·L_Q·d), with L_Q·d the largest change of the
    /// online value per agent step seen between decisions, clamped to [1, `trust_max`].
    pub trust_steps: usize,
    /// Upper bound of Lemma 3's m (and m while no change of Q has been seen).
    pub trust_max: usize,
    /// `"planner"` (default) or `"policy"`: how the online policy acts when chosen.
    pub online: OnlineActs,
    /// Longest wait for the cache-server's answer; without one the online policy acts.
    pub query_timeout_ms: u64,
    /// `"kendall"` (default, the paper's) or `"return"`: how a decision chooses (see
    /// [`Selection`]).
    pub selection: Selection,
    /// `"prior"` (default) or `"planner"`: what `selection = "return"` follows for the online
    /// policy's m steps (see [`FollowOnline`]).
    pub follow_online: FollowOnline,
    /// Every evaluation also measures the CASH agent itself (metrics.csv rows `eval_cash`):
    /// deterministic episodes that decide between the online and the cached policies as
    /// training does, beside the online policy's own evaluation (rows `eval`). The first says
    /// what acting with the cache is worth, the second what the learner took from it. Costs
    /// each evaluation its decisions' rollouts.
    pub evaluate_agent: bool,
}

impl Default for CashConfig {
    fn default() -> Self {
        Self {
            candidates: 8,
            sample_std: 0.3,
            rollout_steps: 0,
            rollout_cost: 1.0,
            reward_max: 1.0,
            rollout_max: 200,
            trust_steps: 0,
            trust_max: 50,
            online: OnlineActs::Planner,
            query_timeout_ms: 5000,
            selection: Selection::Kendall,
            follow_online: FollowOnline::Prior,
            evaluate_agent: true,
        }
    }
}

impl CashConfig {
    /// Checks every value's range; the error names the field (`cash.<field>`). `max_candidates`
    /// is the cache's limit (`cache.max_candidates`).
    pub fn validate(&self, max_candidates: usize) -> Result<(), (String, String)> {
        let fail = |field: &str, message: String| Err((format!("cash.{field}"), message));
        if !(2..=max_candidates).contains(&self.candidates) {
            return fail(
                "candidates",
                format!("must be 2 to cache.max_candidates = {max_candidates}"),
            );
        }
        if !(self.sample_std.is_finite() && self.sample_std > 0.0) {
            return fail("sample_std", "must be a positive number".into());
        }
        for (field, v) in [
            ("rollout_cost", self.rollout_cost),
            ("reward_max", self.reward_max),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return fail(field, "must be a positive number".into());
            }
        }
        if self.rollout_max == 0 || self.rollout_steps > self.rollout_max {
            return fail("rollout_max", "must be ≥ 1 and ≥ cash.rollout_steps".into());
        }
        if self.trust_max == 0 || self.trust_steps > self.trust_max {
            return fail("trust_max", "must be ≥ 1 and ≥ cash.trust_steps".into());
        }
        if self.query_timeout_ms == 0 {
            return fail("query_timeout_ms", "must be ≥ 1".into());
        }
        if self.selection == Selection::Return && self.trust_steps == 0 {
            return fail(
                "trust_steps",
                "must be ≥ 1 with cash.selection = \"return\": each policy is followed for m = \
                 trust_steps steps in its rollout (Lemma 3's m needs the Kendall ranking's ε)"
                    .into(),
            );
        }
        if self.follow_online == FollowOnline::Planner
            && (self.selection != Selection::Return || self.online != OnlineActs::Planner)
        {
            return fail(
                "follow_online",
                "\"planner\" needs cash.selection = \"return\" (only its rollouts follow a \
                 policy) and cash.online = \"planner\" (the planner process must run)"
                    .into(),
            );
        }
        Ok(())
    }
}
