//! What MPPI and ARC share: each environment's warm start and noise, the exponential weights of
//! scored samples, their weighted moments, and the draw of one sample by weight.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

/// What the planner keeps per environment between plans.
#[derive(Debug, Clone)]
pub struct WarmStart {
    /// The shifted mean of the last plan, `[horizon · act_dim]` (zeros after a reset).
    pub mean: Vec<f32>,
    /// The environment's sampling noise.
    pub rng: StdRng,
}

/// What fills the last step of a warm start shifted by one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShiftTail {
    /// Zeros (TD-MPC's).
    Zero,
    /// The plan's last action again (LOOP's).
    RepeatLast,
}

impl WarmStart {
    /// A fresh warm start for an environment of `act_dim` actions, noise seeded with `seed`.
    pub fn new(horizon: usize, act_dim: usize, seed: u64) -> Self {
        Self {
            mean: vec![0.0; horizon * act_dim],
            rng: StdRng::seed_from_u64(seed),
        }
    }

    /// Forgets the last plan (its environment was reset).
    pub fn reset(&mut self) {
        self.mean.fill(0.0);
    }

    /// The next plan starts from `plan` (`[h · act_dim]`, h ≤ the warm start's horizon) shifted
    /// one step: its actions 1..h, then `tail`; zeros past that.
    pub fn shift(&mut self, plan: &[f32], act_dim: usize, tail: ShiftTail) {
        let kept = plan.len() - act_dim;
        self.mean.fill(0.0);
        self.mean[..kept].copy_from_slice(&plan[act_dim..]);
        if tail == ShiftTail::RepeatLast {
            self.mean[kept..plan.len()].copy_from_slice(&plan[kept..]);
        }
    }
}

/// A standard normal draw.
pub fn normal(rng: &mut StdRng) -> f32 {
    StandardNormal.sample(rng)
}

/// Writes into `weights` the normalised `exp(temperature · (score − max score))` of `scores`.
/// The best score weighs exp(0) = 1 before normalising, so the total is at least 1 and needs no
/// guard against 0.
pub fn exp_weights(scores: &[f32], temperature: f32, weights: &mut [f32]) {
    let best = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for (w, &s) in weights.iter_mut().zip(scores) {
        *w = (temperature * (s - best)).exp();
    }
    let total: f32 = weights.iter().sum();
    weights.iter_mut().for_each(|w| *w /= total);
}

/// The weighted mean and variance of column `column` of `rows` (row-major, `width` wide, one
/// row per weight).
pub fn weighted_moments(rows: &[f32], width: usize, weights: &[f32], column: usize) -> (f32, f32) {
    let at = |i: usize| rows[i * width + column];
    let mean: f32 = weights.iter().enumerate().map(|(i, w)| w * at(i)).sum();
    let var: f32 = weights
        .iter()
        .enumerate()
        .map(|(i, w)| w * (at(i) - mean).powi(2))
        .sum();
    (mean, var)
}

/// The index of a sample drawn by `weights` (normalised), with the environment's noise.
pub fn draw(weights: &[f32], rng: &mut StdRng) -> usize {
    let mut u: f32 = rng.random();
    weights
        .iter()
        .position(|&w| {
            u -= w;
            u <= 0.0
        })
        .unwrap_or(weights.len() - 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_favour_the_best_and_the_moments_and_draws_follow_them() {
        let mut w = [0.0; 3];
        exp_weights(&[1.0, 3.0, 2.0], 1.0, &mut w);
        let e = [(-2.0f32).exp(), 1.0, (-1.0f32).exp()];
        let total: f32 = e.iter().sum();
        for (got, want) in w.iter().zip(e) {
            assert!((got - want / total).abs() < 1e-7);
        }
        // Rows [x, 10x]: column 1's moments are 10 and 100 times column 0's.
        let rows = [0.0, 0.0, 1.0, 10.0, 2.0, 20.0];
        let (m0, v0) = weighted_moments(&rows, 2, &w, 0);
        let (m1, v1) = weighted_moments(&rows, 2, &w, 1);
        let mean: f32 = w[1] + 2.0 * w[2];
        assert!((m0 - mean).abs() < 1e-6 && (m1 - 10.0 * mean).abs() < 1e-5);
        assert!((v1 - 100.0 * v0).abs() < 1e-4 && v0 > 0.0);
        let mut rng = StdRng::seed_from_u64(3);
        let mut counts = [0usize; 3];
        for _ in 0..30_000 {
            counts[draw(&w, &mut rng)] += 1;
        }
        for (c, w) in counts.iter().zip(w) {
            assert!(
                (*c as f32 / 30_000.0 - w).abs() < 0.01,
                "{counts:?} vs {w:?}"
            );
        }
    }

    #[test]
    fn a_shifted_warm_start_drops_the_first_action_and_fills_the_tail() {
        let mut warm = WarmStart::new(4, 2, 0);
        let plan = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        warm.shift(&plan, 2, ShiftTail::Zero);
        assert_eq!(warm.mean, [3.0, 4.0, 5.0, 6.0, 0.0, 0.0, 0.0, 0.0]);
        warm.shift(&plan, 2, ShiftTail::RepeatLast);
        assert_eq!(warm.mean, [3.0, 4.0, 5.0, 6.0, 5.0, 6.0, 0.0, 0.0]);
    }
}
