//! The plan service (actors → planner → actors): an observation slice per request and an action
//! slice per response, over the run's request-response transport ([`super::rpc`]).

use std::time::Duration;

use super::rpc::{Request, RpcClient, RpcServer, RpcSpec};
use super::{Ipc, ServiceError, Sizing, WakeListener};
use crate::messages::{
    PlanPurpose, PlanRefusal, PlanRequestHeader, PlanResponseHeader, MAX_PLAN_ENVS,
};
use iceoryx2::prelude::Node;

/// Service name of the plan service.
pub const PLAN: &str = "cash/plan";

fn spec(sizing: Sizing) -> RpcSpec {
    RpcSpec {
        name: PLAN,
        what: "plan request",
        clients: Sizing::with_restarts(sizing.actors),
    }
}

/// A request as the planner holds it until it answers.
pub type PlanRequest = Request<f32, PlanRequestHeader, f32, PlanResponseHeader>;

/// Actor side: asks the planner for the actions of its environment batch.
pub struct PlanClient {
    rpc: RpcClient<f32, PlanRequestHeader, f32, PlanResponseHeader>,
    obs_dim: usize,
    act_dim: usize,
    /// The most environments a request may hold (its buffers are sized for them).
    max_envs: usize,
    actor: u32,
}

/// The answer to one request.
#[derive(Debug, Clone, Copy)]
pub struct PlanAnswer {
    /// Version of the parameters the planner used.
    pub params_version: u64,
}

impl PlanClient {
    /// Opens actor `actor`'s client for batches of up to `envs` environments.
    pub fn open(
        node: &Node<Ipc>,
        sizing: Sizing,
        actor: u32,
        (obs_dim, act_dim, envs): (usize, usize, usize),
    ) -> Result<Self, ServiceError> {
        if envs > MAX_PLAN_ENVS {
            return Err(ServiceError::Iceoryx {
                what: "opening the plan client".into(),
                detail: format!(
                    "{envs} environments per actor; a plan request holds at most {MAX_PLAN_ENVS}"
                ),
            });
        }
        Ok(Self {
            rpc: RpcClient::open(node, sizing, spec(sizing), envs * obs_dim)?,
            obs_dim,
            act_dim,
            max_envs: envs,
            actor,
        })
    }

    /// Sends the observations of `envs` environments (bit i of `reset_mask`: env i was just reset)
    /// and waits for their actions, written into `actions` (`envs × act_dim`). Fails when the
    /// planner refuses the request, or gives no answer within `timeout`.
    #[allow(clippy::too_many_arguments)]
    pub fn plan(
        &self,
        obs: &[f32],
        reset_mask: u32,
        purpose: PlanPurpose,
        env_steps: u64,
        actions: &mut [f32],
        timeout: Duration,
    ) -> Result<PlanAnswer, ServiceError> {
        let envs = obs.len() / self.obs_dim;
        if envs > self.max_envs {
            return Err(ServiceError::Iceoryx {
                what: "sending a plan request".into(),
                detail: format!(
                    "{envs} environments; this client was opened for at most {}",
                    self.max_envs
                ),
            });
        }
        let header = PlanRequestHeader {
            layout_version: crate::LAYOUT_VERSION,
            obs_dim: self.obs_dim as u32,
            envs: envs as u32,
            reset_mask,
            actor: self.actor,
            purpose: purpose as u32,
            env_steps,
        };
        self.rpc.call(
            header,
            (obs.len(), |i| obs[i]),
            timeout,
            |header, payload| {
                if let Some(refusal) = PlanRefusal::from_status(header.status) {
                    return Err(self
                        .rpc
                        .error(format!("the planner refused it: {refusal:?}")));
                }
                let want = envs * self.act_dim;
                if header.act_dim as usize != self.act_dim || payload.len() != want {
                    return Err(self.rpc.error(format!(
                        "{} values of act_dim {} in the answer, expected {want} of act_dim {}",
                        payload.len(),
                        header.act_dim,
                        self.act_dim
                    )));
                }
                actions[..want].copy_from_slice(payload);
                Ok(PlanAnswer {
                    params_version: header.params_version,
                })
            },
        )
    }
}

/// Planner side.
pub struct PlanServer {
    rpc: RpcServer<f32, PlanRequestHeader, f32, PlanResponseHeader>,
    act_dim: usize,
}

impl PlanServer {
    /// Opens the planner's server for answers of up to `max_envs` environments of `act_dim`
    /// actions each.
    pub fn open(
        node: &Node<Ipc>,
        sizing: Sizing,
        act_dim: usize,
        max_envs: usize,
    ) -> Result<Self, ServiceError> {
        Ok(Self {
            rpc: RpcServer::open(node, sizing, spec(sizing), max_envs.max(1) * act_dim)?,
            act_dim,
        })
    }

    /// Wakes when a client sent a request.
    pub fn ready(&self) -> &WakeListener {
        &self.rpc.ready
    }

    /// Every request waiting now, in arrival order.
    pub fn receive_all(&self) -> Result<Vec<PlanRequest>, ServiceError> {
        self.rpc.receive_all()
    }

    /// Answers `request` with `actions` (`envs × act_dim`), or refuses it.
    pub fn answer(
        &self,
        request: PlanRequest,
        answer: Result<&[f32], PlanRefusal>,
        params_version: u64,
    ) -> Result<(), ServiceError> {
        let header = PlanResponseHeader {
            layout_version: crate::LAYOUT_VERSION,
            status: answer.err().map_or(0, |r| r as u32),
            act_dim: self.act_dim as u32,
            envs: request.user_header().envs,
            params_version,
        };
        self.rpc.answer(request, header, answer.unwrap_or(&[]))
    }

    /// Wakes the clients after a round of answers.
    pub fn notify_answered(&self) {
        self.rpc.notify_answered();
    }
}
