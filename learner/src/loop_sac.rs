//! LOOP (Sikchi et al., 2021), the learner's half, read top to bottom: SAC updates on the
//! replay as usual, and every `loop.retrain_every` env steps the dynamics ensemble is retrained
//! on the whole replay by Gaussian negative log-likelihood, with a holdout that stops the
//! training and ranks the members (the elites plan). The planner's half, ARC, is in the planner
//! crate; what both share is published as one flat layout (`cash_model::loop_sac`).

use cash_model::adam::Adam;
use cash_model::checkpoint::Checkpoint;
use cash_model::ensemble::{standardise, DynamicsEnsemble, EnsembleShape};
use cash_model::flat::{self, FlatLayout};
use cash_model::loop_sac::published;
use cash_model::sac::SacShape;
use cash_model::{Device, Tensor};
use cash_proto::config::{LoopConfig, SacConfig};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;

use crate::replay::Replay;
use crate::sac::{Sac, UpdateStats};

/// Rows of the holdout that go through a member at once.
const HOLDOUT_ROWS: usize = 4096;

/// What one retraining of the ensemble did.
#[derive(Debug, Clone, PartialEq)]
pub struct FitReport {
    /// Transitions trained on.
    pub train: usize,
    /// Transitions held out.
    pub holdout: usize,
    /// Epochs run.
    pub epochs: usize,
    /// Each member's holdout mean squared error (standardised targets) before the first epoch.
    pub holdout_before: Vec<f32>,
    /// Each member's holdout mean squared error at the end: that of the epoch whose weights it
    /// keeps ([`Self::best_epoch`]).
    pub holdout_after: Vec<f32>,
    /// The epoch (1-based) whose weights each member keeps: its last epoch that improved its
    /// holdout error by more than `min_improvement` (relative), as MBPO's and LOOP's
    /// ensembles keep their best snapshot.
    pub best_epoch: Vec<usize>,
    /// The rows of the data held out (indices into the transitions).
    pub held_out: Vec<usize>,
    /// The elites chosen, best first.
    pub elites: Vec<usize>,
}

/// Inputs `[s, a]` and targets `[r, s′ − s]` of every transition in `replay`, row-major.
pub fn model_data(replay: &Replay, obs_dim: usize, act_dim: usize) -> (Vec<f32>, Vec<f32>) {
    let (obs, action, reward, next_obs) = replay.columns();
    let n = reward.len();
    let mut inputs = Vec::with_capacity(n * (obs_dim + act_dim));
    let mut targets = Vec::with_capacity(n * (1 + obs_dim));
    for i in 0..n {
        let s = &obs[i * obs_dim..(i + 1) * obs_dim];
        inputs.extend_from_slice(s);
        inputs.extend_from_slice(&action[i * act_dim..(i + 1) * act_dim]);
        targets.push(reward[i]);
        let next = &next_obs[i * obs_dim..(i + 1) * obs_dim];
        targets.extend(next.iter().zip(s).map(|(n, s)| n - s));
    }
    (inputs, targets)
}

/// Rows `idx` of row-major `data` (`cols` wide) as a `[idx.len(), cols]` tensor.
fn gather(data: &[f32], cols: usize, idx: &[usize]) -> cash_model::Result<Tensor> {
    let mut out = Vec::with_capacity(idx.len() * cols);
    for &i in idx {
        out.extend_from_slice(&data[i * cols..(i + 1) * cols]);
    }
    Ok(Tensor::from_vec(out, (idx.len(), cols), &Device::Cpu)?)
}

/// Each member's mean squared error on the holdout rows.
fn holdout_errors(
    ensemble: &DynamicsEnsemble,
    x: &[f32],
    y: &[f32],
    rows: usize,
) -> cash_model::Result<Vec<f32>> {
    let (i, o) = (ensemble.shape.in_dim(), ensemble.shape.out_dim());
    let mut sums = vec![0.0f64; ensemble.members()];
    for start in (0..rows).step_by(HOLDOUT_ROWS) {
        let len = HOLDOUT_ROWS.min(rows - start);
        let xt = Tensor::from_slice(&x[start * i..(start + len) * i], (len, i), &Device::Cpu)?;
        let yt = Tensor::from_slice(&y[start * o..(start + len) * o], (len, o), &Device::Cpu)?;
        for (e, sum) in sums.iter_mut().enumerate() {
            *sum += f64::from(ensemble.member_mse(e, &xt, &yt)?) * len as f64;
        }
    }
    Ok(sums.into_iter().map(|s| (s / rows as f64) as f32).collect())
}

/// Retrains `ensemble` on `inputs`/`targets` (row-major, as [`model_data`] gives them) as LOOP
/// does: a random holdout, scalers refitted on the rest, epochs of minibatches (each member its
/// own shuffle of the training rows) until no member's holdout error fell by more than
/// `min_improvement` for `patience` epochs (or `max_epochs`); every member then gets back the
/// weights of its best epoch, and the `elites` members with the lowest holdout error are marked.
pub fn fit_ensemble(
    ensemble: &DynamicsEnsemble,
    opt: &mut Adam,
    inputs: &[f32],
    targets: &[f32],
    rng: &mut StdRng,
) -> cash_model::Result<FitReport> {
    let c = &ensemble.shape.config;
    let (i, o) = (ensemble.shape.in_dim(), ensemble.shape.out_dim());
    let n = targets.len() / o;
    // 1. Holdout split (at least one row on each side).
    let mut holdout = ((n as f64 * c.holdout_ratio) as usize).clamp(1, n.saturating_sub(1).max(1));
    if c.max_holdout > 0 {
        holdout = holdout.min(c.max_holdout);
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(rng);
    let (held, trained) = order.split_at(holdout);
    let pick = |rows: &[usize], data: &[f32], cols: usize| -> Vec<f32> {
        rows.iter()
            .flat_map(|&r| data[r * cols..(r + 1) * cols].iter().copied())
            .collect()
    };
    let (mut train_x, mut train_y) = (pick(trained, inputs, i), pick(trained, targets, o));
    let (mut hold_x, mut hold_y) = (pick(held, inputs, i), pick(held, targets, o));

    // 2. Scalers from the training rows; everything standardised once.
    ensemble.fit_scalers(&train_x, &train_y)?;
    let [im, is, tm, ts] = ensemble.scalers()?;
    standardise(&mut train_x, &im, &is);
    standardise(&mut hold_x, &im, &is);
    standardise(&mut train_y, &tm, &ts);
    standardise(&mut hold_y, &tm, &ts);

    // 3. Epochs until the patience runs out.
    let rows = trained.len();
    let holdout_before = holdout_errors(ensemble, &hold_x, &hold_y, holdout)?;
    let members = ensemble.members();
    let mut best = vec![f32::INFINITY; members];
    let mut best_epoch = vec![0; members];
    let mut snapshots: Vec<Vec<Tensor>> = vec![Vec::new(); members];
    let mut since_improved = 0;
    let mut epochs = 0;
    let mut shuffles: Vec<Vec<usize>> = vec![(0..rows).collect(); members];
    loop {
        shuffles.iter_mut().for_each(|s| s.shuffle(rng));
        for start in (0..rows).step_by(c.model_batch_size) {
            let end = (start + c.model_batch_size).min(rows);
            let mut loss = ensemble.bound_penalty()?;
            for (e, shuffle) in shuffles.iter().enumerate() {
                let idx = &shuffle[start..end];
                let x = gather(&train_x, i, idx)?;
                let y = gather(&train_y, o, idx)?;
                loss = (loss + ensemble.member_nll(e, &x, &y)?)?;
            }
            opt.step(&loss.backward()?)?;
        }
        epochs += 1;
        let errors = holdout_errors(ensemble, &hold_x, &hold_y, holdout)?;
        let mut improved = false;
        for (e, &err) in errors.iter().enumerate() {
            let b = best[e];
            if !b.is_finite() || (b - err) / b > c.min_improvement as f32 {
                best[e] = err;
                best_epoch[e] = epochs;
                snapshots[e] = ensemble.member_snapshot(e)?;
                improved = true;
            }
        }
        since_improved = if improved { 0 } else { since_improved + 1 };
        if since_improved > c.patience || (c.max_epochs > 0 && epochs >= c.max_epochs) {
            break;
        }
    }
    // Later epochs that did not improve a member are undone (its MSE does not depend on the
    // shared log-variance bounds, so its best error still holds).
    for (e, snapshot) in snapshots.iter().enumerate() {
        if best_epoch[e] < epochs {
            ensemble.restore_member(e, snapshot)?;
        }
    }

    // 4. Elites: the lowest holdout errors.
    let mut ranked: Vec<usize> = (0..members).collect();
    ranked.sort_by(|&a, &b| best[a].total_cmp(&best[b]));
    ranked.truncate(c.elites);
    ensemble.set_elites(&ranked)?;
    Ok(FitReport {
        train: rows,
        holdout,
        epochs,
        holdout_before,
        holdout_after: best,
        best_epoch,
        held_out: held.to_vec(),
        elites: ranked,
    })
}

/// The learning state of LOOP: SAC and the ensemble.
pub struct LoopSac {
    /// SAC (its policy and Q₁ are published with the ensemble).
    pub sac: Sac,
    /// The dynamics ensemble.
    pub ensemble: DynamicsEnsemble,
    model_opt: Adam,
    /// Transitions between two retrainings (`retrain_every` env steps at the run's action
    /// repeat).
    retrain_transitions: u64,
    /// Transitions stored since the last retraining.
    since_retrain: u64,
}

impl LoopSac {
    /// Fresh networks for the environment's dimensions, initialised from `seed`.
    pub fn new(
        sac_shape: &SacShape,
        sac: &SacConfig,
        config: &LoopConfig,
        action_repeat: u32,
        seed: u64,
    ) -> cash_model::Result<Self> {
        let shape = EnsembleShape {
            obs_dim: sac_shape.obs_dim,
            act_dim: sac_shape.act_dim,
            config: config.clone(),
        };
        let ensemble = DynamicsEnsemble::new(&shape, seed ^ 0x5eed_e75e, &Device::Cpu)?;
        let model_opt = Adam::new(ensemble.trainable_vars(), config.model_lr)?;
        Ok(Self {
            sac: Sac::new(sac_shape, sac, seed)?,
            ensemble,
            model_opt,
            retrain_transitions: config
                .retrain_every
                .div_ceil(u64::from(action_repeat.max(1))),
            since_retrain: 0,
        })
    }

    /// Counts one stored transition towards the next retraining.
    pub fn stored(&mut self) {
        self.since_retrain += 1;
    }

    /// Transitions stored since the last retraining (part of a checkpoint's counters).
    pub fn since_retrain(&self) -> u64 {
        self.since_retrain
    }

    /// Restores [`Self::since_retrain`].
    pub fn set_since_retrain(&mut self, transitions: u64) {
        self.since_retrain = transitions;
    }

    /// One SAC update on a batch of `replay`, after retraining the ensemble if it is due.
    pub fn update(
        &mut self,
        replay: &Replay,
        batch_size: usize,
        rng: &mut StdRng,
    ) -> cash_model::Result<UpdateStats> {
        if self.since_retrain >= self.retrain_transitions && replay.len() >= 2 {
            self.since_retrain = 0;
            let (o, a) = (self.ensemble.shape.obs_dim, self.ensemble.shape.act_dim);
            let (inputs, targets) = model_data(replay, o, a);
            let started = std::time::Instant::now();
            let report = fit_ensemble(&self.ensemble, &mut self.model_opt, &inputs, &targets, rng)?;
            tracing::info!(
                transitions = replay.len(),
                epochs = report.epochs,
                holdout_before = ?report.holdout_before,
                holdout_after = ?report.holdout_after,
                best_epoch = ?report.best_epoch,
                elites = ?report.elites,
                seconds = started.elapsed().as_secs_f64(),
                "dynamics ensemble retrained"
            );
        }
        let batch = replay.sample(batch_size, rng)?;
        self.sac.update(&batch, rng)
    }

    /// The published layout: policy, Q₁, ensemble.
    pub fn layout(&self) -> FlatLayout {
        FlatLayout::of(published(
            &self.sac.policy,
            self.sac.q1_layout(),
            &self.ensemble,
        ))
    }

    /// Appends the published parameters to `out`.
    pub fn export(&self, out: &mut Vec<f32>) -> cash_model::Result<()> {
        let vars = published(&self.sac.policy, self.sac.q1()?, &self.ensemble);
        flat::export(vars.into_iter().map(|(_, v)| v).collect::<Vec<_>>(), out)
    }

    /// Every tensor of the learning state: SAC's, the ensemble's and its optimiser's.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = self.sac.state_tensors();
        out.extend(
            self.ensemble
                .named_vars()
                .map(|(n, v)| (n.to_owned(), v.as_tensor().clone())),
        );
        out.extend(self.model_opt.state("adam.ensemble"));
        out
    }

    /// Step counts of SAC's three optimisers and the ensemble's.
    pub fn optimizer_steps(&self) -> [u64; 4] {
        let [p, q, a] = self.sac.optimizer_steps();
        [p, q, a, self.model_opt.steps()]
    }

    /// Restores the learning state from a checkpoint written from [`LoopSac::state_tensors`].
    pub fn restore(
        &mut self,
        checkpoint: &Checkpoint,
        optimizer_steps: [u64; 4],
    ) -> cash_model::Result<()> {
        let [p, q, a, m] = optimizer_steps;
        self.sac.restore(checkpoint, [p, q, a])?;
        let named: Vec<_> = self
            .ensemble
            .named_vars()
            .map(|(n, v)| (n.to_owned(), v.clone()))
            .collect();
        checkpoint.restore_vars(&named)?;
        let get = |name: &str| checkpoint.tensors.get(name).cloned();
        self.model_opt.load_state("adam.ensemble", &get, m)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    const NOISE: f32 = 0.05;

    /// Transitions of a known smooth system with Gaussian noise of std [`NOISE`] on every
    /// target: `s′ = s + 0.3·tanh(s₀ + a)`, `r = −s₀² + a`.
    fn system(n: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
        let mut rng = StdRng::seed_from_u64(seed);
        let noise = Normal::new(0.0f32, NOISE).unwrap();
        let (mut inputs, mut targets) = (Vec::new(), Vec::new());
        for _ in 0..n {
            let s = [
                rng.random_range(-2.0f32..2.0),
                rng.random_range(-2.0f32..2.0),
            ];
            let a = rng.random_range(-1.0f32..1.0);
            inputs.extend_from_slice(&[s[0], s[1], a]);
            let change = 0.3 * (s[0] + a).tanh();
            targets.push(-s[0] * s[0] + a + noise.sample(&mut rng));
            targets.push(change + noise.sample(&mut rng));
            targets.push(-change + noise.sample(&mut rng));
        }
        (inputs, targets)
    }

    fn ensemble(max_epochs: usize) -> (DynamicsEnsemble, Adam) {
        let shape = EnsembleShape {
            obs_dim: 2,
            act_dim: 1,
            config: LoopConfig {
                ensemble_size: 3,
                elites: 2,
                model_hidden: vec![64, 64],
                max_epochs,
                patience: 5,
                ..LoopConfig::cpu()
            },
        };
        let e = DynamicsEnsemble::new(&shape, 7, &Device::Cpu).unwrap();
        let opt = Adam::new(e.trainable_vars(), 1e-3).unwrap();
        (e, opt)
    }

    /// Mean NLL (standardised units, constants dropped) of raw `targets` under member `e`.
    fn nll(e: &DynamicsEnsemble, member: usize, inputs: &[f32], targets: &[f32]) -> f32 {
        let n = targets.len() / 3;
        let x = Tensor::from_slice(inputs, (n, 3), &Device::Cpu).unwrap();
        let y = Tensor::from_slice(targets, (n, 3), &Device::Cpu).unwrap();
        let loss = e
            .member_nll(
                member,
                &e.scale_inputs(&x).unwrap(),
                &e.scale_targets(&y).unwrap(),
            )
            .unwrap();
        cash_model::scalar(&loss).unwrap()
    }

    #[test]
    fn retraining_lowers_the_held_out_nll_and_learns_the_noise_level() {
        let (e, mut opt) = ensemble(60);
        let (inputs, targets) = system(3000, 1);
        let (test_in, test_out) = system(1000, 2);
        let mut rng = StdRng::seed_from_u64(3);
        // The scalers of the first fit, so that before and after are in the same units.
        e.fit_scalers(&inputs, &targets).unwrap();
        let before: Vec<f32> = (0..3).map(|m| nll(&e, m, &test_in, &test_out)).collect();
        let report = fit_ensemble(&e, &mut opt, &inputs, &targets, &mut rng).unwrap();
        let after: Vec<f32> = (0..3).map(|m| nll(&e, m, &test_in, &test_out)).collect();
        for m in 0..3 {
            assert!(
                after[m] < before[m] - 1.0,
                "member {m}: {before:?} → {after:?}"
            );
            assert!(
                report.holdout_after[m] < 0.5 * report.holdout_before[m],
                "{report:?}"
            );
        }
        assert_eq!(report.holdout, 600);
        assert!(report.epochs >= 2);
        // The predicted standard deviation of the observation's change matches the noise
        // (within a factor of 1.5): the variance head is calibrated, not just the mean.
        let obs = Tensor::from_slice(&test_in, (1000, 3), &Device::Cpu).unwrap();
        let (s, a) = (obs.narrow(1, 0, 2).unwrap(), obs.narrow(1, 2, 1).unwrap());
        let (_, std) = e.predict(report.elites[0], &s, &a).unwrap();
        let std = std.to_vec2::<f32>().unwrap();
        let mean_std = std.iter().map(|row| row[1]).sum::<f32>() / 1000.0;
        assert!((NOISE / 1.5..NOISE * 1.5).contains(&mean_std), "{mean_std}");
    }

    #[test]
    fn a_broken_member_is_not_chosen_as_elite() {
        let (e, mut opt) = ensemble(3);
        // Member 0's output layer offset by 20 standard deviations: a few epochs at lr 1e-3
        // cannot undo it, so it predicts far worse than the others.
        let (_, b) = e
            .named_vars()
            .find(|(n, _)| *n == "ensemble.m0.l2.bias")
            .unwrap();
        b.set(&(b.as_tensor() + 20.0).unwrap()).unwrap();
        let (inputs, targets) = system(1500, 4);
        let mut rng = StdRng::seed_from_u64(5);
        let report = fit_ensemble(&e, &mut opt, &inputs, &targets, &mut rng).unwrap();
        let worst = (0..3)
            .max_by(|&a, &b| report.holdout_after[a].total_cmp(&report.holdout_after[b]))
            .unwrap();
        assert_eq!(worst, 0, "{report:?}");
        assert_eq!(report.elites.len(), 2);
        assert!(!report.elites.contains(&0), "{report:?}");
        let mut marked = e.elites().unwrap();
        marked.sort_unstable();
        let mut chosen = report.elites.clone();
        chosen.sort_unstable();
        assert_eq!(marked, chosen);
        assert!(report.holdout_after[report.elites[0]] <= report.holdout_after[report.elites[1]]);
    }

    #[test]
    fn each_member_keeps_the_weights_of_its_best_epoch() {
        let (e, _) = ensemble(200);
        // A high learning rate on few rows: the holdout error stops falling and bounces, so the
        // patience runs out with later epochs no better than the best.
        let mut opt = Adam::new(e.trainable_vars(), 3e-2).unwrap();
        let (inputs, targets) = system(200, 6);
        let mut rng = StdRng::seed_from_u64(7);
        let report = fit_ensemble(&e, &mut opt, &inputs, &targets, &mut rng).unwrap();
        assert!(report.epochs < 200, "{report:?}");
        assert!(
            report
                .best_epoch
                .iter()
                .all(|&b| b >= 1 && b < report.epochs),
            "{report:?}"
        );
        // Each member's error on the held-out rows, recomputed from the weights it has now, is
        // the best one the report gives (and the elites were ranked on).
        let [im, is, tm, ts] = e.scalers().unwrap();
        let rows = |data: &[f32]| -> Vec<f32> {
            report
                .held_out
                .iter()
                .flat_map(|&r| data[r * 3..r * 3 + 3].iter().copied())
                .collect()
        };
        let (mut x, mut y) = (rows(&inputs), rows(&targets));
        standardise(&mut x, &im, &is);
        standardise(&mut y, &tm, &ts);
        let n = report.held_out.len();
        assert_eq!(n, 40);
        let x = Tensor::from_vec(x, (n, 3), &Device::Cpu).unwrap();
        let y = Tensor::from_vec(y, (n, 3), &Device::Cpu).unwrap();
        for m in 0..3 {
            let now = e.member_mse(m, &x, &y).unwrap();
            let best = report.holdout_after[m];
            assert!(
                (now - best).abs() <= 1e-5 * best,
                "member {m}: {now} vs {best}"
            );
        }
    }
}
