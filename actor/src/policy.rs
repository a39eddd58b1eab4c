//! The actor's copy of the policy: loaded from the flat parameters the learner publishes, and
//! asked for actions in the environment's bounds.

use cash_model::flat::{self, FlatLayout};
use cash_model::sac::{Policy, SacShape};
use cash_model::{Device, Tensor};
use cash_proto::services::{ParamsIn, ServiceError};
use cash_proto::{ParamsHeader, RunConfig};
use cash_sim::EnvSpec;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

/// The latest policy this actor received, with what it knows of the learner's progress.
pub(crate) struct ActorPolicy {
    policy: Policy,
    layout: FlatLayout,
    low: Vec<f32>,
    high: Vec<f32>,
    /// Header of the parameters in use; `None` until the first set arrived.
    pub(crate) header: Option<ParamsHeader>,
}

impl ActorPolicy {
    pub(crate) fn new(config: &RunConfig, spec: &EnvSpec) -> anyhow::Result<Self> {
        let shape = SacShape::from_config(spec.obs_dim, spec.act_dim, &config.sac);
        let policy = Policy::new(&shape, 0, &Device::Cpu)?;
        let layout = policy.layout();
        Ok(Self {
            policy,
            layout,
            low: spec.action_low.clone(),
            high: spec.action_high.clone(),
            header: None,
        })
    }

    /// Takes a published parameter set; a mismatched or non-finite one is refused and the
    /// policy in use is kept.
    pub(crate) fn load(&mut self, header: &ParamsHeader, params: &[f32]) -> anyhow::Result<()> {
        header.validate(self.layout.hash(), self.layout.len(), params.len())?;
        flat::import(&self.layout, self.policy.vars(), params)?;
        self.header = Some(*header);
        Ok(())
    }

    /// Takes the newest parameter set waiting on `params`, if any; a refused one is logged and the
    /// policy in use kept.
    pub(crate) fn take_latest(&mut self, params: &ParamsIn) -> Result<(), ServiceError> {
        if let Some(Err(e)) = params.latest(|h, p| self.load(h, p))? {
            tracing::error!(error = %e, "parameters refused; keeping the policy in use");
        }
        Ok(())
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
        let act_dim = self.low.len();
        let obs = Tensor::from_slice(obs, (n, obs.len() / n), &Device::Cpu)?;
        let unit = if deterministic {
            self.policy.mean_action(&obs)?
        } else {
            let eps: Vec<f32> = (0..n * act_dim)
                .map(|_| StandardNormal.sample(rng))
                .collect();
            self.policy
                .sample(&obs, &Tensor::from_vec(eps, (n, act_dim), &Device::Cpu)?)?
                .0
        };
        let unit = unit.flatten_all()?.to_vec1::<f32>()?;
        for (i, (o, u)) in out.iter_mut().zip(unit).enumerate() {
            let (lo, hi) = (self.low[i % act_dim], self.high[i % act_dim]);
            *o = lo + (u + 1.0) * 0.5 * (hi - lo);
        }
        Ok(())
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
        flat::export(p.policy.vars(), &mut params).unwrap();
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
