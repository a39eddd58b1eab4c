//! A ring-buffer replay of transitions, stored column by column so a sampled batch is gathered
//! into contiguous buffers and handed to candle in one copy per column.

use cash_model::{Device, Tensor};
use rand::rngs::StdRng;
use rand::Rng;

/// A sampled batch, as `[batch, ·]` tensors.
pub struct Batch {
    /// Observations.
    pub obs: Tensor,
    /// Actions, normalised to [-1, 1].
    pub action: Tensor,
    /// Rewards `[batch, 1]`.
    pub reward: Tensor,
    /// Next observations.
    pub next_obs: Tensor,
    /// `1 − terminated` `[batch, 1]`: zero where the episode truly ended (not on truncation).
    pub not_done: Tensor,
}

/// Transitions kept for off-policy learning; the oldest is overwritten when full.
pub struct Replay {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    not_done: Vec<f32>,
}

impl Replay {
    /// An empty replay of `capacity` transitions.
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            capacity,
            len: 0,
            next: 0,
            obs: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            next_obs: Vec::new(),
            not_done: Vec::new(),
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether no transition is held.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Adds one transition (action already normalised).
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminated: bool,
    ) {
        let (o, a, i) = (self.obs_dim, self.act_dim, self.next);
        if self.len < self.capacity {
            self.obs.extend_from_slice(obs);
            self.action.extend_from_slice(action);
            self.reward.push(reward);
            self.next_obs.extend_from_slice(next_obs);
            self.not_done.push(if terminated { 0.0 } else { 1.0 });
            self.len += 1;
        } else {
            self.obs[i * o..(i + 1) * o].copy_from_slice(obs);
            self.action[i * a..(i + 1) * a].copy_from_slice(action);
            self.reward[i] = reward;
            self.next_obs[i * o..(i + 1) * o].copy_from_slice(next_obs);
            self.not_done[i] = if terminated { 0.0 } else { 1.0 };
        }
        self.next = (self.next + 1) % self.capacity;
    }

    /// Every transition held, column by column (row `i` of each is one transition; the order
    /// is the ring's, not time's): observations, actions, rewards, next observations.
    pub fn columns(&self) -> (&[f32], &[f32], &[f32], &[f32]) {
        (&self.obs, &self.action, &self.reward, &self.next_obs)
    }

    /// `n` transitions drawn uniformly with replacement.
    pub fn sample(&self, n: usize, rng: &mut StdRng) -> cash_model::Result<Batch> {
        assert!(self.len > 0, "sampling from an empty replay");
        let (o, a) = (self.obs_dim, self.act_dim);
        let mut obs = Vec::with_capacity(n * o);
        let mut action = Vec::with_capacity(n * a);
        let mut reward = Vec::with_capacity(n);
        let mut next_obs = Vec::with_capacity(n * o);
        let mut not_done = Vec::with_capacity(n);
        for _ in 0..n {
            let i = rng.random_range(0..self.len);
            obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            action.extend_from_slice(&self.action[i * a..(i + 1) * a]);
            reward.push(self.reward[i]);
            next_obs.extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            not_done.push(self.not_done[i]);
        }
        let d = &Device::Cpu;
        Ok(Batch {
            obs: Tensor::from_vec(obs, (n, o), d)?,
            action: Tensor::from_vec(action, (n, a), d)?,
            reward: Tensor::from_vec(reward, (n, 1), d)?,
            next_obs: Tensor::from_vec(next_obs, (n, o), d)?,
            not_done: Tensor::from_vec(not_done, (n, 1), d)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ring_overwrites_the_oldest() {
        let mut r = Replay::new(1, 1, 3);
        for i in 0..5 {
            r.push(&[i as f32], &[0.0], i as f32, &[0.0], i == 4);
        }
        assert_eq!(r.len(), 3);
        let mut rng = StdRng::seed_from_u64(0);
        let b = r.sample(64, &mut rng).unwrap();
        let rewards = b.reward.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(
            rewards.iter().all(|&x| (2.0..=4.0).contains(&x)),
            "{rewards:?}"
        );
        let nd = b.not_done.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (r, d) in rewards.iter().zip(nd) {
            assert_eq!(d, if *r == 4.0 { 0.0 } else { 1.0 });
        }
    }
}
