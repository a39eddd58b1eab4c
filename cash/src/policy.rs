//! A cached policy's networks: what the cache needs from each of them is its action values
//! Q_c(s, a_k) for a query's candidates (to rank it) and its action at a state (for the actor that
//! chose it).
//!
//! Two kinds: TD-MPC's world model (Q over the encoded state, the mean of the decoded ensemble)
//! and a tabular Q (the study's gridworlds; states and actions are indices).

use std::collections::HashMap;

use cash_model::flat::{self, FlatLayout};
use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::{Device, Tensor, D};
use cash_proto::config::{Algorithm, TdmpcConfig};
use cash_proto::ParamsHeader;
use cash_proto::RunConfig;
use serde::{Deserialize, Serialize};

/// A stored policy's network and shapes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum NetworkKind {
    /// TD-MPC's world model, as the learner publishes it.
    Tdmpc {
        /// Observation length.
        obs_dim: usize,
        /// Action length.
        act_dim: usize,
        /// The `[tdmpc]` section it was trained with (its widths and formulation); boxed, as
        /// the config is many times the size of the other variant.
        config: Box<TdmpcConfig>,
    },
    /// A table of action values, tensor `q` of shape `[states, actions]`.
    Tabular {
        /// Number of states.
        states: usize,
        /// Number of actions.
        actions: usize,
    },
}

impl NetworkKind {
    /// Length of a state in a query.
    pub fn state_dim(&self) -> usize {
        match self {
            Self::Tdmpc { obs_dim, .. } => *obs_dim,
            Self::Tabular { .. } => 1,
        }
    }

    /// Length of an action in a query.
    pub fn action_dim(&self) -> usize {
        match self {
            Self::Tdmpc { act_dim, .. } => *act_dim,
            Self::Tabular { .. } => 1,
        }
    }

    /// Whether a stored policy of kind `other` can stand beside an online policy of this kind
    /// (ranked in its queries, acting in its environment): the same network type and the same
    /// state and action lengths.
    pub fn comparable(&self, other: &NetworkKind) -> bool {
        std::mem::discriminant(self) == std::mem::discriminant(other)
            && self.state_dim() == other.state_dim()
            && self.action_dim() == other.action_dim()
    }
}

/// A loaded cached policy.
#[derive(Debug)]
pub enum CachedPolicy {
    /// TD-MPC's world model.
    Tdmpc(Box<WorldModel>),
    /// Action values, row-major `[states, actions]`.
    Tabular {
        /// Number of actions (the row length).
        actions: usize,
        /// The table.
        q: Vec<f32>,
    },
}

/// The highest-numbered block `<prefix><layer><k>.…` among `tensors`' names: a network's output
/// block, the one an adversary negates.
fn last_block(tensors: &HashMap<String, Tensor>, prefix: &str, layer: &str) -> Option<usize> {
    tensors
        .keys()
        .filter_map(|n| {
            let block = n.strip_prefix(prefix)?.split('.').next()?;
            block.strip_prefix(layer)?.parse().ok()
        })
        .max()
}

/// A tensor operation's error as the adversaries' message.
fn failed(e: impl std::fmt::Display) -> String {
    e.to_string()
}

impl CachedPolicy {
    /// An untrained network of `kind` (the online policy before its first parameters).
    pub fn untrained(kind: &NetworkKind) -> Result<Self, String> {
        Ok(match kind {
            NetworkKind::Tdmpc {
                obs_dim,
                act_dim,
                config,
            } => {
                let shape = TdmpcShape {
                    obs_dim: *obs_dim,
                    act_dim: *act_dim,
                    config: (**config).clone(),
                };
                let model = WorldModel::new(&shape, 0, &Device::Cpu).map_err(|e| e.to_string())?;
                Self::Tdmpc(Box::new(model))
            }
            NetworkKind::Tabular { states, actions } => Self::Tabular {
                actions: *actions,
                q: vec![0.0; states * actions],
            },
        })
    }

    /// The layout hash of a network of `kind` (what a stored entry of that kind must carry).
    pub fn layout_hash(kind: &NetworkKind) -> Result<u64, String> {
        Ok(Self::untrained(kind)?.layout().hash())
    }

    /// Builds the network of `kind` from named tensors (the network's own names; others are
    /// ignored), refusing a layout hash that is not the network's, a missing or misshapen tensor,
    /// or a non-finite value.
    pub fn build(
        kind: &NetworkKind,
        layout_hash: u64,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<Self, String> {
        let mut policy = Self::untrained(kind)?;
        let layout = policy.layout();
        if layout.hash() != layout_hash {
            return Err(format!(
                "layout hash {layout_hash:#x} is not the network's {:#x}",
                layout.hash()
            ));
        }
        let get = |name: &str, dims: &[usize]| -> Result<Vec<f32>, String> {
            let t = tensors
                .get(name)
                .ok_or_else(|| format!("tensor {name} missing"))?;
            if t.dims() != dims {
                return Err(format!(
                    "tensor {name} has shape {:?}, expected {dims:?}",
                    t.dims()
                ));
            }
            let values = t
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(|e| format!("tensor {name}: {e}"))?;
            match values.iter().position(|x| !x.is_finite()) {
                Some(i) => Err(format!(
                    "tensor {name}: value {} at {i} is not finite",
                    values[i]
                )),
                None => Ok(values),
            }
        };
        let mut flat = Vec::new();
        match &mut policy {
            Self::Tdmpc(model) => {
                for (name, var) in model.named_published_vars() {
                    flat.extend(get(&name, var.dims())?);
                }
            }
            Self::Tabular { actions, q } => {
                let states = q.len() / *actions;
                flat = get("q", &[states, *actions])?;
            }
        }
        policy.import(&layout, &flat).map_err(|e| e.to_string())?;
        Ok(policy)
    }

    /// The flat layout (the learner's for TD-MPC).
    pub fn layout(&self) -> FlatLayout {
        match self {
            Self::Tdmpc(model) => model.layout(),
            Self::Tabular { actions, q } => {
                FlatLayout::of_shapes(vec![("q".into(), vec![q.len() / actions, *actions])])
            }
        }
    }

    /// Takes a parameter set the learner published (the online policy), refusing a mismatched
    /// or non-finite one with the network unchanged.
    pub fn load_published(&mut self, header: &ParamsHeader, params: &[f32]) -> Result<(), String> {
        let layout = self.layout();
        header
            .validate(layout.hash(), layout.len(), params.len())
            .map_err(|e| e.to_string())?;
        self.import(&layout, params).map_err(|e| e.to_string())
    }

    /// Sets the parameters from `params` in `layout` (this network's, [`CachedPolicy::layout`]).
    fn import(&mut self, layout: &FlatLayout, params: &[f32]) -> cash_model::Result<()> {
        match self {
            Self::Tdmpc(model) => flat::import(layout, model.layout_vars(), params),
            Self::Tabular { q, .. } => {
                if params.len() != q.len() || params.iter().any(|x| !x.is_finite()) {
                    return Err(cash_model::ModelError::Layout(format!(
                        "a table of {} finite values expected",
                        q.len()
                    )));
                }
                q.copy_from_slice(params);
                Ok(())
            }
        }
    }

    /// The network's tensors by name (what the store writes).
    pub fn named_tensors(&self) -> Vec<(String, Tensor)> {
        match self {
            Self::Tdmpc(model) => model
                .named_published_vars()
                .into_iter()
                .map(|(n, v)| (n, v.as_tensor().clone()))
                .collect(),
            Self::Tabular { actions, q } => {
                let t = Tensor::from_slice(q, (q.len() / actions, *actions), &Device::Cpu)
                    .expect("a table's shape fits its length");
                vec![("q".into(), t)]
            }
        }
    }

    /// The network's tensors with every Q negated and everything else as it is: the study's
    /// adversary, which ranks every state's actions in reverse while acting as this policy acts.
    /// A TD-MPC2 head's outputs are logits over bins symmetric about 0, so reversing their order
    /// negates the decoded value exactly; a squared-error head (TD-MPC, or a renormalised critic's
    /// last layer) and a table are negated.
    /// Refused for two-hot bins that are not symmetric (`vmin ≠ −vmax`).
    pub fn q_negated_tensors(&self) -> Result<HashMap<String, Tensor>, String> {
        let mut tensors: HashMap<String, Tensor> = self.named_tensors().into_iter().collect();
        match self {
            Self::Tdmpc(model) => {
                let c = &model.shape.config;
                // A renormalised critic's Qs are scalar, their linear layers `l<k>` (its
                // normalisations sit before each layer, so negating the last one negates Q).
                let (bins, layer) = if model.renorm_critic() {
                    (1, "l")
                } else {
                    (model.two_hot().bins, "")
                };
                if bins > 1 && c.vmin != -c.vmax {
                    return Err(format!(
                        "two-hot bins over [{}, {}] are not symmetric about 0",
                        c.vmin, c.vmax
                    ));
                }
                for i in 0..c.num_q {
                    // The output block of each Q: the highest-numbered one.
                    let last = last_block(&tensors, &format!("q{i}."), layer)
                        .ok_or_else(|| format!("no tensors of Q {i}"))?;
                    for part in ["weight", "bias"] {
                        let name = format!("q{i}.{layer}{last}.{part}");
                        let t = &tensors[&name];
                        // Outputs are the first axis of a weight [out, in] and of a bias [out].
                        let flipped = if bins > 1 {
                            let order: Vec<u32> = (0..bins as u32).rev().collect();
                            let order =
                                Tensor::new(order.as_slice(), t.device()).map_err(failed)?;
                            t.index_select(&order, 0).map_err(failed)?
                        } else {
                            t.neg().map_err(failed)?
                        };
                        tensors.insert(name, flipped);
                    }
                }
            }
            Self::Tabular { .. } => {
                let q = tensors["q"].neg().map_err(failed)?;
                tensors.insert("q".into(), q);
            }
        }
        Ok(tensors)
    }

    /// The network's tensors with π's mean negated and everything else as it is: an adversary
    /// that acts against this policy (−π(s), since tanh is odd) while its Q ranks as this one's
    /// does. Where the choice is by what following a policy returns (`cash.selection =
    /// "return"`), the Q-negated copy acts as the original and is no adversary; this one is.
    /// The output block of TD-MPC's π holds the pre-tanh mean in its first `act_dim` rows.
    /// Refused for a table, which acts by its Q.
    pub fn acts_negated_tensors(&self) -> Result<HashMap<String, Tensor>, String> {
        let Self::Tdmpc(model) = self else {
            return Err("a table acts by its Q: negate its Q instead".into());
        };
        let mut tensors: HashMap<String, Tensor> = self.named_tensors().into_iter().collect();
        let last = last_block(&tensors, "policy.", "").ok_or("no tensors of π")?;
        let a = model.shape.act_dim;
        for part in ["weight", "bias"] {
            let name = format!("policy.{last}.{part}");
            let t = &tensors[&name];
            let rows = t.dim(0).map_err(failed)?;
            let mean = t.narrow(0, 0, a).map_err(failed)?.neg().map_err(failed)?;
            let rest = t.narrow(0, a, rows - a).map_err(failed)?;
            let flipped = Tensor::cat(&[&mean, &rest], 0).map_err(failed)?;
            tensors.insert(name, flipped);
        }
        Ok(tensors)
    }

    /// Q_c(state, a_k) for each of the `k` candidates (`candidates` row-major `[k, action_dim]`),
    /// appended to `out`: a TD-MPC ensemble's mean less `pessimism` times its members' standard
    /// deviation ([`WorldModel::q_lower`]; 0: the mean).
    /// A table has one Q and ignores it. Shapes and ranges are the query's to validate.
    pub fn q_values(
        &self,
        state: &[f32],
        candidates: &[f32],
        k: usize,
        pessimism: f64,
        out: &mut Vec<f64>,
    ) -> cash_model::Result<()> {
        match self {
            Self::Tdmpc(model) => {
                let obs = Tensor::from_slice(state, (1, state.len()), &Device::Cpu)?;
                let z = model.encode(&obs)?;
                let z = z.broadcast_as((k, z.dim(1)?))?.contiguous()?;
                let a = Tensor::from_slice(candidates, (k, candidates.len() / k), &Device::Cpu)?;
                let mean = model.q_lower(&z, &a, pessimism)?;
                out.extend(
                    mean.squeeze(D::Minus1)?
                        .to_vec1::<f32>()?
                        .into_iter()
                        .map(f64::from),
                );
            }
            Self::Tabular { actions, q } => {
                let row = state[0] as usize * actions;
                out.extend(candidates.iter().map(|&a| f64::from(q[row + a as usize])));
            }
        }
        Ok(())
    }

    /// The policy's action at `state` into `out` (deterministic: π's mean in [-1, 1] for TD-MPC,
    /// the greedy action index for a table).
    pub fn act(&self, state: &[f32], out: &mut [f32]) -> cash_model::Result<()> {
        out.copy_from_slice(&self.act_rows(state, 1)?);
        Ok(())
    }

    /// [`Self::act`] at each of `n` states (`states` row-major): `[n, action_dim]`, row-major.
    pub fn act_rows(&self, states: &[f32], n: usize) -> cash_model::Result<Vec<f32>> {
        match self {
            Self::Tdmpc(model) => {
                let obs = Tensor::from_slice(states, (n, states.len() / n), &Device::Cpu)?;
                Ok(model
                    .pi_mean(&model.encode(&obs)?)?
                    .flatten_all()?
                    .to_vec1::<f32>()?)
            }
            Self::Tabular { actions, q } => Ok(states
                .iter()
                .map(|&s| {
                    let row = table_row(q, *actions, s);
                    let best = (0..*actions)
                        .max_by(|&i, &j| row[i].total_cmp(&row[j]))
                        .unwrap_or(0);
                    best as f32
                })
                .collect()),
        }
    }

    /// V_c(s) = Q_c(s, π_c(s)) at each of `n` states (`states` row-major): the ensemble's mean
    /// at π's mean for TD-MPC, the row's largest value for a table.
    pub fn values(&self, states: &[f32], n: usize) -> cash_model::Result<Vec<f64>> {
        let values = match self {
            Self::Tdmpc(model) => {
                let obs = Tensor::from_slice(states, (n, states.len() / n), &Device::Cpu)?;
                let z = model.encode(&obs)?;
                model
                    .q_mean(&z, &model.pi_mean(&z)?)?
                    .flatten_all()?
                    .to_vec1::<f32>()?
            }
            Self::Tabular { actions, q } => states
                .iter()
                .map(|&s| {
                    table_row(q, *actions, s)
                        .iter()
                        .copied()
                        .fold(f32::NEG_INFINITY, f32::max)
                })
                .collect(),
        };
        Ok(values.into_iter().map(f64::from).collect())
    }
}

/// State `s`'s row of a table of `actions` values per state.
fn table_row(q: &[f32], actions: usize, s: f32) -> &[f32] {
    &q[s as usize * actions..][..actions]
}

/// The network kind of a run's online policy.
pub fn online_kind(config: &RunConfig) -> anyhow::Result<NetworkKind> {
    let env =
        cash_sim::make(config.env.id, config.env.action_repeat).map_err(anyhow::Error::msg)?;
    online_kind_for(config, env.spec())
}

/// The network kind of a run's online policy on environments of `spec` (a caller that has one).
pub fn online_kind_for(
    config: &RunConfig,
    spec: &cash_sim::EnvSpec,
) -> anyhow::Result<NetworkKind> {
    match config.learner.algorithm {
        Algorithm::Tdmpc => Ok(NetworkKind::Tdmpc {
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
            config: Box::new(config.tdmpc.clone()),
        }),
        Algorithm::Sac | Algorithm::Loop => anyhow::bail!(
            "learner.algorithm: the cache stores TD-MPC policies so far (it ranks policies by \
             their Q over the state); use \"tdmpc\""
        ),
    }
}
