//! Q-learning, and Q-learning inside CASH's control loop, on one gridworld task.
//!
//! CASH (DESIGN.md): at a decision state s, each of the 4 actions a_k is rolled out n* steps on a
//! copy of the simulator (a gridworld state is its own snapshot) — a_k first, then the online
//! greedy policy — and scored Q̂(s, a_k) = Σ γ^i r_i + γ^{n*}·V_0(s_{n*}); the cache ranks every
//! cached table and the online Q_0 against Q̂ by Kendall tau distance ([`cash::query::rank`], the
//! server's own code); the chosen table acts ε-greedily for the next m real steps. Q_0 learns by
//! Q-learning from every real transition, whichever table acted, so with a cache that never wins
//! CASH acts exactly as Q-learning does (it only spends simulated steps).

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

use super::gridworld::{Grid, Task, ACTIONS};
use cash::horizons::{rollout_horizon, trust_horizon};
use cash::kendall::MergeScratch;
use cash::policy::{CachedPolicy, NetworkKind};
use cash::query::{rank, Answer, Checked, RankSettings, ONLINE_ID};

/// How long each candidate is rolled out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rollout {
    /// A fixed n.
    Fixed(usize),
    /// Lemma 1's n* for this cost of a simulated step (R_max = the task's largest |reward|).
    Lemma1 {
        /// Cost of one simulated step, in reward units.
        cost: f64,
    },
}

/// How long the chosen table acts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Trust {
    /// A fixed m.
    Fixed(usize),
    /// The corrected Lemma 3, at most `max` steps.
    Lemma3 {
        /// Upper bound of m.
        max: usize,
    },
}

/// Every knob of a learning run.
#[derive(Debug, Clone, Copy)]
pub struct Settings {
    /// Discount.
    pub gamma: f64,
    /// Q-learning step size.
    pub alpha: f64,
    /// ε of the ε-greedy behaviour (whichever table acts).
    pub epsilon: f64,
    /// Real steps after which a run that never reached the optimal return stops.
    pub max_steps: u64,
    /// Steps after which an episode is cut.
    pub episode_cap: usize,
    /// The greedy online policy is evaluated every this many real steps.
    pub eval_every: u64,
    /// CASH's rollout horizon.
    pub rollout: Rollout,
    /// CASH's trust horizon.
    pub trust: Trust,
    /// Kendall tau penalty of a pair tied in one ranking only.
    pub tie_penalty: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            gamma: 0.95,
            alpha: 0.5,
            epsilon: 0.1,
            max_steps: 200_000,
            episode_cap: 200,
            eval_every: 50,
            rollout: Rollout::Lemma1 { cost: 0.05 },
            trust: Trust::Lemma3 { max: 32 },
            tie_penalty: 0.5,
        }
    }
}

/// What one run did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outcome {
    /// Real steps until the agent's own behaviour without exploration — for CASH, decisions
    /// through the cache and the chosen tables acting greedily; for Q-learning, the greedy
    /// online table — first reached the optimal return (`None`: not within `max_steps`).
    pub agent_steps_to_optimal: Option<u64>,
    /// Real steps until the greedy online table alone first reached the optimal return.
    pub real_steps_to_optimal: Option<u64>,
    /// Simulated (rollout) steps of training until both were reached (evaluations excluded).
    pub simulated_steps: u64,
    /// Decisions taken, and how many chose each policy (index 0: online, then the cache's).
    pub chosen: Vec<u64>,
    /// The n* used.
    pub rollout_horizon: usize,
    /// Mean m over the decisions.
    pub mean_trust: f64,
}

/// A cached policy of the study: a name and its action values (row-major `[states, ACTIONS]`).
#[derive(Debug, Clone)]
pub struct CachedTable {
    /// Name in tables and plots.
    pub name: String,
    /// The values.
    pub q: Vec<f64>,
}

fn greedy(q: &[f64], s: usize) -> usize {
    let row = &q[s * ACTIONS..(s + 1) * ACTIONS];
    (0..ACTIONS).fold(0, |best, a| if row[a] > row[best] { a } else { best })
}

fn value(q: &[f64], s: usize) -> f64 {
    q[s * ACTIONS..(s + 1) * ACTIONS]
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max)
}

/// Undiscounted return of the greedy policy of `q` from the start, cut at `cap` steps.
fn greedy_return(grid: &Grid, task: &Task, q: &[f64], cap: usize, gamma: f64) -> f64 {
    let (mut s, mut total) = (grid.start, 0.0);
    for _ in 0..cap {
        let s2 = grid.next(s, greedy(q, s));
        total += task.reward(s, s2, gamma);
        if task.terminal(s2) {
            return total;
        }
        s = s2;
    }
    total
}

fn as_policy(q: &[f64]) -> CachedPolicy {
    CachedPolicy::Tabular {
        actions: ACTIONS,
        q: q.iter().map(|&x| x as f32).collect(),
    }
}

/// CASH's behaviour at one point of training: the task, the online table, the cache and the
/// horizons' state.
pub struct Behaviour<'a> {
    /// The layout.
    pub grid: &'a Grid,
    /// The task being learned.
    pub task: &'a Task,
    /// The online table.
    pub q0: &'a [f64],
    /// The cached tables (values, for acting).
    pub tables: &'a [CachedTable],
    /// The same tables as the ranking takes them ([`cached_policies`]).
    pub cached: &'a [(String, CachedPolicy)],
    /// The rollout horizon.
    pub n_star: usize,
    /// The largest observed one-step change of V₀ (Lemma 3's L_Q·d).
    pub lq_d: f64,
}

impl Behaviour<'_> {
    /// One CASH decision at `s`: every action rolled out `n_star` steps (it, then the greedy
    /// online policy of `q0`), the online table and the cached ones ranked against the
    /// estimates. Returns the answer and the simulated steps spent.
    pub fn decide(
        &self,
        s: usize,
        settings: &Settings,
        scratch: &mut MergeScratch,
    ) -> (Answer, u64) {
        let (grid, task, q0, gamma) = (self.grid, self.task, self.q0, settings.gamma);
        let mut simulated = 0;
        let mut estimates = [0.0f64; ACTIONS];
        for (a, estimate) in estimates.iter_mut().enumerate() {
            let (mut x, mut total, mut discount, mut action) = (s, 0.0, 1.0, a);
            let mut ended = false;
            for _ in 0..self.n_star {
                let x2 = grid.next(x, action);
                total += discount * task.reward(x, x2, gamma);
                discount *= gamma;
                simulated += 1;
                if task.terminal(x2) {
                    ended = true;
                    break;
                }
                x = x2;
                action = greedy(q0, x);
            }
            *estimate = total + if ended { 0.0 } else { discount * value(q0, x) };
        }
        let online = as_policy(q0);
        let kind = NetworkKind::Tabular {
            states: grid.states(),
            actions: ACTIONS,
        };
        let state = [s as f32];
        let candidates = (0..ACTIONS).map(|a| a as f32).collect();
        let checked = Checked::new(&kind, ACTIONS, &state, candidates, &estimates)
            .expect("the study's queries are valid");
        let policies = std::iter::once((ONLINE_ID, "online", &online)).chain(
            self.cached
                .iter()
                .enumerate()
                .map(|(i, (n, p))| (i as u64 + 1, n.as_str(), p)),
        );
        let answer = rank(
            policies,
            &checked,
            RankSettings {
                tie_penalty: settings.tie_penalty,
                q_pessimism: 0.0,
            },
            scratch,
        )
        .expect("tables always evaluate");
        (answer, simulated)
    }

    /// Undiscounted return from the start without exploration: a decision whenever the trust
    /// horizon runs out, the chosen table acting greedily, cut at the episode cap.
    fn greedy_return(&self, settings: &Settings, scratch: &mut MergeScratch) -> f64 {
        let (mut s, mut total, mut left) = (self.grid.start, 0.0, 0usize);
        let mut acting: Option<usize> = None;
        for _ in 0..settings.episode_cap {
            if left == 0 {
                let (answer, _) = self.decide(s, settings, scratch);
                acting = (answer.chosen != ONLINE_ID).then(|| answer.chosen as usize - 1);
                left = trust_steps(settings, &answer, self.lq_d);
            }
            let q = acting.map_or(self.q0, |i| &self.tables[i].q);
            let s2 = self.grid.next(s, greedy(q, s));
            total += self.task.reward(s, s2, settings.gamma);
            if self.task.terminal(s2) {
                break;
            }
            s = s2;
            left -= 1;
        }
        total
    }
}

/// m for a decision's answer.
fn trust_steps(settings: &Settings, answer: &Answer, lq_d: f64) -> usize {
    match settings.trust {
        Trust::Fixed(m) => m.max(1),
        Trust::Lemma3 { max } => trust_horizon(
            answer.ranking[0].epsilon,
            answer.ranking.get(1).map(|r| r.epsilon),
            lq_d,
            max,
        ),
    }
}

/// The cache's tables as the ranking takes them.
pub fn cached_policies(cache: &[CachedTable]) -> Vec<(String, CachedPolicy)> {
    cache
        .iter()
        .map(|c| (c.name.clone(), as_policy(&c.q)))
        .collect()
}

/// Learns `task` from scratch: plain Q-learning when `cache` is `None`, CASH with these cached
/// tables otherwise (the online table is always ranked beside them).
pub fn learn(
    grid: &Grid,
    task: &Task,
    cache: Option<&[CachedTable]>,
    settings: &Settings,
    seed: u64,
) -> Outcome {
    let s_ = settings;
    let mut rng = SmallRng::seed_from_u64(seed);
    let n_states = grid.states();
    let mut q0 = vec![0.0f64; n_states * ACTIONS];
    // The task's own return along a shortest path (scaled and shaped tasks differ from −d).
    let q_star = task.optimal_q(grid, s_.gamma);
    let optimal = greedy_return(grid, task, &q_star, s_.episode_cap, s_.gamma);
    let r_max = (0..n_states)
        .flat_map(|s| (0..ACTIONS).map(move |a| (s, a)))
        .filter(|&(s, _)| !grid.is_wall(s))
        .map(|(s, a)| task.reward(s, grid.next(s, a), s_.gamma).abs())
        .fold(0.0, f64::max);
    let n_star = match s_.rollout {
        Rollout::Fixed(n) => n.max(1),
        Rollout::Lemma1 { cost } => rollout_horizon(cost, r_max, s_.gamma),
    };
    let cached = cached_policies(cache.unwrap_or(&[]));
    let mut scratch = MergeScratch::default();
    let mut outcome = Outcome {
        chosen: vec![0; cached.len() + 1],
        rollout_horizon: n_star,
        ..Outcome::default()
    };
    let mut trust_sum = 0u64;
    // Largest observed one-step change of V_0 along real transitions: the L_Q·d of Lemma 3.
    let mut lq_d = 0.0f64;

    let (mut s, mut episode_steps, mut left) = (grid.start, 0usize, 0usize);
    let mut acting: Option<usize> = None; // index into `cached`; None: the online table
    for step in 1..=s_.max_steps {
        if cache.is_some() && left == 0 {
            let behaviour = Behaviour {
                grid,
                task,
                q0: &q0,
                tables: cache.unwrap_or(&[]),
                cached: &cached,
                n_star,
                lq_d,
            };
            let (answer, simulated) = behaviour.decide(s, s_, &mut scratch);
            outcome.simulated_steps += simulated;
            acting = (answer.chosen != ONLINE_ID).then(|| answer.chosen as usize - 1);
            outcome.chosen[answer.chosen as usize] += 1;
            left = trust_steps(s_, &answer, lq_d);
            trust_sum += left as u64;
        }
        // Act ε-greedily with the acting table.
        let a = if rng.random::<f64>() < s_.epsilon {
            rng.random_range(0..ACTIONS)
        } else {
            match acting {
                Some(i) => greedy(&cache.unwrap_or(&[])[i].q, s),
                None => greedy(&q0, s),
            }
        };
        let s2 = grid.next(s, a);
        let r = task.reward(s, s2, s_.gamma);
        let done = task.terminal(s2);
        let target = r + if done { 0.0 } else { s_.gamma * value(&q0, s2) };
        let i = s * ACTIONS + a;
        q0[i] += s_.alpha * (target - q0[i]);
        if !done {
            lq_d = lq_d.max((value(&q0, s2) - value(&q0, s)).abs());
        }
        left = left.saturating_sub(1);
        episode_steps += 1;
        s = s2;
        if done || episode_steps >= s_.episode_cap {
            s = grid.start;
            episode_steps = 0;
            left = 0;
        }
        if step % s_.eval_every == 0 {
            let reached = |r: f64| r >= optimal - 1e-9;
            if outcome.real_steps_to_optimal.is_none()
                && reached(greedy_return(grid, task, &q0, s_.episode_cap, s_.gamma))
            {
                outcome.real_steps_to_optimal = Some(step);
            }
            if outcome.agent_steps_to_optimal.is_none() {
                let agent = match cache {
                    None => outcome.real_steps_to_optimal.is_some(),
                    Some(tables) => {
                        let eval = Behaviour {
                            grid,
                            task,
                            q0: &q0,
                            tables,
                            cached: &cached,
                            n_star,
                            lq_d,
                        };
                        reached(eval.greedy_return(s_, &mut scratch))
                    }
                };
                if agent {
                    outcome.agent_steps_to_optimal = Some(step);
                }
            }
            if outcome.real_steps_to_optimal.is_some() && outcome.agent_steps_to_optimal.is_some() {
                break;
            }
        }
    }
    let decisions: u64 = outcome.chosen.iter().sum();
    outcome.mean_trust = trust_sum as f64 / decisions.max(1) as f64;
    outcome
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::study::gridworld::Reward;

    fn setup() -> (Grid, Task, Settings) {
        let grid = Grid::default();
        let task = Task::new(&grid, grid.cell(0, 8), Reward::Base);
        (grid, task, Settings::default())
    }

    fn table(name: &str, q: Vec<f64>) -> CachedTable {
        CachedTable {
            name: name.into(),
            q,
        }
    }

    /// One decision at `s` with the online table untrained (all zeros), rollouts of 10 steps.
    fn decide_untrained(
        grid: &Grid,
        task: &Task,
        cache: &[(String, CachedPolicy)],
        s: usize,
        settings: &Settings,
    ) -> (Answer, u64) {
        let q0 = vec![0.0; grid.states() * ACTIONS];
        let behaviour = Behaviour {
            grid,
            task,
            q0: &q0,
            tables: &[],
            cached: cache,
            n_star: 10,
            lq_d: 0.0,
        };
        behaviour.decide(s, settings, &mut MergeScratch::default())
    }

    /// Q* of `task`, negated: every state's actions ranked the other way round.
    fn negated(grid: &Grid, task: &Task, gamma: f64) -> Vec<f64> {
        task.optimal_q(grid, gamma).iter().map(|x| -x).collect()
    }

    #[test]
    fn a_decision_chooses_the_cached_table_that_ranks_like_the_rollouts() {
        let (grid, task, settings) = setup();
        let q_star =
            Task::new(&grid, task.goal, Reward::Scaled(10.0)).optimal_q(&grid, settings.gamma);
        let adversarial = negated(&grid, &task, settings.gamma);
        let cache = cached_policies(&[table("scaled", q_star), table("adversarial", adversarial)]);
        // One step below the goal: the rollouts (then "up", the untrained table's first action)
        // score up −1, right −1.95, down −2.85, left −8.0; Q* ties down and left.
        let s = grid.cell(1, 8);
        let (answer, simulated) = decide_untrained(&grid, &task, &cache, s, &settings);
        let order: Vec<&str> = answer.ranking.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(order, ["scaled", "online", "adversarial"], "{answer:?}");
        assert_eq!(answer.chosen, 1);
        assert_eq!(answer.ranking[0].distance, 0.5, "the one pair Q* ties");
        assert_eq!(simulated, 1 + 3 + 10 + 2);
    }

    #[test]
    fn an_adversarial_cache_leaves_the_online_table_in_charge() {
        let (grid, task, settings) = setup();
        let adversarial = negated(&grid, &task, settings.gamma);
        let cache = cached_policies(&[table("adversarial", adversarial)]);
        let (answer, _) = decide_untrained(&grid, &task, &cache, grid.cell(1, 8), &settings);
        assert_eq!(answer.chosen, ONLINE_ID, "{answer:?}");
    }

    #[test]
    fn with_the_task_itself_cached_the_agent_acts_optimally_long_before_its_online_table_is() {
        let (grid, task, settings) = setup();
        let q_star = task.optimal_q(&grid, settings.gamma);
        let cache = [table("itself", q_star)];
        let outcomes: Vec<Outcome> = (0..3)
            .map(|seed| learn(&grid, &task, Some(&cache), &settings, seed))
            .collect();
        for o in &outcomes {
            let (agent, online) = (
                o.agent_steps_to_optimal.unwrap(),
                o.real_steps_to_optimal.unwrap_or(u64::MAX),
            );
            assert!(agent < online, "{o:?}");
            assert!(o.chosen[1] > 0, "the cached table acted: {o:?}");
        }
    }

    #[test]
    fn cash_with_nothing_cached_learns_exactly_as_q_learning() {
        let (grid, task, settings) = setup();
        for seed in 0..3 {
            let plain = learn(&grid, &task, None, &settings, seed);
            let cash = learn(&grid, &task, Some(&[]), &settings, seed);
            assert!(
                plain.real_steps_to_optimal.is_some(),
                "Q-learning solves the grid"
            );
            assert_eq!(
                plain.real_steps_to_optimal, cash.real_steps_to_optimal,
                "seed {seed}"
            );
            assert_eq!(plain.agent_steps_to_optimal, plain.real_steps_to_optimal);
            assert_eq!(
                cash.agent_steps_to_optimal, cash.real_steps_to_optimal,
                "only the online table acts"
            );
            assert_eq!(plain.simulated_steps, 0);
            assert!(cash.simulated_steps > 0);
            assert_eq!(cash.chosen.len(), 1);
        }
    }
}
