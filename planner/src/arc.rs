//! LOOP's planner as one batched function: Actor-Regularized Control (Sikchi et al., 2021) over
//! the learned dynamics ensemble, for B environments at once.
//!
//! For each environment: the last plan, shifted one step (its last action repeated), is the
//! mean; the variance starts at `init_std²`. SAC's actor proposes `actor_trajectories` sequences
//! (its mean action, stepped through a randomly chosen elite member), fixed for the whole plan.
//! Then `iterations` times: `population` sequences are drawn from a normal around the mean,
//! truncated at ± `truncation` std and narrowed so that ±2 std stay within [-1, 1]; every
//! sequence (the actor's included) is repeated for `particles` particles and propagated through
//! every elite member, each step sampled from the member's Gaussian; its return is
//! `Σ_{t<H−1} γ^t r_t + γ^{H−1}·Q₁(s_{H−1}, a_{H−1})`, rewards and value counted only while no
//! imagined state was terminal, averaged over elites and particles. The weights
//! `exp(κ·(R − max R))` move the mean to the weighted mean and the variance to
//! `α·var + (1 − α)·weighted variance`. The executed action is the first of a sequence drawn by
//! weight when exploring (it becomes the next warm start, as in LOOP), the mean's otherwise.
//!
//! Two choices differ from LOOP's code and are said here: the rewards are discounted by γ
//! (LOOP's sums them undiscounted before adding the discounted-sum Q; with H = 3 the two differ
//! by γ² ≈ 0.98 on the first rewards), and the model is stepped H − 1 times (LOOP steps it H
//! times and uses the last state only for its termination mask, which the Q at step H − 1
//! already accounts for).
//!
//! Sampling noise comes from each environment's own generator, so a plan does not depend on
//! which other environments share its batch (tests/arc.rs checks it).

use cash_model::ensemble::FrozenEnsemble;
use cash_model::loop_sac::FrozenLoop;
use cash_proto::config::LoopConfig;
use rand::rngs::StdRng;
use rand::Rng;

use crate::sampling::{draw, exp_weights, normal, weighted_moments, ShiftTail, WarmStart};

/// One plan's settings besides `[loop]`.
#[derive(Debug, Clone, Copy)]
pub struct ArcStep {
    /// Discount γ of the rewards and the terminal value.
    pub discount: f64,
    /// Draw the executed sequence by weight and add `exploration_noise` (training); the
    /// weighted mean otherwise (evaluation).
    pub explore: bool,
    /// The task's rule for terminal observations (imagined states past one earn nothing).
    pub terminal: Option<fn(&[f32]) -> bool>,
}

/// A standard normal draw truncated to [−bound, bound] (by rejection: at bound 2, 95 % of draws
/// are kept).
fn truncated_normal(rng: &mut StdRng, bound: f32) -> f32 {
    loop {
        let x = normal(rng);
        if x.abs() <= bound {
            return x;
        }
    }
}

/// The plan of every environment, `[B · act_dim]` actions in [-1, 1], and the sequences the
/// plans chose, `[B · H · act_dim]` (the weighted means, or the drawn sequences when exploring).
pub struct ArcPlan {
    /// First actions, one row per environment.
    pub actions: Vec<f32>,
    /// The chosen sequences, one `H · act_dim` row per environment.
    pub sequences: Vec<f32>,
}

/// Plans for every environment of `obs` (`[B · obs_dim]` row-major) with `nets` (the plain
/// copies of LOOP's networks, `LoopNetworks::frozen`), updating `warm` (one per environment,
/// its mean `H · act_dim`).
pub fn plan(
    nets: &FrozenLoop,
    obs: &[f32],
    warm: &mut [WarmStart],
    config: &LoopConfig,
    step: ArcStep,
) -> ArcPlan {
    let b = warm.len();
    let (o, a, h) = (nets.obs_dim(), nets.act_dim(), config.horizon);
    let ha = h * a;
    let (n, pa) = (config.population, config.actor_trajectories);
    let per_env = n + pa;
    let elites = &nets.elites;

    // 1. The prior's actor sequences: π's mean action, stepped through a random elite.
    let mut actor_seqs = vec![0.0f32; b * pa * ha];
    if pa > 0 {
        let mut s: Vec<f32> = obs.chunks_exact(o).flat_map(|row| row.repeat(pa)).collect();
        for t in 0..h {
            let act = nets.policy.mean_action(&s);
            for (row, chunk) in act.chunks_exact(a).enumerate() {
                let at = row * ha + t * a;
                actor_seqs[at..at + a].copy_from_slice(chunk);
            }
            if t + 1 < h {
                let members: Vec<usize> = (0..b * pa)
                    .map(|row| elites[warm[row / pa].rng.random_range(0..elites.len())])
                    .collect();
                s = step_members(&nets.ensemble, &s, &act, elites, |r| members[r], warm, pa).1;
            }
        }
    }

    // 2. Iterations over sampled sequences.
    let mut mean: Vec<f32> = warm.iter().flat_map(|w| w.mean[..ha].to_vec()).collect();
    let mut var = vec![(config.init_std * config.init_std) as f32; b * ha];
    let mut seqs = vec![0.0f32; b * per_env * ha];
    let mut weights = vec![0.0f32; b * per_env];
    let bound = config.truncation as f32;
    for _ in 0..config.iterations {
        for (e, w) in warm.iter_mut().enumerate() {
            for i in 0..n {
                for j in 0..ha {
                    let m = mean[e * ha + j];
                    // Narrowed so that ±2 std of the normal stay within the bounds.
                    let room = ((m + 1.0) / 2.0).min((1.0 - m) / 2.0).max(0.0);
                    let v = var[e * ha + j].min(room * room);
                    let x = m + v.sqrt() * truncated_normal(&mut w.rng, bound);
                    seqs[(e * per_env + i) * ha + j] = x.clamp(-1.0, 1.0);
                }
            }
            for i in 0..pa {
                let to = (e * per_env + n + i) * ha;
                let from = (e * pa + i) * ha;
                seqs[to..to + ha].copy_from_slice(&actor_seqs[from..from + ha]);
            }
        }
        let returns = sequence_returns(nets, obs, &seqs, warm, config, step);
        for e in 0..b {
            let w = &mut weights[e * per_env..(e + 1) * per_env];
            exp_weights(
                &returns[e * per_env..(e + 1) * per_env],
                config.kappa as f32,
                w,
            );
            let rows = &seqs[e * per_env * ha..(e + 1) * per_env * ha];
            for j in 0..ha {
                let (mu, new_var) = weighted_moments(rows, ha, w, j);
                mean[e * ha + j] = mu;
                let alpha = config.var_smoothing as f32;
                var[e * ha + j] = alpha * var[e * ha + j] + (1.0 - alpha) * new_var;
            }
        }
    }

    // 3. The executed sequence, its first action, and the next warm start.
    let mut actions = vec![0.0f32; b * a];
    let mut sequences = vec![0.0f32; b * ha];
    for (e, w) in warm.iter_mut().enumerate() {
        let chosen: Vec<f32> = if step.explore {
            let i = draw(&weights[e * per_env..(e + 1) * per_env], &mut w.rng);
            seqs[(e * per_env + i) * ha..(e * per_env + i + 1) * ha].to_vec()
        } else {
            mean[e * ha..(e + 1) * ha].to_vec()
        };
        for j in 0..a {
            let noise = if step.explore && config.exploration_noise > 0.0 {
                config.exploration_noise as f32 * normal(&mut w.rng)
            } else {
                0.0
            };
            actions[e * a + j] = (chosen[j] + noise).clamp(-1.0, 1.0);
        }
        // Warm start: shifted one step, the last action repeated (LOOP's shift).
        w.shift(&chosen, a, ShiftTail::RepeatLast);
        sequences[e * ha..(e + 1) * ha].copy_from_slice(&chosen);
    }
    ArcPlan { actions, sequences }
}

/// One sampled model step for every row: row `r` of `obs`/`act` goes through member
/// `member_of(r)` (one of `members`), with noise from the generator of its environment
/// (`r / rows_per_env`). Returns the rewards and the next observations (`[rows · obs]`).
fn step_members(
    ensemble: &FrozenEnsemble,
    obs: &[f32],
    act: &[f32],
    members: &[usize],
    member_of: impl Fn(usize) -> usize,
    warm: &mut [WarmStart],
    rows_per_env: usize,
) -> (Vec<f32>, Vec<f32>) {
    let o = ensemble.obs_dim();
    let rows = obs.len() / o;
    let width = o + 1;
    let mut reward = vec![0.0f32; rows];
    let mut next = vec![0.0f32; rows * o];
    let (mut mean, mut std) = (Vec::new(), Vec::new());
    for &m in members {
        ensemble.predict(m, obs, act, rows, &mut mean, &mut std);
        for r in (0..rows).filter(|&r| member_of(r) == m) {
            let rng = &mut warm[r / rows_per_env].rng;
            let (mu, sd) = (
                &mean[r * width..(r + 1) * width],
                &std[r * width..(r + 1) * width],
            );
            reward[r] = mu[0] + sd[0] * normal(rng);
            for (j, x) in next[r * o..(r + 1) * o].iter_mut().enumerate() {
                *x = mu[j + 1] + sd[j + 1] * normal(rng);
            }
        }
    }
    (reward, next)
}

/// The return of every sequence of `seqs` (`[B · per_env · H · act]`), averaged over the elite
/// members and the particles.
fn sequence_returns(
    nets: &FrozenLoop,
    obs: &[f32],
    seqs: &[f32],
    warm: &mut [WarmStart],
    config: &LoopConfig,
    step: ArcStep,
) -> Vec<f32> {
    let (o, a, h, k) = (
        nets.obs_dim(),
        nets.act_dim(),
        config.horizon,
        config.particles,
    );
    let (elites, ha) = (&nets.elites, h * a);
    let b = warm.len();
    let sequences = seqs.len() / ha;
    let per_env = sequences / b;
    // Rows: [sequence · particles + particle], each environment's rows contiguous.
    let rows = sequences * k;
    let mut start = Vec::with_capacity(rows * o);
    for r in 0..rows {
        let e = r / (per_env * k);
        start.extend_from_slice(&obs[e * o..(e + 1) * o]);
    }
    let action_at = |t: usize| -> Vec<f32> {
        let mut out = Vec::with_capacity(rows * a);
        for r in 0..rows {
            let at = (r / k) * ha + t * a;
            out.extend_from_slice(&seqs[at..at + a]);
        }
        out
    };
    let mut total = vec![0.0f32; rows];
    let mut final_states = Vec::with_capacity(elites.len() * rows * o);
    let mut final_alive = Vec::with_capacity(elites.len() * rows);
    for &m in elites {
        let mut s = start.clone();
        let mut alive = vec![true; rows];
        let mut weight = 1.0f32;
        for t in 0..h - 1 {
            let (reward, next) = step_members(
                &nets.ensemble,
                &s,
                &action_at(t),
                &[m],
                |_| m,
                warm,
                per_env * k,
            );
            for r in 0..rows {
                if alive[r] {
                    total[r] += weight * reward[r];
                    if let Some(terminal) = step.terminal {
                        alive[r] = !terminal(&next[r * o..(r + 1) * o]);
                    }
                }
            }
            s = next;
            weight *= step.discount as f32;
        }
        final_states.extend(s);
        final_alive.extend(alive);
    }
    // Terminal values for every elite's final states in one batch.
    let e_rows = elites.len() * rows;
    let last = action_at(h - 1).repeat(elites.len());
    let mut input = Vec::with_capacity(e_rows * (o + a));
    for (s, u) in final_states.chunks_exact(o).zip(last.chunks_exact(a)) {
        input.extend_from_slice(s);
        input.extend_from_slice(u);
    }
    let q = nets.q1.forward(&input);
    let value_weight = (step.discount as f32).powi(h as i32 - 1);
    for (i, (&q, &alive)) in q.iter().zip(&final_alive).enumerate() {
        if alive {
            total[i % rows] += value_weight * q;
        }
    }
    let samples = (elites.len() * k) as f32;
    total
        .chunks_exact(k)
        .map(|particles| particles.iter().sum::<f32>() / samples)
        .collect()
}
