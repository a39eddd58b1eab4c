//! Replay of sub-trajectories for TD-MPC: transitions are kept per stream (one actor's one
//! environment), in arrival order, and a sample is H consecutive transitions of one stream that
//! never cross an episode boundary.
//!
//! "Consecutive" is checked, not assumed: transition k+1 continues transition k only if k did not
//! end its episode (terminated or truncated) and k's next observation is exactly k+1's
//! observation. That also refuses windows across a gap (a restarted actor starts a fresh episode
//! without a final transition for the old one).
//!
//! With `end_at_terminations` (`tdmpc.windows_end_at_terminations`) a window may also end early,
//! at a terminal transition in any position; its later steps are padding, copies of the terminal
//! step with reward 0, marked invalid in the batch's `valid` mask so that no loss reads them. A
//! truncation still ends no window early: the episode goes on past it in the world, so a window
//! cut there would teach nothing a whole window elsewhere does not.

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
    /// A cached policy chose a_t (actor mode `cash`).
    pub cached: bool,
}

/// One stream's ring of transitions, column by column.
struct Stream {
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<bool>,
    cached: Vec<bool>,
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
    /// Windows may end early at a terminal transition (the rest padded and masked).
    end_at_terminations: bool,
    streams: HashMap<(u32, u32), Stream>,
    /// Keys in insertion order, so sampling is reproducible for a seed.
    order: Vec<(u32, u32)>,
}

impl SequenceReplay {
    /// An empty replay; `end_at_terminations`: windows may end early at a terminal transition.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        capacity_per_stream: usize,
        end_at_terminations: bool,
    ) -> Self {
        Self {
            obs_dim,
            act_dim,
            capacity_per_stream: capacity_per_stream.max(2),
            end_at_terminations,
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
                cached: vec![false; cap],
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
        s.cached[i] = step.cached;
        // Provisional: becomes false when the next transition does not follow on.
        s.continues[i] = !(step.terminated || step.truncated);
        if s.len < cap {
            s.len += 1;
        } else {
            s.start = (s.start + 1) % cap;
        }
    }

    /// How many of the `horizon` transitions from ring position `first` of `s` form one piece:
    /// `horizon`, fewer when the window ends early at a terminal transition (only with
    /// `end_at_terminations`), or `None` when it breaks before its end otherwise.
    fn window_len(&self, s: &Stream, first: usize, horizon: usize) -> Option<usize> {
        let cap = self.capacity_per_stream;
        for k in 0..horizon - 1 {
            let i = (first + k) % cap;
            if self.end_at_terminations && s.terminated[i] {
                return Some(k + 1);
            }
            if !s.continues[i] {
                return None;
            }
        }
        Some(horizon)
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
            if let Some(len) = self.window_len(s, first, horizon) {
                picks.push((which, first, len));
            }
        }
        // Time-major: element (t, b) of each tensor.
        let mut obs = vec![0.0f32; (horizon + 1) * batch * o];
        let mut action = vec![0.0f32; horizon * batch * a];
        let mut reward = vec![0.0f32; horizon * batch];
        let mut terminated = vec![0.0f32; horizon * batch];
        let mut valid = vec![1.0f32; horizon * batch];
        let mut cached = vec![0.0f32; horizon * batch];
        for (b, &(which, first, len)) in picks.iter().enumerate() {
            let s = &self.streams[&self.order[which]];
            for t in 0..horizon {
                // Padding past an early end repeats the terminal step: finite values that every
                // loss masks out (a NaN or infinity there would survive a multiplication by 0).
                let i = (first + t.min(len - 1)) % cap;
                let at = t * batch + b;
                obs[at * o..(at + 1) * o].copy_from_slice(if t < len {
                    &s.obs[i * o..(i + 1) * o]
                } else {
                    &s.next_obs[i * o..(i + 1) * o]
                });
                action[at * a..(at + 1) * a].copy_from_slice(&s.action[i * a..(i + 1) * a]);
                reward[at] = if t < len { s.reward[i] } else { 0.0 };
                terminated[at] = if s.terminated[i] { 1.0 } else { 0.0 };
                valid[at] = if t < len { 1.0 } else { 0.0 };
                cached[at] = if s.cached[i] { 1.0 } else { 0.0 };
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
            cached: Tensor::from_vec(cached, (horizon, batch, 1), d)?,
            valid: self
                .end_at_terminations
                .then(|| Tensor::from_vec(valid, (horizon, batch, 1), d))
                .transpose()?,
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
                    cached: t % 2 == 1,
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
        let mut replay = SequenceReplay::new(2, 1, 64, false);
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
        let cached: Vec<f32> = batch.cached.flatten_all().unwrap().to_vec1().unwrap();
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
                // The steps at odd t were marked as a cached policy's; the mark travels with them.
                let step_t = obs[(t * 256 + b) * 2 + 1] as usize;
                assert_eq!(
                    cached[t * 256 + b],
                    (step_t % 2) as f32,
                    "window {b}, t={t}"
                );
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
    fn a_window_may_end_at_a_termination_in_any_position() {
        let mut replay = SequenceReplay::new(2, 1, 64, true);
        let mut rng = StdRng::seed_from_u64(2);
        // Episodes (observations [id, t], rewards id): 5 steps to a fall, 3 cut by the time
        // limit, 2 to a fall (shorter than a window), 6 to a fall.
        episode(&mut replay, (0, 0), 1.0, 5, true);
        episode(&mut replay, (0, 0), 2.0, 3, false);
        episode(&mut replay, (0, 0), 3.0, 2, true);
        episode(&mut replay, (0, 0), 4.0, 6, true);
        let (h, n) = (3, 512);
        let batch = replay.sample(n, h, &mut rng).unwrap().unwrap();
        let values = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
        let (obs, rewards) = (values(&batch.obs), values(&batch.rewards));
        let terminated = values(&batch.terminated);
        let valid = values(batch.valid.as_ref().expect("a mask comes with early ends"));
        let lengths = [5, 3, 2, 6];
        let mut fall_positions = std::collections::HashSet::new();
        let mut ids = std::collections::HashSet::new();
        for b in 0..n {
            let (id, t0) = (obs[b * 2], obs[b * 2 + 1]);
            ids.insert(id as usize);
            let len = (0..h).take_while(|&t| valid[t * n + b] == 1.0).count();
            assert!(
                (len..h).all(|t| valid[t * n + b] == 0.0),
                "window {b}: the mask is not a prefix"
            );
            for t in 0..=len {
                let at = (t * n + b) * 2;
                assert_eq!(
                    (obs[at], obs[at + 1]),
                    (id, t0 + t as f32),
                    "window {b} leaves its episode or skips at t={t}"
                );
            }
            for t in 0..len {
                assert_eq!(rewards[t * n + b], id, "window {b} mixes episodes");
                let last_of_episode = t0 as usize + t + 1 == lengths[id as usize - 1];
                let falls = last_of_episode && id != 2.0;
                assert_eq!(terminated[t * n + b] == 1.0, falls, "window {b}, t={t}");
                if falls {
                    fall_positions.insert(t);
                }
            }
            if len < h {
                assert_eq!(
                    terminated[(len - 1) * n + b],
                    1.0,
                    "window {b} ends early without a termination"
                );
                for t in len..h {
                    assert_eq!(rewards[t * n + b], 0.0, "padding carries a reward");
                    let (at, end) = ((t + 1) * n + b, len * n + b);
                    assert_eq!(obs[at * 2..at * 2 + 2], obs[end * 2..end * 2 + 2]);
                }
            }
        }
        let mut fall_positions: Vec<_> = fall_positions.into_iter().collect();
        fall_positions.sort();
        assert_eq!(
            fall_positions,
            [0, 1, 2],
            "a fall at every position of a window"
        );
        let mut ids: Vec<_> = ids.into_iter().collect();
        ids.sort();
        assert_eq!(ids, [1, 2, 3, 4], "the 2-step episode fits a window now");
    }

    #[test]
    fn full_streams_drop_their_oldest_transitions() {
        let mut replay = SequenceReplay::new(2, 1, 8, false);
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
