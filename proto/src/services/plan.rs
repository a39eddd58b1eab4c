//! The plan service (actors → planner → actors): iceoryx2 request-response, an observation slice
//! per request and an action slice per response, with two events beside it — `cash/plan/ready`
//! (a client sent; wakes the planner) and `cash/plan/answered` (the planner answered; wakes the
//! clients, each of which then looks at its own pending response).

use std::time::{Duration, Instant};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;

use super::{ctx, ready_event, service_name, Ipc, ServiceError, Sizing, Wake, WakeListener};
use crate::messages::{PlanRefusal, PlanRequestHeader, PlanResponseHeader, MAX_PLAN_ENVS};

/// Service name of the plan service.
pub const PLAN: &str = "cash/plan";
/// How long a client waits for a planner to connect before it reports that none is there.
const NO_PLANNER_GRACE: Duration = Duration::from_millis(200);
/// Suffix of the event the planner raises after answering.
const ANSWERED: &str = "/answered";

type PlanFactory = iceoryx2::service::port_factory::request_response::PortFactory<
    Ipc,
    [f32],
    PlanRequestHeader,
    [f32],
    PlanResponseHeader,
>;

/// A request as the planner holds it until it answers.
pub type PlanRequest = ActiveRequest<Ipc, [f32], PlanRequestHeader, [f32], PlanResponseHeader>;

fn plan_service(node: &Node<Ipc>, sizing: Sizing) -> Result<PlanFactory, ServiceError> {
    node.service_builder(&service_name(PLAN)?)
        .request_response::<[f32], [f32]>()
        .request_user_header::<PlanRequestHeader>()
        .response_user_header::<PlanResponseHeader>()
        .max_nodes(sizing.max_nodes())
        .max_clients(Sizing::with_restarts(sizing.actors))
        // The planner, and a restarted planner while its dead predecessor is not yet cleaned.
        .max_servers(2)
        // An actor waits for its answer before it asks again.
        .max_active_requests_per_client(1)
        .max_response_buffer_size(1)
        .max_borrowed_responses_per_pending_response(1)
        .enable_safe_overflow_for_requests(false)
        .enable_safe_overflow_for_responses(false)
        .open_or_create()
        .map_err(ctx(format!("opening service {PLAN}")))
}

fn answered_event(
    node: &Node<Ipc>,
    sizing: Sizing,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, ServiceError> {
    let name = format!("{PLAN}{ANSWERED}");
    node.service_builder(&service_name(&name)?)
        .event()
        .max_nodes(sizing.max_nodes())
        .max_notifiers(2)
        .max_listeners(Sizing::with_restarts(sizing.actors))
        .open_or_create()
        .map_err(ctx(format!("opening event service {name}")))
}

/// Actor side: asks the planner for the actions of its environment batch.
pub struct PlanClient {
    client: Client<Ipc, [f32], PlanRequestHeader, [f32], PlanResponseHeader>,
    wake_planner: Wake,
    answered: WakeListener,
    waitset: WaitSet<Ipc>,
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
        let client = plan_service(node, sizing)?
            .client_builder()
            .initial_max_slice_len(envs * obs_dim)
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(ctx("creating plan client"))?;
        let notifier = ready_event(node, PLAN, sizing, Sizing::with_restarts(sizing.actors), 2)?
            .notifier_builder()
            .create()
            .map_err(ctx("creating plan notifier"))?;
        let listener = answered_event(node, sizing)?
            .listener_builder()
            .create()
            .map_err(ctx("creating plan-answered listener"))?;
        let waitset = WaitSetBuilder::new()
            .create::<Ipc>()
            .map_err(ctx("creating the plan client's wait set"))?;
        Ok(Self {
            client,
            wake_planner: Wake { notifier },
            answered: WakeListener { listener },
            waitset,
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
        explore: bool,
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
        let mut request = self
            .client
            .loan_slice_uninit(obs.len())
            .map_err(ctx("loaning a plan request"))?;
        *request.user_header_mut() = PlanRequestHeader {
            layout_version: crate::LAYOUT_VERSION,
            obs_dim: self.obs_dim as u32,
            envs: envs as u32,
            reset_mask,
            actor: self.actor,
            explore: u32::from(explore),
            env_steps,
        };
        let pending = request
            .write_from_slice(obs)
            .send()
            .map_err(ctx("sending a plan request"))?;
        self.wake_planner.notify();
        self.await_answer(&pending, envs, actions, timeout)
    }

    fn await_answer(
        &self,
        pending: &PendingResponse<Ipc, [f32], PlanRequestHeader, [f32], PlanResponseHeader>,
        envs: usize,
        actions: &mut [f32],
        timeout: Duration,
    ) -> Result<PlanAnswer, ServiceError> {
        let _guard = self
            .waitset
            .attach_notification(self.answered.port())
            .map_err(ctx("attaching the plan-answered listener"))?;
        let started = Instant::now();
        loop {
            if let Some(response) = pending.receive().map_err(ctx("receiving a plan"))? {
                let header = *response.user_header();
                if let Some(refusal) = PlanRefusal::from_status(header.status) {
                    return Err(ServiceError::Iceoryx {
                        what: "plan request".into(),
                        detail: format!("the planner refused it: {refusal:?}"),
                    });
                }
                let want = envs * self.act_dim;
                if header.act_dim as usize != self.act_dim || response.payload().len() != want {
                    return Err(ServiceError::Iceoryx {
                        what: "plan response".into(),
                        detail: format!(
                            "{} values of act_dim {}, expected {want} of act_dim {}",
                            response.payload().len(),
                            header.act_dim,
                            self.act_dim
                        ),
                    });
                }
                actions[..want].copy_from_slice(response.payload());
                return Ok(PlanAnswer {
                    params_version: header.params_version,
                });
            }
            // A request sent while no planner was connected reaches no one: say so at once.
            if pending.number_of_server_connections() == 0 && started.elapsed() > NO_PLANNER_GRACE {
                return Err(ServiceError::Iceoryx {
                    what: "plan request".into(),
                    detail: "no planner is connected".into(),
                });
            }
            let left = timeout.saturating_sub(started.elapsed());
            if left.is_zero() {
                return Err(ServiceError::Iceoryx {
                    what: "plan request".into(),
                    detail: format!(
                        "no answer within {timeout:?} ({} planner connected)",
                        pending.number_of_server_connections()
                    ),
                });
            }
            if !super::sleep_until_woken(&self.waitset, left.min(Duration::from_millis(50)))? {
                return Err(ServiceError::Iceoryx {
                    what: "plan request".into(),
                    detail: "interrupted by a stop signal".into(),
                });
            }
            self.answered.clear();
        }
    }
}

/// Planner side.
pub struct PlanServer {
    server: Server<Ipc, [f32], PlanRequestHeader, [f32], PlanResponseHeader>,
    /// Wakes when a client sent a request.
    pub ready: WakeListener,
    answered: Wake,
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
        let server = plan_service(node, sizing)?
            .server_builder()
            .initial_max_slice_len(max_envs.max(1) * act_dim)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ctx("creating plan server"))?;
        let listener = ready_event(node, PLAN, sizing, Sizing::with_restarts(sizing.actors), 2)?
            .listener_builder()
            .create()
            .map_err(ctx("creating plan listener"))?;
        let notifier = answered_event(node, sizing)?
            .notifier_builder()
            .create()
            .map_err(ctx("creating plan-answered notifier"))?;
        Ok(Self {
            server,
            ready: WakeListener { listener },
            answered: Wake { notifier },
            act_dim,
        })
    }

    /// Every request waiting now, in arrival order.
    pub fn receive_all(&self) -> Result<Vec<PlanRequest>, ServiceError> {
        let mut all = Vec::new();
        while let Some(request) = self
            .server
            .receive()
            .map_err(ctx("receiving plan requests"))?
        {
            all.push(request);
        }
        Ok(all)
    }

    /// Answers `request` with `actions` (`envs × act_dim`), or refuses it.
    pub fn answer(
        &self,
        request: PlanRequest,
        answer: Result<&[f32], PlanRefusal>,
        params_version: u64,
    ) -> Result<(), ServiceError> {
        let envs = request.user_header().envs;
        let actions: &[f32] = answer.unwrap_or(&[]);
        let mut response = request
            .loan_slice_uninit(actions.len())
            .map_err(ctx("loaning a plan response"))?;
        *response.user_header_mut() = PlanResponseHeader {
            layout_version: crate::LAYOUT_VERSION,
            status: answer.err().map_or(0, |r| r as u32),
            act_dim: self.act_dim as u32,
            envs,
            params_version,
        };
        response
            .write_from_slice(actions)
            .send()
            .map_err(ctx("sending a plan response"))?;
        Ok(())
    }

    /// Wakes the clients after a round of answers.
    pub fn notify_answered(&self) {
        self.answered.notify();
    }
}
