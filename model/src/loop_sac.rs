//! What LOOP's learner publishes and its planner and actors load: SAC's policy (ARC's prior and
//! the actor's own policy), SAC's online Q₁ (ARC's terminal value) and the dynamics ensemble,
//! in one flat layout.

use candle_core::{Device, Tensor, Var};

use crate::ensemble::{DynamicsEnsemble, EnsembleShape, FrozenEnsemble};
use crate::flat::FlatLayout;
use crate::mlp::{FrozenMlp, Mlp};
use crate::sac::{q_network, FrozenPolicy, Policy, SacShape, TwinQ};
use crate::Result;

/// The published tensors of LOOP, in layout order: policy, Q₁, ensemble.
pub fn published<'a>(
    policy: &'a Policy,
    q1: &'a Mlp,
    ensemble: &'a DynamicsEnsemble,
) -> Vec<(&'a str, &'a Var)> {
    policy
        .named_vars()
        .chain(q1.named_vars())
        .chain(ensemble.named_vars())
        .collect()
}

/// LOOP's published parameters (in `nets`' layout) from a learner checkpoint: every tensor by
/// its name, except Q₁ of batch-renormalised critics (`sac.critic = "batch_renorm"`), which the
/// learner publishes with its normalisation folded into the weights: rebuilt from the
/// checkpoint's critic and folded the same way.
pub fn published_from_checkpoint(
    checkpoint: &crate::checkpoint::Checkpoint,
    nets: &LoopNetworks,
    shape: &SacShape,
    sac: &cash_proto::config::SacConfig,
) -> Result<Vec<f32>> {
    let layout = nets.layout();
    let mut flat = checkpoint.flat(&layout)?;
    if sac.critic == cash_proto::config::SacCritic::BatchRenorm {
        let settings = crate::batch_renorm::RenormSettings::from_config(sac);
        let critics = crate::sac::RenormTwinQ::new(shape, settings, 0, &Device::Cpu)?;
        let named: Vec<(String, Var)> = critics
            .named_vars()
            .map(|(n, v)| (n.to_owned(), v.clone()))
            .collect();
        checkpoint.restore_vars(&named)?;
        let mut folded = Vec::new();
        crate::flat::export(critics.q1()?.vars(), &mut folded)?;
        // Q₁'s entries are one run of the layout (policy, Q₁, ensemble).
        let mut at = 0;
        let mut start = None;
        for (name, dims) in layout.entries() {
            if name.starts_with("q1.") && start.is_none() {
                start = Some(at);
            }
            at += dims.iter().product::<usize>();
        }
        let start = start.ok_or_else(|| {
            crate::ModelError::Layout("LOOP's published layout holds no Q₁".into())
        })?;
        flat[start..start + folded.len()].copy_from_slice(&folded);
    }
    Ok(flat)
}

/// A reader's copy of LOOP's published networks.
#[derive(Debug)]
pub struct LoopNetworks {
    /// SAC's tanh-Gaussian policy.
    pub policy: Policy,
    /// SAC's first online Q network.
    pub q1: Mlp,
    /// The dynamics ensemble.
    pub ensemble: DynamicsEnsemble,
}

impl LoopNetworks {
    /// Networks of the given shapes (their values arrive with the first publication).
    pub fn new(sac: &SacShape, ensemble: &EnsembleShape, device: &Device) -> Result<Self> {
        Ok(Self {
            policy: Policy::new(sac, 0, device)?,
            q1: q_network("q1", sac, 0, device)?,
            ensemble: DynamicsEnsemble::new(ensemble, 0, device)?,
        })
    }

    /// Networks for an environment's dimensions and a run's `[sac]` and `[loop]` sections.
    pub fn from_config(
        obs_dim: usize,
        act_dim: usize,
        sac: &cash_proto::config::SacConfig,
        config: &cash_proto::config::LoopConfig,
        device: &Device,
    ) -> Result<Self> {
        let ensemble = EnsembleShape {
            obs_dim,
            act_dim,
            config: config.clone(),
        };
        Self::new(
            &SacShape::from_config(obs_dim, act_dim, sac),
            &ensemble,
            device,
        )
    }

    /// The published layout.
    pub fn layout(&self) -> FlatLayout {
        FlatLayout::of(published(&self.policy, &self.q1, &self.ensemble))
    }

    /// The published tensors in layout order.
    pub fn layout_vars(&self) -> Vec<&Var> {
        published(&self.policy, &self.q1, &self.ensemble)
            .into_iter()
            .map(|(_, v)| v)
            .collect()
    }

    /// `Q₁(s, a)` `[batch, 1]`.
    pub fn q1(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        TwinQ::value(&self.q1, obs, action)
    }

    /// Plain copies of the networks for inference (what ARC plans with): taken once per
    /// parameter set, not per plan.
    pub fn frozen(&self) -> Result<FrozenLoop> {
        Ok(FrozenLoop {
            policy: self.policy.frozen()?,
            q1: self.q1.frozen()?,
            ensemble: self.ensemble.frozen()?,
            elites: self.ensemble.elites()?,
        })
    }
}

/// A copy of LOOP's networks for inference: SAC's policy and Q₁, the ensemble and which of its
/// members are elite.
#[derive(Debug, Clone)]
pub struct FrozenLoop {
    /// SAC's policy.
    pub policy: FrozenPolicy,
    /// SAC's first online Q network.
    pub q1: FrozenMlp,
    /// The dynamics ensemble.
    pub ensemble: FrozenEnsemble,
    /// The elite members, in index order.
    pub elites: Vec<usize>,
}

impl FrozenLoop {
    /// Observation length.
    pub fn obs_dim(&self) -> usize {
        self.ensemble.obs_dim()
    }

    /// Action length.
    pub fn act_dim(&self) -> usize {
        self.policy.act_dim()
    }
}
