//! The actor's copy of the policy: loaded from the flat parameters the learner publishes (SAC's
//! policy; TD-MPC's whole world model, whose π acts on the encoded observation; or LOOP's
//! policy, Q₁ and ensemble), and asked for actions in the environment's bounds.

use cash_model::flat::{self, FlatLayout};
use cash_model::loop_sac::LoopNetworks;
use cash_model::sac::{Policy, SacShape};
use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::{standard_normal, Device, Tensor};
use cash_proto::config::Algorithm;
use cash_proto::services::{ParamsIn, ServiceError};
use cash_proto::{ParamsHeader, RunConfig};
use cash_sim::EnvSpec;
use rand::rngs::StdRng;

/// The latest policy this actor received, with what it knows of the learner's progress.
pub(crate) struct ActorPolicy {
    net: Net,
    layout: FlatLayout,
    /// The environment's shapes and action bounds.
    spec: EnvSpec,
    /// Header of the parameters in use; `None` until the first set arrived.
    pub(crate) header: Option<ParamsHeader>,
}

/// The network that acts.
enum Net {
    Sac(Policy),
    Tdmpc(Box<WorldModel>),
    Loop(Box<LoopNetworks>),
}

impl ActorPolicy {
    pub(crate) fn new(config: &RunConfig, spec: &EnvSpec) -> anyhow::Result<Self> {
        let net = match config.learner.algorithm {
            Algorithm::Sac => {
                let shape = SacShape::from_config(spec.obs_dim, spec.act_dim, &config.sac);
                Net::Sac(Policy::new(&shape, 0, &Device::Cpu)?)
            }
            Algorithm::Tdmpc => {
                let shape = TdmpcShape {
                    obs_dim: spec.obs_dim,
                    act_dim: spec.act_dim,
                    config: config.tdmpc.clone(),
                };
                Net::Tdmpc(Box::new(WorldModel::new(&shape, 0, &Device::Cpu)?))
            }
            Algorithm::Loop => Net::Loop(Box::new(LoopNetworks::from_config(
                spec.obs_dim,
                spec.act_dim,
                &config.sac,
                &config.loop_sac,
                &Device::Cpu,
            )?)),
        };
        let layout = match &net {
            Net::Sac(p) => p.layout(),
            Net::Tdmpc(m) => m.layout(),
            Net::Loop(n) => n.layout(),
        };
        Ok(Self {
            net,
            layout,
            spec: spec.clone(),
            header: None,
        })
    }

    /// Takes a published parameter set; a mismatched or non-finite one is refused and the
    /// policy in use is kept.
    pub(crate) fn load(&mut self, header: &ParamsHeader, params: &[f32]) -> anyhow::Result<()> {
        match &self.net {
            Net::Sac(p) => flat::import_published(&self.layout, p.vars(), header, params)?,
            Net::Tdmpc(m) => flat::import_published(&self.layout, m.layout_vars(), header, params)?,
            Net::Loop(n) => flat::import_published(&self.layout, n.layout_vars(), header, params)?,
        }
        self.header = Some(*header);
        Ok(())
    }

    /// Takes TD-MPC's world model from a learner checkpoint (the set the learner would publish
    /// from it); a checkpoint of other shapes is refused, naming the tensor. (SAC's and LOOP's
    /// checkpoints hold their critics in training form; only the tools need this, for TD-MPC.)
    pub(crate) fn load_checkpoint(
        &mut self,
        ckpt: &cash_model::checkpoint::Checkpoint,
    ) -> anyhow::Result<()> {
        let Net::Tdmpc(model) = &self.net else {
            anyhow::bail!("only a TD-MPC run's world model is read from a checkpoint here");
        };
        Ok(model.load_published(ckpt)?)
    }

    /// Takes the newest parameter set waiting on `params`, if any; a refused one is logged and the
    /// policy in use kept.
    pub(crate) fn take_latest(&mut self, params: &ParamsIn) -> Result<(), ServiceError> {
        if let Some(Err(e)) = params.latest(|h, p| self.load(h, p))? {
            tracing::error!(error = %e, "parameters refused; keeping the policy in use");
        }
        Ok(())
    }

    /// Dimensions of an action.
    pub(crate) fn act_dim(&self) -> usize {
        self.spec.act_dim
    }

    /// Actions for a `[n, obs_dim]` batch, written into `out` in the environment's bounds:
    /// sampled from π, or its mean when `deterministic`.
    pub(crate) fn act(
        &self,
        obs: &[f32],
        n: usize,
        deterministic: bool,
        rng: &mut StdRng,
        out: &mut [f32],
    ) -> anyhow::Result<()> {
        let unit = self.act_unit(obs, n, deterministic, rng)?;
        self.spec.to_bounds(&unit, out);
        Ok(())
    }

    /// Actions for a `[n, obs_dim]` batch in the networks' units ([-1, 1]), row-major.
    pub(crate) fn act_unit(
        &self,
        obs: &[f32],
        n: usize,
        deterministic: bool,
        rng: &mut StdRng,
    ) -> anyhow::Result<Vec<f32>> {
        let act_dim = self.spec.act_dim;
        let obs = Tensor::from_slice(obs, (n, obs.len() / n), &Device::Cpu)?;
        let unit = match &self.net {
            Net::Sac(p) if deterministic => p.mean_action(&obs)?,
            Net::Sac(p) => p.sample(&obs, &standard_normal(rng, &[n, act_dim])?)?.0,
            Net::Loop(l) if deterministic => l.policy.mean_action(&obs)?,
            Net::Loop(l) => {
                l.policy
                    .sample(&obs, &standard_normal(rng, &[n, act_dim])?)?
                    .0
            }
            Net::Tdmpc(m) if deterministic => m.pi_mean(&m.encode(&obs)?)?,
            Net::Tdmpc(m) => {
                m.pi(&m.encode(&obs)?, &standard_normal(rng, &[n, act_dim])?)?
                    .action
            }
        };
        Ok(unit.flatten_all()?.to_vec1::<f32>()?)
    }

    /// The online value V(s) = Q(s, π(s)) of each observation of a `[n, obs_dim]` batch at π's
    /// mean action: TD-MPC's ensemble mean Q, or LOOP's Q₁ (SAC's published parameters hold no
    /// Q).
    pub(crate) fn values(&self, obs: &[f32], n: usize) -> anyhow::Result<Vec<f64>> {
        let obs = Tensor::from_slice(obs, (n, obs.len() / n), &Device::Cpu)?;
        let q = match &self.net {
            Net::Tdmpc(m) => {
                let z = m.encode(&obs)?;
                m.q_mean(&z, &m.pi_mean(&z)?)?
            }
            Net::Loop(l) => l.q1(&obs, &l.policy.mean_action(&obs)?)?,
            Net::Sac(_) => {
                anyhow::bail!("values need a published Q; SAC publishes its policy alone")
            }
        };
        Ok(q.flatten_all()?
            .to_vec1::<f32>()?
            .into_iter()
            .map(f64::from)
            .collect())
    }

    /// Sets every parameter to a small random value (tests: a network whose heads are not the
    /// zero-initialised ones of TD-MPC2).
    #[cfg(test)]
    pub(crate) fn randomise(&mut self, seed: u64) {
        use rand::{Rng, SeedableRng};
        let mut rng = StdRng::seed_from_u64(seed);
        let params: Vec<f32> = (0..self.layout.len())
            .map(|_| rng.random_range(-0.3..0.3))
            .collect();
        let vars = match &self.net {
            Net::Sac(p) => p.vars().into_iter().collect::<Vec<_>>(),
            Net::Tdmpc(m) => m.layout_vars(),
            Net::Loop(l) => l.layout_vars(),
        };
        flat::import(&self.layout, vars, &params).unwrap();
    }

    /// TD-MPC's world model as the learner's checkpoint names it (tests: a run directory).
    #[cfg(test)]
    pub(crate) fn named_tensors(&self) -> Vec<(String, cash_model::Tensor)> {
        let Net::Tdmpc(m) = &self.net else {
            panic!("a TD-MPC policy")
        };
        m.named_published_vars()
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cash_model::flat;
    use rand::SeedableRng;

    #[test]
    fn non_finite_or_mismatched_parameters_are_refused_and_the_old_policy_kept() {
        let config = RunConfig::default();
        let spec = cash_sim::make(config.env.id, config.env.action_repeat)
            .unwrap()
            .spec()
            .clone();
        let mut p = ActorPolicy::new(&config, &spec).unwrap();
        let mut params = Vec::new();
        let Net::Sac(policy) = &p.net else {
            unreachable!("the default config trains SAC")
        };
        flat::export(policy.vars(), &mut params).unwrap();
        let header = ParamsHeader {
            layout_hash: p.layout.hash(),
            len: params.len() as u32,
            ..Default::default()
        };
        p.load(&header, &params).unwrap();
        let obs = [1.0, 0.0, 0.0];
        let mut rng = StdRng::seed_from_u64(0);
        let mut before = [0.0];
        p.act(&obs, 1, true, &mut rng, &mut before).unwrap();

        let mut bad = params.clone();
        bad[7] = f32::NAN;
        let err = p.load(&header, &bad).unwrap_err().to_string();
        assert!(err.contains("not finite"), "{err}");
        let other = ParamsHeader {
            layout_hash: 1,
            ..header
        };
        let err = p.load(&other, &params).unwrap_err().to_string();
        assert!(err.contains("layout_hash"), "{err}");
        let mut after = [0.0];
        p.act(&obs, 1, true, &mut rng, &mut after).unwrap();
        assert_eq!(before, after);
        assert!((-2.0..=2.0).contains(&after[0]));
    }
}
