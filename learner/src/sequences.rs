//! Replay of sub-trajectories for TD-MPC: transitions are kept per stream (one actor's one
//! environment), in arrival order, and a sample is H consecutive transitions of one stream that
//! never cross an episode boundary.
//!
//! "Consecutive" is checked, not assumed: transition k+1 continues transition k only if k did not
//! end its episode (terminated or truncated) and k's next observation is exactly k+1's
//! observation. That also refuses windows across a gap (a restarted actor starts a fresh episode
//! without a final transition for the old one).

use std::collections::HashMap;

use cash_model::{Device, Tensor};
use rand::rngs::StdRng;
use rand::Rng;

use crate::tdmpc::SubTrajectories;

/// One transition as the replay stores it.
#[derive(Debug, Clone, Copy)]
pub struct Step<'a> {
    /// s_t.
    pub obs: &'a [f32],
    /// a_t, normalised to [-1, 1].
    pub action: &'a [f32],
    /// r_t.
    pub reward: f32,
    /// s_{t+1}.
    pub next_obs: &'a [f32],
    /// s_{t+1} is terminal.
    pub terminated: bool,
    /// The episode was cut by the time limit at s_{t+1}.
    pub truncated: bool,
}

/// One stream's ring of transitions, column by column.
struct Stream {
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<bool>,
    /// Transition k continues into k+1 (same episode, no gap); false for the newest.
    continues: Vec<bool>,
    /// Ring position of the oldest transition, and how many are held.
    start: usize,
    len: usize,
}

/// Sub-trajectory replay over many streams; each stream keeps its newest `capacity_per_stream`
/// transitions.
pub struct SequenceReplay {
    obs_dim: usize,
    act_dim: usize,
    capacity_per_stream: usize,
    streams: HashMap<(u32, u32), Stream>,
    /// Keys in insertion order, so sampling is reproducible for a seed.
    order: Vec<(u32, u32)>,
}

impl SequenceReplay {
    /// An empty replay.
    pub fn new(obs_dim: usize, act_dim: usize, capacity_per_stream: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            capacity_per_stream: capacity_per_stream.max(2),
            streams: HashMap::new(),
            order: Vec::new(),
        }
    }

    /// Transitions held over all streams.
    pub fn len(&self) -> usize {
        self.streams.values().map(|s| s.len).sum()
    }

    /// Whether nothing is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends a transition of `stream` (actor, env index).
    pub fn push(&mut self, stream: (u32, u32), step: Step<'_>) {
        let (o, a, cap) = (self.obs_dim, self.act_dim, self.capacity_per_stream);
        let s = self.streams.entry(stream).or_insert_with(|| {
            self.order.push(stream);
            Stream {
                obs: vec![0.0; cap * o],
                action: vec![0.0; cap * a],
                reward: vec![0.0; cap],
                next_obs: vec![0.0; cap * o],
                terminated: vec![false; cap],
                continues: vec![false; cap],
                start: 0,
                len: 0,
            }
        });
        let i = (s.start + s.len) % cap;
        if s.len > 0 {
            let prev = (i + cap - 1) % cap;
            s.continues[prev] =
                s.continues[prev] && s.next_obs[prev * o..(prev + 1) * o] == *step.obs;
        }
        s.obs[i * o..(i + 1) * o].copy_from_slice(step.obs);
        s.action[i * a..(i + 1) * a].copy_from_slice(step.action);
        s.reward[i] = step.reward;
        s.next_obs[i * o..(i + 1) * o].copy_from_slice(step.next_obs);
        s.terminated[i] = step.terminated;
        // Provisional: becomes false when the next transition does not follow on.
        s.continues[i] = !(step.terminated || step.truncated);
        if s.len < cap {
            s.len += 1;
        } else {
            s.start = (s.start + 1) % cap;
        }
    }

    /// Whether `horizon` transitions from ring position `first` of `s` form one piece.
    fn window_ok(s: &Stream, first: usize, horizon: usize, cap: usize) -> bool {
        (0..horizon - 1).all(|k| s.continues[(first + k) % cap])
    }

    /// `batch` windows of `horizon` transitions, drawn uniformly over the valid starts (by
    /// rejection); `None` when fewer than one valid window exists after many tries.
    pub fn sample(
        &self,
        batch: usize,
        horizon: usize,
        rng: &mut StdRng,
    ) -> cash_model::Result<Option<SubTrajectories>> {
        let (o, a, cap) = (self.obs_dim, self.act_dim, self.capacity_per_stream);
        let starts: Vec<usize> = self
            .order
            .iter()
            .map(|k| self.streams[k].len.saturating_sub(horizon - 1))
            .collect();
        let total: usize = starts.iter().sum();
        if total == 0 || horizon == 0 {
            return Ok(None);
        }
        let mut picks = Vec::with_capacity(batch);
        let mut tries = 0;
        while picks.len() < batch {
            tries += 1;
            if tries > 100 * batch {
                return Ok(None);
            }
            let mut r = rng.random_range(0..total);
            let which = starts.iter().position(|&n| {
                if r < n {
                    true
                } else {
                    r -= n;
                    false
                }
            });
            let Some(which) = which else { continue };
            let s = &self.streams[&self.order[which]];
            let first = (s.start + r) % cap;
            if Self::window_ok(s, first, horizon, cap) {
                picks.push((which, first));
            }
        }
        // Time-major: element (t, b) of each tensor.
        let mut obs = vec![0.0f32; (horizon + 1) * batch * o];
        let mut action = vec![0.0f32; horizon * batch * a];
        let mut reward = vec![0.0f32; horizon * batch];
        let mut terminated = vec![0.0f32; horizon * batch];
        for (b, &(which, first)) in picks.iter().enumerate() {
            let s = &self.streams[&self.order[which]];
            for t in 0..horizon {
                let i = (first + t) % cap;
                let at = t * batch + b;
                obs[at * o..(at + 1) * o].copy_from_slice(&s.obs[i * o..(i + 1) * o]);
                action[at * a..(at + 1) * a].copy_from_slice(&s.action[i * a..(i + 1) * a]);
                reward[at] = s.reward[i];
                terminated[at] = if s.terminated[i] { 1.0 } else { 0.0 };
                if t == horizon - 1 {
                    let last = horizon * batch + b;
                    obs[last * o..(last + 1) * o].copy_from_slice(&s.next_obs[i * o..(i + 1) * o]);
                }
            }
        }
        let d = &Device::Cpu;
        Ok(Some(SubTrajectories {
            obs: Tensor::from_vec(obs, (horizon + 1, batch, o), d)?,
            actions: Tensor::from_vec(action, (horizon, batch, a), d)?,
            rewards: Tensor::from_vec(reward, (horizon, batch, 1), d)?,
            terminated: Tensor::from_vec(terminated, (horizon, batch, 1), d)?,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Pushes steps `ts` with observations `[obs_id, t]` and reward `reward`; `end` says how
    /// the last one ends the episode (`Some(true)` terminal, `Some(false)` truncated, `None`: it
    /// does not, as when an actor stops mid-episode).
    fn steps(
        replay: &mut SequenceReplay,
        stream: (u32, u32),
        (obs_id, reward): (f32, f32),
        ts: std::ops::Range<usize>,
        end: Option<bool>,
    ) {
        let last_t = ts.end - 1;
        for t in ts {
            let last = t == last_t;
            replay.push(
                stream,
                Step {
                    obs: &[obs_id, t as f32],
                    action: &[t as f32],
                    reward,
                    next_obs: &[obs_id, (t + 1) as f32],
                    terminated: last && end == Some(true),
                    truncated: last && end == Some(false),
                },
            );
        }
    }

    /// An episode `id` of `len` steps (observations `[id, t]`, rewards `id`).
    fn episode(
        replay: &mut SequenceReplay,
        stream: (u32, u32),
        id: f32,
        len: usize,
        terminal: bool,
    ) {
        steps(replay, stream, (id, id), 0..len, Some(terminal));
    }

    #[test]
    fn windows_never_cross_an_episode_boundary_or_a_gap() {
        let mut replay = SequenceReplay::new(2, 1, 64);
        let mut rng = StdRng::seed_from_u64(0);
        let id_of = |reward: f32| reward as i32;
        // Short episodes (3 and 2 steps) around longer ones, on two streams, and a gap: episode 7
        // stops without a final transition (as when an actor restarts) and episode 8 follows.
        episode(&mut replay, (0, 0), 1.0, 5, true);
        episode(&mut replay, (0, 0), 2.0, 3, false);
        episode(&mut replay, (1, 0), 3.0, 2, true);
        episode(&mut replay, (1, 0), 4.0, 9, false);
        steps(&mut replay, (0, 0), (7.0, 7.0), 0..4, None);
        episode(&mut replay, (0, 0), 8.0, 6, true);
        // Episode 6 ends (truncated) where episode 9 starts: the same observation [5, 3], so only
        // the flag separates them (9's rewards say which episode a step is from).
        episode(&mut replay, (1, 0), 5.0, 3, false);
        steps(&mut replay, (1, 0), (5.0, 9.0), 3..7, None);
        let h = 3;
        let batch = replay.sample(256, h, &mut rng).unwrap().unwrap();
        let obs: Vec<f32> = batch.obs.flatten_all().unwrap().to_vec1().unwrap();
        let rewards: Vec<f32> = batch.rewards.flatten_all().unwrap().to_vec1().unwrap();
        let terminated: Vec<f32> = batch.terminated.flatten_all().unwrap().to_vec1().unwrap();
        let mut seen = std::collections::HashSet::new();
        for b in 0..256 {
            let id = obs[b * 2];
            seen.insert(id_of(rewards[b]));
            for t in 0..=h {
                let at = (t * 256 + b) * 2;
                assert_eq!(obs[at], id, "window {b} leaves its episode at t={t}");
                assert_eq!(
                    obs[at + 1],
                    obs[b * 2 + 1] + t as f32,
                    "window {b} skips at t={t}"
                );
            }
            for t in 0..h {
                assert_eq!(
                    rewards[t * 256 + b],
                    rewards[b],
                    "window {b} mixes episodes"
                );
                // Only the last transition of a window may end its episode.
                if t + 1 < h {
                    assert_eq!(terminated[t * 256 + b], 0.0);
                }
            }
        }
        // Episode 3 (2 steps) cannot hold a window of 3; the others all appear.
        let mut seen: Vec<_> = seen.into_iter().collect();
        seen.sort();
        assert_eq!(seen, [1, 2, 4, 5, 7, 8, 9]);
        assert!(
            replay.sample(4, 10, &mut rng).unwrap().is_none(),
            "no 10-step window exists"
        );
    }

    #[test]
    fn full_streams_drop_their_oldest_transitions() {
        let mut replay = SequenceReplay::new(2, 1, 8);
        episode(&mut replay, (0, 0), 1.0, 20, true);
        assert_eq!(replay.len(), 8);
        let mut rng = StdRng::seed_from_u64(1);
        let batch = replay.sample(64, 2, &mut rng).unwrap().unwrap();
        let obs: Vec<f32> = batch
            .obs
            .get(0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(
            obs.chunks(2).all(|s| s[1] >= 12.0),
            "only the newest 8 of 20 remain"
        );
    }
}
