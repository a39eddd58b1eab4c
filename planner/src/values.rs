//! `cash-values`: does a TD-MPC run's world model know what its plans lead to? The run's policy
//! is rolled out on the real environment as its evaluations act ([`crate::rollout`]), and at
//! every state the model's predictions are set beside what then happened:
//! - Q̂(s, a), the ensemble's mean value of the executed (planned) action, and Q̂(s, π(s)), of the
//!   policy prior's mean action, against the discounted return-to-go G that followed;
//! - how far the executed action is from the policy prior's mean (0 with `--prior`, which acts
//!   with that mean): the planner's departure from the prior whose Q the targets bootstrap on;
//! - the termination head's probability that the next state ends the episode, against the fall;
//! - the reward head's prediction against the reward.
//!
//! States are grouped by how many steps before a fall they are, so the table shows how far
//! ahead the value sees a fall coming — what a horizon-3 planner needs from it, since its
//! imagined rollouts see only three steps of the termination head. States of an episode cut by
//! the time limit are kept only where the unknown tail, γ^(k+1)·V for k steps before the cut,
//! weighs at most [`TAIL_WEIGHT`].

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use cash_model::tdmpc::WorldModel;
use cash_model::{Device, Tensor};

use crate::rollout::{RolloutArgs, RunPolicy};

/// Largest weight γ^(k+1) of a cut episode's unknown tail for its state to be kept.
pub const TAIL_WEIGHT: f64 = 0.01;

/// What to check.
#[derive(Debug, Clone)]
pub struct ValueOptions {
    /// The run, checkpoint, episode length and first seed.
    pub rollout: RolloutArgs,
    /// Episodes, one after the other.
    pub episodes: u32,
    /// Also write every state's record to this CSV file.
    pub csv: Option<PathBuf>,
}

/// One state of a rollout: what happened and what the model predicted there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateRecord {
    /// Episode, from 0.
    pub episode: u32,
    /// Agent step within the episode.
    pub step: u32,
    /// r_t.
    pub reward: f64,
    /// Its prediction R(z_t, a_t).
    pub reward_predicted: f64,
    /// G_t = Σ_k γ^k r_{t+k} to the episode's end.
    pub return_to_go: f64,
    /// Q̂(z_t, a_t) of the executed action: every Q's mean.
    pub q_action: f64,
    /// Q̂(z_t, π(z_t)) of the policy prior's mean action.
    pub q_policy: f64,
    /// Root mean square over the action's dimensions of a_t − π(z_t), in the unit action
    /// space [-1, 1]: how far the executed action departs from the prior's mean.
    pub action_gap: f64,
    /// σ(T(d(z_t, a_t))): predicted probability that s_{t+1} ends the episode (NaN outside
    /// episodic mode).
    pub fall_probability: f64,
    /// σ(T(h(s_{t+1}))): the same head on the real next state's encoding (NaN outside episodic
    /// mode): whether the head knows a terminal state when it sees one.
    pub fall_probability_seen: f64,
    /// Steps from this state to the episode's last (0: the transition into its end).
    pub steps_to_end: u32,
    /// The episode ended in a fall (terminated), not by the time limit.
    pub fell: bool,
}

impl StateRecord {
    /// Whether G_t is known to within [`TAIL_WEIGHT`] of the unknown tail: always after a fall.
    pub fn return_known(&self, discount: f64) -> bool {
        self.fell || discount.powi(self.steps_to_end as i32 + 1) <= TAIL_WEIGHT
    }
}

/// What the check found.
#[derive(Debug, Clone)]
pub struct ValueReport {
    /// Every state of every episode, in order.
    pub states: Vec<StateRecord>,
    /// γ of the returns-to-go (the run's `tdmpc.discount`).
    pub discount: f64,
    /// The checkpoint the model came from.
    pub checkpoint: PathBuf,
}

/// G_t = r_t + γ·G_{t+1} for every step of one episode, nothing after its last step.
pub fn returns_to_go(rewards: &[f64], discount: f64) -> Vec<f64> {
    let mut out = vec![0.0; rewards.len()];
    let mut next = 0.0;
    for (g, r) in out.iter_mut().zip(rewards).rev() {
        next = r + discount * next;
        *g = next;
    }
    out
}

/// σ(T(z)), NaN without a termination head.
fn fall_probability(model: &WorldModel, z: &Tensor) -> cash_model::Result<f64> {
    Ok(match model.termination_logit(z)? {
        Some(logit) => 1.0 / (1.0 + (-first_value(logit)?).exp()),
        None => f64::NAN,
    })
}

/// The first element of `t`.
fn first_value(t: Tensor) -> cash_model::Result<f64> {
    Ok(f64::from(t.flatten_all()?.to_vec1::<f32>()?[0]))
}

/// `values` as a one-row tensor.
fn row(values: &[f32]) -> cash_model::Result<Tensor> {
    Ok(Tensor::from_slice(values, (1, values.len()), &Device::Cpu)?)
}

/// The model's predictions at the state encoded as `z` for the executed action `action`, and
/// at the real next state encoded as `next_z`; what happened is filled in by the caller.
fn predicted(
    model: &WorldModel,
    (z, next_z): (&Tensor, &Tensor),
    action: &[f32],
) -> cash_model::Result<StateRecord> {
    let a = row(action)?;
    let prior = model.pi_mean(z)?;
    let gap = (&a - &prior)?.sqr()?.mean_all()?.sqrt()?;
    Ok(StateRecord {
        episode: 0,
        step: 0,
        reward: 0.0,
        reward_predicted: first_value(model.two_hot().decode(&model.reward_logits(z, &a)?)?)?,
        return_to_go: 0.0,
        q_action: first_value(model.q_mean(z, &a)?)?,
        q_policy: first_value(model.q_mean(z, &prior)?)?,
        action_gap: first_value(gap)?,
        fall_probability: fall_probability(model, &model.next(z, &a)?)?,
        fall_probability_seen: fall_probability(model, next_z)?,
        steps_to_end: 0,
        fell: false,
    })
}

/// Rolls the run's policy out and records every state (see the module documentation).
pub fn check(options: &ValueOptions) -> anyhow::Result<ValueReport> {
    anyhow::ensure!(options.episodes >= 1, "--episodes must be at least 1");
    anyhow::ensure!(
        options.rollout.max_steps != Some(0),
        "--max-steps must be at least 1"
    );
    let (mut policy, mut env) = RunPolicy::open(&options.rollout)?;
    anyhow::ensure!(
        policy.world_model().is_some(),
        "cash-values checks TD-MPC's world model; this run's learner.algorithm is \"{}\"",
        policy.config.learner.algorithm.name()
    );
    let spec = env.spec().clone();
    let discount = policy.config.tdmpc.discount;
    let limit = options.rollout.max_steps.unwrap_or(spec.max_episode_steps);
    let mut obs = vec![0.0f32; spec.obs_dim];
    let mut states = Vec::new();
    for episode in 0..options.episodes {
        env.reset(options.rollout.seed + u64::from(episode), &mut obs);
        policy.episode_started();
        let first = states.len();
        let model = policy.world_model().context("the world model")?;
        // Each observation is encoded once: as the next state of one step and the state of the
        // step after it.
        let mut z = model.encode(&row(&obs)?)?;
        for step in 0..limit {
            let (unit, outcome) = policy.step(env.as_mut(), &mut obs)?;
            let model = policy.world_model().context("the world model")?;
            let next_z = model.encode(&row(&obs)?)?;
            states.push(StateRecord {
                episode,
                step,
                reward: outcome.reward,
                fell: outcome.terminated,
                ..predicted(model, (&z, &next_z), &unit)?
            });
            z = next_z;
            if outcome.terminated || outcome.truncated {
                break;
            }
        }
        // What followed each state, now that the episode has ended.
        let episode_states = &mut states[first..];
        let rewards: Vec<f64> = episode_states.iter().map(|s| s.reward).collect();
        let fell = episode_states.last().is_some_and(|s| s.fell);
        let len = episode_states.len() as u32;
        for ((s, g), t) in episode_states
            .iter_mut()
            .zip(returns_to_go(&rewards, discount))
            .zip(0..)
        {
            (s.return_to_go, s.steps_to_end, s.fell) = (g, len - 1 - t, fell);
        }
    }
    let report = ValueReport {
        states,
        discount,
        checkpoint: policy.checkpoint.clone(),
    };
    if let Some(path) = &options.csv {
        write_csv(path, &report.states)?;
    }
    Ok(report)
}

/// Every state's record, one CSV row each.
fn write_csv(path: &Path, states: &[StateRecord]) -> anyhow::Result<()> {
    let mut text = String::from(
        "episode,step,reward,reward_predicted,return_to_go,q_action,q_policy,action_gap,fall_probability,fall_probability_seen,steps_to_end,fell\n",
    );
    for s in states {
        writeln!(
            text,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            s.episode,
            s.step,
            s.reward,
            s.reward_predicted,
            s.return_to_go,
            s.q_action,
            s.q_policy,
            s.action_gap,
            s.fall_probability,
            s.fall_probability_seen,
            s.steps_to_end,
            s.fell
        )?;
    }
    std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))
}

/// Groups of states by steps before a fall: `(label, first, last)`, inclusive.
pub const BEFORE_FALL: [(&str, u32, u32); 8] = [
    ("0 (into the fall)", 0, 0),
    ("1–2", 1, 2),
    ("3–5", 3, 5),
    ("6–10", 6, 10),
    ("11–25", 11, 25),
    ("26–50", 26, 50),
    ("51–100", 51, 100),
    ("> 100", 101, u32::MAX),
];

/// Means of one group of states.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroupMeans {
    /// States in the group.
    pub states: usize,
    /// Mean G.
    pub return_to_go: f64,
    /// Mean Q̂(s, a).
    pub q_action: f64,
    /// Mean Q̂(s, π).
    pub q_policy: f64,
    /// Mean root-mean-square distance of the executed action from π's mean.
    pub action_gap: f64,
    /// Mean predicted probability that the next state ends the episode.
    pub fall_probability: f64,
    /// The same, the head on the real next state's encoding.
    pub fall_probability_seen: f64,
    /// Mean absolute error of the reward prediction.
    pub reward_error: f64,
}

/// Means over `states` (`None` when empty).
pub fn group_means<'a>(states: impl Iterator<Item = &'a StateRecord>) -> Option<GroupMeans> {
    let mut sum = [0.0f64; 7];
    let mut n = 0usize;
    for s in states {
        let values = [
            s.return_to_go,
            s.q_action,
            s.q_policy,
            s.action_gap,
            s.fall_probability,
            s.fall_probability_seen,
            (s.reward_predicted - s.reward).abs(),
        ];
        sum.iter_mut().zip(values).for_each(|(a, v)| *a += v);
        n += 1;
    }
    (n > 0).then(|| {
        let m = sum.map(|v| v / n as f64);
        GroupMeans {
            states: n,
            return_to_go: m[0],
            q_action: m[1],
            q_policy: m[2],
            action_gap: m[3],
            fall_probability: m[4],
            fall_probability_seen: m[5],
            reward_error: m[6],
        }
    })
}

/// Pearson correlation of `xs` and `ys` (NaN with fewer than two points or no spread).
pub fn pearson(xs: &[f64], ys: &[f64]) -> f64 {
    let n = xs.len() as f64;
    let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (x, y) in xs.iter().zip(ys) {
        sxy += (x - mx) * (y - my);
        sxx += (x - mx) * (x - mx);
        syy += (y - my) * (y - my);
    }
    sxy / (sxx * syy).sqrt()
}

impl ValueReport {
    /// Each episode's undiscounted return, length and whether it fell, from its states.
    pub fn episodes(&self) -> Vec<(f64, u32, bool)> {
        self.states
            .chunk_by(|a, b| a.episode == b.episode)
            .map(|ep| {
                (
                    ep.iter().map(|s| s.reward).sum(),
                    ep.len() as u32,
                    ep[0].fell,
                )
            })
            .collect()
    }

    /// The report as markdown: the episodes, a table by steps before a fall and the
    /// correlation of Q̂ with G over the states whose return is known.
    pub fn markdown(&self) -> String {
        let mut out = String::new();
        let eps: Vec<String> = self
            .episodes()
            .iter()
            .map(|(r, len, fell)| {
                format!(
                    "{r:.1} ({len} steps, {})",
                    if *fell { "fell" } else { "cut" }
                )
            })
            .collect();
        let _ = writeln!(out, "checkpoint {}", self.checkpoint.display());
        let _ = writeln!(out, "episodes: {}", eps.join(", "));
        let _ = writeln!(out, "γ = {} for the returns-to-go G\n", self.discount);
        let _ = writeln!(
            out,
            "| steps before the fall | states | G | Q̂(s, a) | Q̂ − G | Q̂(s, π) | ‖a − π‖ | p(fall next) | p(fall) at the real s' | abs(r̂ − r) |"
        );
        let _ = writeln!(out, "|---|---|---|---|---|---|---|---|---|---|");
        let mut row = |label: &str, m: GroupMeans| {
            let _ = writeln!(
                out,
                "| {label} | {} | {:.1} | {:.1} | {:+.1} | {:.1} | {:.3} | {:.3} | {:.3} | {:.3} |",
                m.states,
                m.return_to_go,
                m.q_action,
                m.q_action - m.return_to_go,
                m.q_policy,
                m.action_gap,
                m.fall_probability,
                m.fall_probability_seen,
                m.reward_error
            );
        };
        for (label, first, last) in BEFORE_FALL {
            let group = self
                .states
                .iter()
                .filter(|s| s.fell && (first..=last).contains(&s.steps_to_end));
            if let Some(m) = group_means(group) {
                row(label, m);
            }
        }
        let known = |s: &&StateRecord| !s.fell && s.return_known(self.discount);
        if let Some(m) = group_means(self.states.iter().filter(known)) {
            row(
                &format!("cut episodes (tail ≤ {} %)", TAIL_WEIGHT * 100.0),
                m,
            );
        }
        let kept: Vec<&StateRecord> = self
            .states
            .iter()
            .filter(|s| s.return_known(self.discount))
            .collect();
        if let Some(m) = group_means(kept.iter().copied()) {
            row("all of the above", m);
        }
        let q: Vec<f64> = kept.iter().map(|s| s.q_action).collect();
        let g: Vec<f64> = kept.iter().map(|s| s.return_to_go).collect();
        let _ = writeln!(
            out,
            "\ncorrelation of Q̂(s, a) with G over those {} states: {:.3}",
            kept.len(),
            pearson(&q, &g)
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn returns_to_go_discount_each_later_reward_and_stop_at_the_end() {
        let g = returns_to_go(&[1.0, 2.0, 4.0], 0.5);
        assert_eq!(g, vec![1.0 + 0.5 * 2.0 + 0.25 * 4.0, 2.0 + 0.5 * 4.0, 4.0]);
        assert!(returns_to_go(&[], 0.9).is_empty());
    }

    fn state(steps_to_end: u32, fell: bool, q: f64, g: f64) -> StateRecord {
        StateRecord {
            episode: 0,
            step: 0,
            reward: 1.0,
            reward_predicted: 0.5,
            return_to_go: g,
            q_action: q,
            q_policy: q,
            action_gap: 0.125,
            fall_probability: 0.25,
            fall_probability_seen: 0.5,
            steps_to_end,
            fell,
        }
    }

    #[test]
    fn a_cut_episode_keeps_only_states_whose_unknown_tail_is_small() {
        // 0.99^(k+1) ≤ 0.01 from k + 1 = 459 (ln 0.01 / ln 0.99 = 458.2).
        assert!(!state(457, false, 0.0, 0.0).return_known(0.99));
        assert!(state(458, false, 0.0, 0.0).return_known(0.99));
        assert!(state(0, true, 0.0, 0.0).return_known(0.99));
    }

    #[test]
    fn groups_are_means_and_the_table_groups_by_steps_before_the_fall() {
        let states = [
            state(0, true, 10.0, 1.0),
            state(1, true, 12.0, 2.0),
            state(2, true, 14.0, 4.0),
            state(10, false, 99.0, 99.0),
        ];
        let m = group_means(states[1..3].iter()).unwrap();
        assert_eq!((m.states, m.q_action, m.return_to_go), (2, 13.0, 3.0));
        assert_eq!((m.reward_error, m.action_gap), (0.5, 0.125));
        assert!(group_means(std::iter::empty()).is_none());
        let report = ValueReport {
            states: states.to_vec(),
            discount: 0.99,
            checkpoint: PathBuf::from("c"),
        };
        let md = report.markdown();
        assert!(
            md.contains("| 0 (into the fall) | 1 | 1.0 | 10.0 | +9.0 |"),
            "{md}"
        );
        assert!(md.contains("| 1–2 | 2 | 3.0 | 13.0 | +10.0 |"), "{md}");
        // The cut episode's state 10 steps before the cut has an unknown tail: left out.
        assert!(!md.contains("cut episodes"), "{md}");
        assert!(md.contains("over those 3 states"), "{md}");
    }

    #[test]
    fn pearson_is_one_for_a_line_and_minus_one_for_a_falling_one() {
        let x = [1.0, 2.0, 3.0, 4.0];
        let up: Vec<f64> = x.iter().map(|v| 3.0 * v + 1.0).collect();
        let down: Vec<f64> = x.iter().map(|v| -v).collect();
        assert!((pearson(&x, &up) - 1.0).abs() < 1e-12);
        assert!((pearson(&x, &down) + 1.0).abs() < 1e-12);
        assert!(pearson(&[1.0], &[2.0]).is_nan());
    }
}
