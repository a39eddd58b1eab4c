//! TD-MPC's planner as one batched function: MPPI over a learned latent model for B environments
//! at once.
//!
//! For each environment: encode s to z; roll `policy_trajectories` action sequences out with π;
//! then `iterations` times sample `samples` sequences around the mean (clamped to [-1, 1]), score
//! every sequence by `Σ γ^t R(z_t, a_t) + γ^H·Q(z_H, π(z_H))` (Q: the mean of two of the ensemble,
//! less `q_pessimism` times half their gap, at π's mean action),
//! keep the `elites` best, and move the mean and std to their exp(temperature·(score − max))-
//! weighted moments (std clamped to [min_std, max_std]). The executed action is an elite's first
//! action drawn by weight (plus std noise when exploring); the mean, shifted one step, warm-starts
//! the next plan.
//!
//! All environments' samples go through the networks as one `[B·(N+P), ·]` batch. Sampling noise
//! comes from each environment's own generator, so a plan does not depend on which other
//! environments share its batch (tests/mppi.rs checks it).

use cash_model::tdmpc::WorldModel;
use cash_model::{Device, Tensor};
use cash_proto::config::PlannerConfig;
use rand::rngs::StdRng;
use rand::seq::index::sample;

use crate::sampling::{draw, exp_weights, normal, weighted_moments, ShiftTail, WarmStart};

/// One plan's settings that change over a run (TD-MPC's horizon and std schedules).
#[derive(Debug, Clone, Copy)]
pub struct PlanStep {
    /// Horizon H of this plan.
    pub horizon: usize,
    /// Lower bound of the sampling std for this plan.
    pub min_std: f64,
    /// Discount γ.
    pub discount: f64,
    /// Add the final std as exploration noise to the executed action.
    pub explore: bool,
}

/// `[rows, cols]` tensor from a row-major vector.
fn tensor(v: Vec<f32>, rows: usize, cols: usize) -> cash_model::Result<Tensor> {
    Ok(Tensor::from_vec(v, (rows, cols), &Device::Cpu)?)
}

fn rows(t: &Tensor) -> cash_model::Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1()?)
}

/// Plans for every environment of `obs` (`[B, obs_dim]`), updating `warm` (one per environment),
/// and returns the actions `[B · act_dim]` in [-1, 1] and the final means `[B · H · act_dim]`.
/// `q_pair` draws the two Qs of the value estimate.
pub fn plan(
    model: &WorldModel,
    obs: &Tensor,
    warm: &mut [WarmStart],
    config: &PlannerConfig,
    step: PlanStep,
    q_pair: &mut StdRng,
) -> cash_model::Result<(Vec<f32>, Vec<f32>)> {
    let pair = draw_q_pair(model, q_pair);
    plan_with_pair(model, obs, warm, config, step, pair)
}

/// The two of the ensemble's Qs that a plan's value estimate averages (TD-MPC2 draws them
/// anew for each plan).
pub fn draw_q_pair(model: &WorldModel, q_pair: &mut StdRng) -> [usize; 2] {
    let pair = sample(q_pair, model.shape.config.num_q, 2);
    [pair.index(0), pair.index(1)]
}

/// [`plan`] with the value estimate's two Qs given (`pair`): the batch's environments may then
/// be planned in shares, each share's plans those of the whole batch.
pub fn plan_with_pair(
    model: &WorldModel,
    obs: &Tensor,
    warm: &mut [WarmStart],
    config: &PlannerConfig,
    step: PlanStep,
    pair: [usize; 2],
) -> cash_model::Result<(Vec<f32>, Vec<f32>)> {
    let b = warm.len();
    let a = model.shape.act_dim;
    let h = step.horizon;
    let (n, p) = (config.samples, config.policy_trajectories);
    let per_env = n + p;
    let latent = model.encode(obs)?;
    let latent_dim = latent.dims()[1];
    // Every env's latent repeated for its N + P sequences: rows [env·(N+P) + k].
    let z0 = latent
        .unsqueeze(1)?
        .broadcast_as((b, per_env, latent_dim))?
        .reshape((b * per_env, latent_dim))?;

    // Policy-guided sequences (the same for every iteration).
    let mut pi_actions = vec![0.0f32; h * b * p * a];
    if p > 0 {
        let mut z = latent
            .unsqueeze(1)?
            .broadcast_as((b, p, latent_dim))?
            .reshape((b * p, latent_dim))?;
        for t in 0..h {
            let noise: Vec<f32> = warm
                .iter_mut()
                .flat_map(|w| (0..p * a).map(|_| normal(&mut w.rng)).collect::<Vec<_>>())
                .collect();
            let act = model.pi(&z, &tensor(noise, b * p, a)?)?.action;
            pi_actions[t * b * p * a..(t + 1) * b * p * a].copy_from_slice(&rows(&act)?);
            if t + 1 < h {
                z = model.next(&z, &act)?;
            }
        }
    }

    let mut mean: Vec<f32> = warm.iter().flat_map(|w| w.mean[..h * a].to_vec()).collect();
    let mut std = vec![config.max_std as f32; b * h * a];
    // actions[t][env·(N+P) + k][j]
    let mut actions = vec![0.0f32; h * b * per_env * a];
    let mut elite_actions = vec![0.0f32; b * config.elites * h * a];
    let mut weights = vec![0.0f32; b * config.elites];
    let mut elite_scores = vec![0.0f32; config.elites];
    for _ in 0..config.iterations {
        for (e, w) in warm.iter_mut().enumerate() {
            for t in 0..h {
                let row = |k: usize| ((t * b + e) * per_env + k) * a;
                for k in 0..p {
                    let from = ((t * b + e) * p + k) * a;
                    let at = row(k);
                    actions[at..at + a].copy_from_slice(&pi_actions[from..from + a]);
                }
                for k in p..per_env {
                    let at = row(k);
                    for j in 0..a {
                        let m = (e * h + t) * a + j;
                        actions[at + j] = (mean[m] + std[m] * normal(&mut w.rng)).clamp(-1.0, 1.0);
                    }
                }
            }
        }
        let scoring = Scoring {
            discount: step.discount,
            q_pessimism: config.q_pessimism,
            prior_coef: config.prior_coef,
        };
        let value = estimate_value(model, &z0, &actions, h, scoring, pair)?;
        // Elites and their weights, per environment.
        for e in 0..b {
            let scores = &value[e * per_env..(e + 1) * per_env];
            let mut order: Vec<usize> = (0..per_env).collect();
            order.sort_by(|&x, &y| scores[y].total_cmp(&scores[x]));
            let elite = &order[..config.elites];
            for (s, &k) in elite_scores.iter_mut().zip(elite) {
                *s = scores[k];
            }
            let w = &mut weights[e * config.elites..(e + 1) * config.elites];
            exp_weights(&elite_scores, config.temperature as f32, w);
            for (i, &k) in elite.iter().enumerate() {
                for t in 0..h {
                    let from = ((t * b + e) * per_env + k) * a;
                    let to = ((e * config.elites + i) * h + t) * a;
                    elite_actions[to..to + a].copy_from_slice(&actions[from..from + a]);
                }
            }
            let rows = &elite_actions[e * config.elites * h * a..(e + 1) * config.elites * h * a];
            for m in 0..h * a {
                let (mu, var) = weighted_moments(rows, h * a, w, m);
                mean[e * h * a + m] = mu;
                std[e * h * a + m] = var.sqrt().clamp(step.min_std as f32, config.max_std as f32);
            }
        }
    }

    // The executed action: an elite drawn by weight, its first action (+ std noise).
    let mut chosen = vec![0.0f32; b * a];
    for (e, warm_e) in warm.iter_mut().enumerate() {
        let i = draw(
            &weights[e * config.elites..(e + 1) * config.elites],
            &mut warm_e.rng,
        );
        for j in 0..a {
            let first = elite_actions[((e * config.elites + i) * h) * a + j];
            let noise = if step.explore {
                std[(e * h) * a + j] * normal(&mut warm_e.rng)
            } else {
                0.0
            };
            chosen[e * a + j] = (first + noise).clamp(-1.0, 1.0);
        }
        // Warm start: the mean shifted one step, zero at the end.
        warm_e.shift(&mean[e * h * a..(e + 1) * h * a], a, ShiftTail::Zero);
    }
    Ok((chosen, mean))
}

/// Rows of [`estimate_value`] that go through the networks together: a layer's activations for
/// this many rows (1 024 × 512 floats, 2 MiB) stay in cache between the ops of a layer, while a
/// 16-environment batch at once (8 576 rows, 17 MiB per activation) made every op a trip to
/// memory (paper preset, 16 environments: 1.55 → 1.94 env plans/s, `deploy/cash bench planner`).
const VALUE_ROWS: usize = 1024;

/// How [`estimate_value`] scores a sequence, beside the model: γ and the two `[planner]` terms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scoring {
    /// Discount γ.
    pub discount: f64,
    /// κ, `planner.q_pessimism`.
    pub q_pessimism: f64,
    /// λ, `planner.prior_coef`.
    pub prior_coef: f64,
}

impl Scoring {
    /// TD-MPC2's score at discount `discount`: κ = λ = 0.
    pub fn tdmpc2(discount: f64) -> Self {
        Self {
            discount,
            q_pessimism: 0.0,
            prior_coef: 0.0,
        }
    }
}

/// `Σ_t γ^t (R(z_t, a_t) − λ·mean_j (a_t − π̄(z_t))_j²) + γ^H · (½(Q_i + Q_j) − κ·½|Q_i − Q_j|)(z_H,
/// π̄(z_H))` for every row of `z0` (π̄: π's mean), actions `[H][rows][act]`, in chunks of
/// [`VALUE_ROWS`] rows; κ = λ = 0 is TD-MPC2's score ([`Scoring`]). In episodic mode, as TD-MPC2
/// plans, a row whose latent the termination head calls terminal (logit > 0) adds no reward,
/// penalty or value after it: a 0/1 mask multiplies every later term, so no row takes a branch
/// of its own.
pub fn estimate_value(
    model: &WorldModel,
    z0: &Tensor,
    actions: &[f32],
    horizon: usize,
    scoring: Scoring,
    pair: [usize; 2],
) -> cash_model::Result<Vec<f32>> {
    let Scoring {
        discount,
        q_pessimism: pessimism,
        prior_coef,
    } = scoring;
    let n = z0.dims()[0];
    let a = model.shape.act_dim;
    let two_hot = model.two_hot();
    let mut out = Vec::with_capacity(n);
    for start in (0..n).step_by(VALUE_ROWS) {
        let len = VALUE_ROWS.min(n - start);
        let mut z = z0.narrow(0, start, len)?;
        let mut total = Tensor::zeros((len, 1), cash_model::DType::F32, &Device::Cpu)?;
        let mut weight = 1.0;
        // 1 while a row's trajectory has not terminated (episodic mode only).
        let mut alive: Option<Tensor> = None;
        let masked = |x: Tensor, alive: &Option<Tensor>| match alive {
            Some(m) => x * m,
            None => Ok(x),
        };
        for t in 0..horizon {
            let rows_t = &actions[(t * n + start) * a..(t * n + start + len) * a];
            let act = tensor(rows_t.to_vec(), len, a)?;
            let mut reward = two_hot.decode(&model.reward_logits(&z, &act)?)?;
            if prior_coef > 0.0 {
                let apart = (&act - model.pi_mean(&z)?)?.sqr()?.mean_keepdim(1)?;
                reward = (reward - (apart * prior_coef)?)?;
            }
            total = (total + (masked(reward, &alive)? * weight)?)?;
            z = model.next(&z, &act)?;
            if let Some(logit) = model.termination_logit(&z)? {
                let goes_on = logit.le(0.0)?.to_dtype(cash_model::DType::F32)?;
                alive = Some(masked(goes_on, &alive)?);
            }
            weight *= discount;
        }
        let zeros = Tensor::zeros((len, a), cash_model::DType::F32, &Device::Cpu)?;
        let pi = model.pi(&z, &zeros)?.action;
        let [q1, q2] = model.q_values(&z, &pi, false, pair)?;
        let gap = (&q1 - &q2)?.abs()?;
        let q = ((q1 + q2)? * 0.5)?;
        let q = match pessimism {
            0.0 => q,
            k => (q - (gap * (0.5 * k))?)?,
        };
        let q = masked(q, &alive)?;
        out.extend(rows(&(total + (q * weight)?)?)?);
    }
    Ok(out)
}
