//! LOOP's dynamics model: an ensemble of E probabilistic MLPs, each giving a diagonal Gaussian
//! over the reward and the observation's change, `[r, s′ − s]`, for an input `[s, a]`.
//!
//! Inputs and targets are standardised with statistics of the training data (refitted at every
//! retraining and published with the weights, so the planner predicts in the units it learned).
//! Each member's log-variance is softly bounded between a learned lower and upper bound, as in
//! PETS: `lv = max − softplus(max − raw)`, then `lv = min + softplus(lv − min)`; a small penalty
//! on `Σ max − Σ min` keeps the bounds from drifting apart. The members with the lowest holdout
//! error, the elites, are marked in a published mask: only they plan.

use candle_core::{DType, Device, Tensor, Var};
use cash_proto::config::LoopConfig;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

use crate::flat::FlatLayout;
use crate::fused::{exp, swish_in_place};
use crate::layers::Linear;
use crate::mlp::FrozenLinear;
use crate::Result;

/// Shapes of an ensemble: the environment's dimensions and `[loop]`.
#[derive(Debug, Clone, PartialEq)]
pub struct EnsembleShape {
    /// Observation length.
    pub obs_dim: usize,
    /// Action length.
    pub act_dim: usize,
    /// The ensemble's settings.
    pub config: LoopConfig,
}

impl EnsembleShape {
    /// Input length `obs + act`.
    pub fn in_dim(&self) -> usize {
        self.obs_dim + self.act_dim
    }

    /// Target length `1 + obs`: the reward, then the observation's change.
    pub fn out_dim(&self) -> usize {
        1 + self.obs_dim
    }
}

/// `ln(1 + eˣ)` without overflow: `max(x, 0) + ln(1 + e^−|x|)`.
fn softplus(x: &Tensor) -> Result<Tensor> {
    Ok((x.relu()? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?)
}

/// The ensemble's parameters and the statistics published with them.
#[derive(Debug)]
pub struct DynamicsEnsemble {
    /// Shapes.
    pub shape: EnsembleShape,
    /// `members[e]`: member e's layers, input first; the last gives `[mean, raw log-variance]`.
    members: Vec<Vec<Linear>>,
    /// Learned upper bound of the log-variance `[out]`.
    max_logvar: Var,
    /// Learned lower bound of the log-variance `[out]`.
    min_logvar: Var,
    /// Mean and standard deviation of the inputs `[in]` and of the targets `[out]`.
    input_mean: Var,
    input_std: Var,
    target_mean: Var,
    target_std: Var,
    /// 1 for the elite members, 0 for the others `[E]`.
    elite_mask: Var,
    /// Names of [`Self::layout_vars`], in order.
    names: Vec<String>,
}

impl DynamicsEnsemble {
    /// A fresh ensemble: weights from a normal of std 1/(2√fan_in) truncated at ±2 std (LOOP's
    /// and MBPO's initialisation), biases zero, identity scalers, the first `elites` members
    /// marked elite.
    pub fn new(shape: &EnsembleShape, seed: u64, device: &Device) -> Result<Self> {
        let c = &shape.config;
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut widths = vec![shape.in_dim()];
        widths.extend_from_slice(&c.model_hidden);
        widths.push(2 * shape.out_dim());
        let mut names = Vec::new();
        let mut members = Vec::with_capacity(c.ensemble_size);
        for e in 0..c.ensemble_size {
            let mut layers = Vec::new();
            for (l, pair) in widths.windows(2).enumerate() {
                let (fan_in, fan_out) = (pair[0], pair[1]);
                let std = 1.0 / (2.0 * (fan_in as f32).sqrt());
                let normal = Normal::new(0.0f32, std).expect("a positive standard deviation");
                let w: Vec<f32> = (0..fan_in * fan_out)
                    .map(|_| loop {
                        let w = normal.sample(&mut rng);
                        if w.abs() <= 2.0 * std {
                            break w;
                        }
                    })
                    .collect();
                layers.push(Linear {
                    weight: Var::from_tensor(&Tensor::from_vec(w, (fan_out, fan_in), device)?)?,
                    bias: Var::zeros(fan_out, DType::F32, device)?,
                });
                names.push(format!("ensemble.m{e}.l{l}.weight"));
                names.push(format!("ensemble.m{e}.l{l}.bias"));
            }
            members.push(layers);
        }
        let (i, o) = (shape.in_dim(), shape.out_dim());
        let filled = |n: usize, v: f64| -> Result<Var> {
            Ok(Var::from_tensor(&Tensor::full(v as f32, n, device)?)?)
        };
        let mask: Vec<f32> = (0..c.ensemble_size)
            .map(|e| if e < c.elites { 1.0 } else { 0.0 })
            .collect();
        names.extend(
            [
                "ensemble.max_logvar",
                "ensemble.min_logvar",
                "ensemble.input_mean",
                "ensemble.input_std",
                "ensemble.target_mean",
                "ensemble.target_std",
                "ensemble.elite_mask",
            ]
            .map(str::to_owned),
        );
        Ok(Self {
            shape: shape.clone(),
            members,
            max_logvar: filled(o, c.max_logvar)?,
            min_logvar: filled(o, c.min_logvar)?,
            input_mean: filled(i, 0.0)?,
            input_std: filled(i, 1.0)?,
            target_mean: filled(o, 0.0)?,
            target_std: filled(o, 1.0)?,
            elite_mask: Var::from_tensor(&Tensor::from_vec(mask, c.ensemble_size, device)?)?,
            names,
        })
    }

    /// Members in the ensemble.
    pub fn members(&self) -> usize {
        self.members.len()
    }

    /// Every published tensor, in layout order: the members' layers, the log-variance bounds,
    /// the scalers and the elite mask.
    pub fn layout_vars(&self) -> Vec<&Var> {
        let mut out: Vec<&Var> = self.members.iter().flat_map(|m| layer_vars(m)).collect();
        out.extend([
            &self.max_logvar,
            &self.min_logvar,
            &self.input_mean,
            &self.input_std,
            &self.target_mean,
            &self.target_std,
            &self.elite_mask,
        ]);
        out
    }

    /// The published tensors with their names, in layout order (also what checkpoints keep).
    pub fn named_vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.names
            .iter()
            .map(String::as_str)
            .zip(self.layout_vars())
    }

    /// The flat layout of the ensemble alone.
    pub fn layout(&self) -> FlatLayout {
        FlatLayout::of(self.named_vars())
    }

    /// A copy of member `e`'s layers (weights and biases, input first), for keeping the best
    /// epoch of a retraining.
    pub fn member_snapshot(&self, e: usize) -> Result<Vec<Tensor>> {
        layer_vars(&self.members[e])
            .map(|v| Ok(v.as_tensor().copy()?))
            .collect()
    }

    /// Sets member `e`'s layers to `snapshot` (from [`Self::member_snapshot`]); the shared
    /// log-variance bounds are left as they are, as in MBPO's and LOOP's ensembles.
    pub fn restore_member(&self, e: usize, snapshot: &[Tensor]) -> Result<()> {
        for (var, saved) in layer_vars(&self.members[e]).zip(snapshot) {
            var.set(saved)?;
        }
        Ok(())
    }

    /// What gradient descent trains: every member's layers and the log-variance bounds.
    pub fn trainable_vars(&self) -> Vec<Var> {
        let mut out: Vec<Var> = self
            .members
            .iter()
            .flat_map(|m| layer_vars(m).cloned())
            .collect();
        out.extend([self.max_logvar.clone(), self.min_logvar.clone()]);
        out
    }

    /// Sets the scalers to the column means and standard deviations of `inputs` (`[n, in]`
    /// row-major) and `targets` (`[n, out]`); a column that does not vary keeps std 1.
    pub fn fit_scalers(&self, inputs: &[f32], targets: &[f32]) -> Result<()> {
        let stats = |data: &[f32], cols: usize| -> (Vec<f32>, Vec<f32>) {
            let n = (data.len() / cols).max(1) as f64;
            let mut mean = vec![0.0f64; cols];
            let mut sq = vec![0.0f64; cols];
            for row in data.chunks_exact(cols) {
                for (j, &v) in row.iter().enumerate() {
                    mean[j] += f64::from(v);
                }
            }
            mean.iter_mut().for_each(|m| *m /= n);
            for row in data.chunks_exact(cols) {
                for (j, &v) in row.iter().enumerate() {
                    sq[j] += (f64::from(v) - mean[j]).powi(2);
                }
            }
            let std = sq
                .iter()
                .map(|s| {
                    let s = (s / n).sqrt();
                    if s < 1e-12 {
                        1.0
                    } else {
                        s as f32
                    }
                })
                .collect();
            (mean.into_iter().map(|m| m as f32).collect(), std)
        };
        let d = self.input_mean.device();
        let (i, o) = (self.shape.in_dim(), self.shape.out_dim());
        let (im, is) = stats(inputs, i);
        let (tm, ts) = stats(targets, o);
        self.input_mean.set(&Tensor::from_vec(im, i, d)?)?;
        self.input_std.set(&Tensor::from_vec(is, i, d)?)?;
        self.target_mean.set(&Tensor::from_vec(tm, o, d)?)?;
        self.target_std.set(&Tensor::from_vec(ts, o, d)?)?;
        Ok(())
    }

    /// The scalers' values: input mean and std, target mean and std.
    pub fn scalers(&self) -> Result<[Vec<f32>; 4]> {
        let v = |var: &Var| var.as_tensor().to_vec1::<f32>();
        Ok([
            v(&self.input_mean)?,
            v(&self.input_std)?,
            v(&self.target_mean)?,
            v(&self.target_std)?,
        ])
    }

    /// Standardised inputs `(x − mean) / std` for `[n, in]` raw inputs `[s, a]`.
    pub fn scale_inputs(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.broadcast_sub(self.input_mean.as_tensor())?
            .broadcast_div(self.input_std.as_tensor())?)
    }

    /// Standardised targets for `[n, out]` raw targets `[r, s′ − s]`.
    pub fn scale_targets(&self, y: &Tensor) -> Result<Tensor> {
        Ok(y.broadcast_sub(self.target_mean.as_tensor())?
            .broadcast_div(self.target_std.as_tensor())?)
    }

    /// Member `e`'s mean and bounded log-variance `[n, out]`, in standardised target units, for
    /// standardised inputs `x` `[n, in]`.
    pub fn member_forward(&self, e: usize, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let layers = &self.members[e];
        let mut h = x.clone();
        for (i, layer) in layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i + 1 < layers.len() {
                h = h.silu()?;
            }
        }
        let o = self.shape.out_dim();
        let mean = h.narrow(1, 0, o)?;
        let raw = h.narrow(1, o, o)?;
        let max = self.max_logvar.as_tensor();
        let min = self.min_logvar.as_tensor();
        let below_max = softplus(&raw.broadcast_sub(max)?.neg()?)?
            .neg()?
            .broadcast_add(max)?;
        let logvar = softplus(&below_max.broadcast_sub(min)?)?.broadcast_add(min)?;
        Ok((mean, logvar))
    }

    /// Member `e`'s Gaussian negative log-likelihood (up to constants) of standardised targets
    /// `y` for standardised inputs `x`: `mean((μ − y)²·e^−lv) + mean(lv)` over rows and columns.
    pub fn member_nll(&self, e: usize, x: &Tensor, y: &Tensor) -> Result<Tensor> {
        let (mean, logvar) = self.member_forward(e, x)?;
        let weighted = ((mean - y)?.sqr()? * logvar.neg()?.exp()?)?.mean_all()?;
        Ok((weighted + logvar.mean_all()?)?)
    }

    /// Member `e`'s mean squared error of its mean, in standardised target units (the holdout
    /// score that ranks members).
    pub fn member_mse(&self, e: usize, x: &Tensor, y: &Tensor) -> Result<f32> {
        let (mean, _) = self.member_forward(e, x)?;
        crate::scalar(&(mean - y)?.sqr()?.mean_all()?)
    }

    /// `coef · (Σ max_logvar − Σ min_logvar)`: keeps the learned bounds from drifting apart.
    pub fn bound_penalty(&self) -> Result<Tensor> {
        let coef = self.shape.config.logvar_bound_coef;
        Ok(
            ((self.max_logvar.as_tensor().sum_all()? - self.min_logvar.as_tensor().sum_all()?)?
                * coef)?,
        )
    }

    /// Member `e`'s prediction in raw units for raw `obs` `[n, obs]` and `act` `[n, act]`:
    /// the mean of `[r, s′]` (the change added to `obs`) and the standard deviation.
    pub fn predict(&self, e: usize, obs: &Tensor, act: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = self.scale_inputs(&Tensor::cat(&[obs, act], 1)?)?;
        let (mean, logvar) = self.member_forward(e, &x)?;
        let std_t = self.target_std.as_tensor();
        let mean = mean
            .broadcast_mul(std_t)?
            .broadcast_add(self.target_mean.as_tensor())?;
        let zero_reward = Tensor::zeros((obs.dims()[0], 1), DType::F32, obs.device())?;
        let mean = (mean + Tensor::cat(&[&zero_reward, obs], 1)?)?;
        let std = (logvar * 0.5)?.exp()?.broadcast_mul(std_t)?;
        Ok((mean, std))
    }

    /// The elite members, in index order.
    pub fn elites(&self) -> Result<Vec<usize>> {
        let mask = self.elite_mask.as_tensor().to_vec1::<f32>()?;
        Ok((0..mask.len()).filter(|&e| mask[e] > 0.5).collect())
    }

    /// Marks `elites` as the elite members.
    pub fn set_elites(&self, elites: &[usize]) -> Result<()> {
        let mask: Vec<f32> = (0..self.members())
            .map(|e| if elites.contains(&e) { 1.0 } else { 0.0 })
            .collect();
        let n = mask.len();
        self.elite_mask
            .set(&Tensor::from_vec(mask, n, self.elite_mask.device())?)?;
        Ok(())
    }

    /// The ensemble's values as plain slices, for predictions without autograd.
    pub fn frozen(&self) -> Result<FrozenEnsemble> {
        let values = |v: &Var| v.as_tensor().flatten_all()?.to_vec1::<f32>();
        let members = self
            .members
            .iter()
            .map(|layers| {
                layers
                    .iter()
                    .map(|l| FrozenLinear::of(&l.weight, &l.bias))
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<Vec<_>>>()?;
        let [input_mean, input_std, target_mean, target_std] = self.scalers()?;
        Ok(FrozenEnsemble {
            obs_dim: self.shape.obs_dim,
            members,
            max_logvar: values(&self.max_logvar)?,
            min_logvar: values(&self.min_logvar)?,
            input_mean,
            input_std,
            target_mean,
            target_std,
        })
    }
}

/// A member's weights and biases, input layer first (the order of the layout and of snapshots).
fn layer_vars(layers: &[Linear]) -> impl Iterator<Item = &Var> {
    layers.iter().flat_map(|l| [&l.weight, &l.bias])
}

/// Standardises the columns of row-major `data` in place, `(v − mean) / std` (`mean.len()`
/// columns): the learner's training data and the planner's inputs, as the scalers say.
pub fn standardise(data: &mut [f32], mean: &[f32], std: &[f32]) {
    for row in data.chunks_exact_mut(mean.len()) {
        for ((v, m), s) in row.iter_mut().zip(mean).zip(std) {
            *v = (*v - m) / s;
        }
    }
}

/// `ln(1 + eˣ)` of one value, without overflow, in a form the compiler vectorises:
/// `max(x, 0) + ln(1 + y)` with `y = e^−|x|` in (0, 1], and `ln(1 + y) = 2·atanh(z)`,
/// `z = y / (2 + y)` in (0, ⅓], summed to z¹⁵ (the next term is below 1e-8 relative).
#[inline]
fn softplus_f32(x: f32) -> f32 {
    let y = exp(-x.abs());
    let z = y / (2.0 + y);
    let z2 = z * z;
    let mut series = 1.0 / 15.0;
    for k in [13.0, 11.0, 9.0, 7.0, 5.0, 3.0, 1.0] {
        series = series * z2 + 1.0 / k;
    }
    x.max(0.0) + 2.0 * z * series
}

/// Rows of one [`FrozenEnsemble::predict`] block: 1 024 rows × 200 hidden units are 800 KiB,
/// within this machine's L2 from one layer to the next (`bench arc`, cpu preset, 16
/// environments: 256 rows 118, 1 024 rows 125, 4 096 rows 124 plans/s).
const PREDICT_ROWS: usize = 1024;

/// A copy of an ensemble's values for inference: the planner predicts thousands of rows per
/// plan, and as candle ops each of the dozen element-wise steps of a prediction (scaling, Swish,
/// the two soft bounds, the unscaling) allocates and walks a fresh tensor; here each layer is
/// one OpenBLAS product whose bias and Swish are applied in place, and the output layer's
/// bounds and unscaling are one pass over the rows (`DynamicsEnsemble::predict` is the
/// reference this is tested against).
#[derive(Debug, Clone)]
pub struct FrozenEnsemble {
    obs_dim: usize,
    /// Per member, its layers.
    members: Vec<Vec<FrozenLinear>>,
    max_logvar: Vec<f32>,
    min_logvar: Vec<f32>,
    input_mean: Vec<f32>,
    input_std: Vec<f32>,
    target_mean: Vec<f32>,
    target_std: Vec<f32>,
}

impl FrozenEnsemble {
    /// Observation length.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Member `e`'s prediction for `rows` rows of raw `obs` (`[rows · obs]`) and `act`
    /// (`[rows · act]`): `mean` and `std` of `[r, s′]` (`[rows · (1 + obs)]`, overwritten).
    pub fn predict(
        &self,
        e: usize,
        obs: &[f32],
        act: &[f32],
        rows: usize,
        mean: &mut Vec<f32>,
        std: &mut Vec<f32>,
    ) {
        let o = self.obs_dim;
        let a = act.len() / rows.max(1);
        mean.clear();
        std.clear();
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for start in (0..rows).step_by(PREDICT_ROWS) {
            let len = PREDICT_ROWS.min(rows - start);
            let block_obs = &obs[start * o..(start + len) * o];
            let block_act = &act[start * a..(start + len) * a];
            self.member_block(e, block_obs, block_act, &mut x, &mut y);
            self.unscale(&x, block_obs, mean, std);
        }
    }

    /// Appends the mean and std of `[r, s′]` for each row of raw outputs `x` (`obs`: the rows'
    /// observations).
    fn unscale(&self, x: &[f32], obs: &[f32], mean: &mut Vec<f32>, std: &mut Vec<f32>) {
        let o = self.obs_dim;
        let out = o + 1;
        let rows = obs.len() / o;
        let (m0, s0) = (mean.len(), std.len());
        mean.resize(m0 + rows * out, 0.0);
        std.resize(s0 + rows * out, 0.0);
        let (tm, ts) = (&self.target_mean[..out], &self.target_std[..out]);
        let (max, min) = (&self.max_logvar[..out], &self.min_logvar[..out]);
        for r in 0..rows {
            let row = &x[r * 2 * out..(r + 1) * 2 * out];
            let s = &obs[r * o..(r + 1) * o];
            let m = &mut mean[m0 + r * out..m0 + (r + 1) * out];
            m[0] = row[0] * ts[0] + tm[0];
            for j in 1..out {
                m[j] = row[j] * ts[j] + tm[j] + s[j - 1];
            }
            let d = &mut std[s0 + r * out..s0 + (r + 1) * out];
            for j in 0..out {
                let below_max = max[j] - softplus_f32(max[j] - row[out + j]);
                let logvar = min[j] + softplus_f32(below_max - min[j]);
                d[j] = exp(0.5 * logvar) * ts[j];
            }
        }
    }

    /// Member `e`'s raw output `[rows, 2·(1 + obs)]` for the rows of `obs` and `act`, into `x`
    /// (`y` is scratch).
    fn member_block(&self, e: usize, obs: &[f32], act: &[f32], x: &mut Vec<f32>, y: &mut Vec<f32>) {
        let o = self.obs_dim;
        let rows = obs.len() / o;
        let a = act.len() / rows.max(1);
        x.clear();
        for (s, u) in obs.chunks_exact(o).zip(act.chunks_exact(a)) {
            x.extend_from_slice(s);
            x.extend_from_slice(u);
        }
        standardise(x, &self.input_mean, &self.input_std);
        let layers = &self.members[e];
        for (i, layer) in layers.iter().enumerate() {
            layer.apply(x, y);
            if i + 1 < layers.len() {
                swish_in_place(y);
            }
            std::mem::swap(x, y);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape() -> EnsembleShape {
        EnsembleShape {
            obs_dim: 3,
            act_dim: 2,
            config: LoopConfig {
                ensemble_size: 3,
                elites: 2,
                model_hidden: vec![16, 16],
                ..LoopConfig::cpu()
            },
        }
    }

    #[test]
    fn every_trainable_parameter_receives_a_gradient() {
        let d = Device::Cpu;
        let ens = DynamicsEnsemble::new(&shape(), 0, &d).unwrap();
        let x = Tensor::randn(0f32, 1.0, (8, 5), &d).unwrap();
        // Targets far from the mean push the log-variances towards both bounds.
        let y = Tensor::randn(0f32, 30.0, (8, 4), &d).unwrap();
        let mut loss = ens.bound_penalty().unwrap();
        for e in 0..ens.members() {
            loss = (loss + ens.member_nll(e, &x, &y).unwrap()).unwrap();
        }
        let grads = loss.backward().unwrap();
        for v in ens.trainable_vars() {
            let g = grads
                .get(v.as_tensor())
                .expect("a gradient for every parameter");
            let total = g
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(total > 0.0);
        }
    }

    #[test]
    fn the_log_variance_stays_within_its_bounds() {
        let d = Device::Cpu;
        let ens = DynamicsEnsemble::new(&shape(), 1, &d).unwrap();
        // Huge inputs drive the raw log-variance far outside [min, max].
        let x = Tensor::randn(0f32, 1e4, (64, 5), &d).unwrap();
        let (_, lv) = ens.member_forward(0, &x).unwrap();
        let lv = lv.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(
            lv.iter().all(|&v| (-10.0 - 1e-3..=0.5 + 1e-3).contains(&v)),
            "{lv:?}"
        );
    }

    #[test]
    fn predictions_come_back_in_raw_units() {
        let d = Device::Cpu;
        let ens = DynamicsEnsemble::new(&shape(), 2, &d).unwrap();
        // Targets with mean 5 and std 2 in every column; the scaled prediction of any member is
        // mean·2 + 5 + [0, obs].
        let inputs: Vec<f32> = (0..40).map(|i| i as f32 * 0.1).collect();
        let targets: Vec<f32> = (0..32)
            .map(|i| if (i / 4) % 2 == 0 { 3.0 } else { 7.0 })
            .collect();
        ens.fit_scalers(&inputs, &targets).unwrap();
        let obs = Tensor::new(&[[0.5f32, -1.0, 2.0]], &d).unwrap();
        let act = Tensor::new(&[[0.1f32, 0.2]], &d).unwrap();
        let (mean, std) = ens.predict(1, &obs, &act).unwrap();
        let x = ens
            .scale_inputs(&Tensor::cat(&[&obs, &act], 1).unwrap())
            .unwrap();
        let (m, lv) = ens.member_forward(1, &x).unwrap();
        let m = m.to_vec2::<f32>().unwrap()[0].clone();
        let lv = lv.to_vec2::<f32>().unwrap()[0].clone();
        let mean = mean.to_vec2::<f32>().unwrap()[0].clone();
        let std = std.to_vec2::<f32>().unwrap()[0].clone();
        let base = [0.0, 0.5, -1.0, 2.0];
        for j in 0..4 {
            assert!((mean[j] - (m[j] * 2.0 + 5.0 + base[j])).abs() < 1e-4);
            assert!((std[j] - (0.5 * lv[j]).exp() * 2.0).abs() < 1e-4);
        }
    }

    #[test]
    fn the_vectorised_softplus_matches_the_definition() {
        for i in -4000..4000 {
            let x = i as f32 * 0.01;
            let want = (x as f64).exp().ln_1p() as f32;
            let got = softplus_f32(x);
            assert!(
                (got - want).abs() <= 2e-6 * want.max(1e-3),
                "{x}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn the_frozen_copy_predicts_what_the_ensemble_does() {
        let d = Device::Cpu;
        let ens = DynamicsEnsemble::new(&shape(), 4, &d).unwrap();
        let inputs: Vec<f32> = (0..50).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
        let targets: Vec<f32> = (0..40)
            .map(|i| (i as f32 * 0.11).cos() * 2.0 + 1.0)
            .collect();
        ens.fit_scalers(&inputs, &targets).unwrap();
        let frozen = ens.frozen().unwrap();
        // More rows than one block; large actions drive log-variances into both soft bounds.
        let rows = 2 * PREDICT_ROWS + 7;
        let obs = Tensor::randn(0f32, 2.0, (rows, 3), &d).unwrap();
        let act = Tensor::randn(0f32, 50.0, (rows, 2), &d).unwrap();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for e in 0..3 {
            let (m, s) = ens.predict(e, &obs, &act).unwrap();
            let (mut fm, mut fs) = (Vec::new(), Vec::new());
            frozen.predict(e, &flat(&obs), &flat(&act), rows, &mut fm, &mut fs);
            assert_eq!(fm.len(), rows * 4);
            for (x, y) in flat(&m).iter().zip(&fm).chain(flat(&s).iter().zip(&fs)) {
                assert!(
                    (x - y).abs() <= 1e-4 * x.abs().max(1.0),
                    "member {e}: {x} vs {y}"
                );
            }
        }
    }

    #[test]
    fn elites_round_trip_through_the_mask() {
        let ens = DynamicsEnsemble::new(&shape(), 3, &Device::Cpu).unwrap();
        assert_eq!(ens.elites().unwrap(), vec![0, 1]);
        ens.set_elites(&[2, 0]).unwrap();
        assert_eq!(ens.elites().unwrap(), vec![0, 2]);
    }
}
