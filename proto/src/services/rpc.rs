//! Request-response over iceoryx2 as every query service of a run uses it (plans, cache queries):
//! a slice per request and per response with a header each, and two events beside the service —
//! `<name>/ready` (a client sent; wakes the server) and `<name>/answered` (the server answered;
//! wakes the clients, each of which then looks at its own pending response). Nothing polls.

use std::fmt::Debug;
use std::time::{Duration, Instant};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::client::Client;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;

use super::{ctx, ready_event, service_name, Ipc, ServiceError, Sizing, Wake, WakeListener};

/// How long a client waits for a server to connect before it reports that none is there.
const NO_SERVER_GRACE: Duration = Duration::from_millis(200);
/// Suffix of the event the server raises after answering.
const ANSWERED: &str = "/answered";

/// What a slice element or a header must be to travel.
pub(crate) trait Wire: Debug + ZeroCopySend + Copy + Default + 'static {}
impl<T: Debug + ZeroCopySend + Copy + Default + 'static> Wire for T {}

/// One request-response service's settings, owned by the module that defines the service.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RpcSpec {
    /// Service name.
    pub(crate) name: &'static str,
    /// What a request is, for error messages ("plan request").
    pub(crate) what: &'static str,
    /// Clients that may be connected at once (restarts included).
    pub(crate) clients: usize,
}

type Factory<Q, QH, R, RH> =
    iceoryx2::service::port_factory::request_response::PortFactory<Ipc, [Q], QH, [R], RH>;

/// A request as the server holds it until it answers.
pub(crate) type Request<Q, QH, R, RH> = ActiveRequest<Ipc, [Q], QH, [R], RH>;

fn open_service<Q: Wire, QH: Wire, R: Wire, RH: Wire>(
    node: &Node<Ipc>,
    sizing: Sizing,
    spec: RpcSpec,
) -> Result<Factory<Q, QH, R, RH>, ServiceError> {
    node.service_builder(&service_name(spec.name)?)
        .request_response::<[Q], [R]>()
        .request_user_header::<QH>()
        .response_user_header::<RH>()
        .max_nodes(sizing.max_nodes())
        .max_clients(spec.clients)
        // The server, and a restarted server while its dead predecessor is not yet cleaned.
        .max_servers(2)
        // A client waits for its answer before it asks again.
        .max_active_requests_per_client(1)
        .max_response_buffer_size(1)
        .max_borrowed_responses_per_pending_response(1)
        .enable_safe_overflow_for_requests(false)
        .enable_safe_overflow_for_responses(false)
        .open_or_create()
        .map_err(ctx(format!("opening service {}", spec.name)))
}

fn answered_event(
    node: &Node<Ipc>,
    sizing: Sizing,
    spec: RpcSpec,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, ServiceError> {
    let name = format!("{}{ANSWERED}", spec.name);
    node.service_builder(&service_name(&name)?)
        .event()
        .max_nodes(sizing.max_nodes())
        .max_notifiers(2)
        .max_listeners(spec.clients)
        .open_or_create()
        .map_err(ctx(format!("opening event service {name}")))
}

/// Client side of a request-response service.
pub(crate) struct RpcClient<Q: Wire, QH: Wire, R: Wire, RH: Wire> {
    client: Client<Ipc, [Q], QH, [R], RH>,
    wake_server: Wake,
    answered: WakeListener,
    waitset: WaitSet<Ipc>,
    spec: RpcSpec,
}

impl<Q: Wire, QH: Wire, R: Wire, RH: Wire> RpcClient<Q, QH, R, RH> {
    /// Opens a client whose requests hold up to `max_request_len` elements.
    pub(crate) fn open(
        node: &Node<Ipc>,
        sizing: Sizing,
        spec: RpcSpec,
        max_request_len: usize,
    ) -> Result<Self, ServiceError> {
        let client = open_service::<Q, QH, R, RH>(node, sizing, spec)?
            .client_builder()
            .initial_max_slice_len(max_request_len.max(1))
            .allocation_strategy(AllocationStrategy::Static)
            .create()
            .map_err(ctx(format!("creating the {} client", spec.name)))?;
        let notifier = ready_event(node, spec.name, sizing, spec.clients, 2)?
            .notifier_builder()
            .create()
            .map_err(ctx(format!("creating the {} notifier", spec.name)))?;
        let listener = answered_event(node, sizing, spec)?
            .listener_builder()
            .create()
            .map_err(ctx(format!("creating the {} answered listener", spec.name)))?;
        let waitset = WaitSetBuilder::new()
            .create::<Ipc>()
            .map_err(ctx(format!("creating the {} client's wait set", spec.name)))?;
        Ok(Self {
            client,
            wake_server: Wake { notifier },
            answered: WakeListener { listener },
            waitset,
            spec,
        })
    }

    /// The error of this service's requests.
    pub(crate) fn error(&self, detail: impl Into<String>) -> ServiceError {
        ServiceError::Iceoryx {
            what: self.spec.what.into(),
            detail: detail.into(),
        }
    }

    /// Sends a request of `len` elements, element i being `element(i)` (written straight into
    /// the loaned shared memory), with `header`, and waits up to `timeout` for the answer, which
    /// `read` turns into the result. Fails when no server is connected, none answers in time, or
    /// a stop signal arrives.
    pub(crate) fn call<T>(
        &self,
        header: QH,
        (len, element): (usize, impl FnMut(usize) -> Q),
        timeout: Duration,
        read: impl FnOnce(&RH, &[R]) -> Result<T, ServiceError>,
    ) -> Result<T, ServiceError> {
        let what = self.spec.what;
        let mut request = self
            .client
            .loan_slice_uninit(len)
            .map_err(ctx(format!("loaning a {what}")))?;
        *request.user_header_mut() = header;
        let pending = request
            .write_from_fn(element)
            .send()
            .map_err(ctx(format!("sending a {what}")))?;
        self.wake_server.notify();

        let _guard = self
            .waitset
            .attach_notification(self.answered.port())
            .map_err(ctx(format!(
                "attaching the {} answered listener",
                self.spec.name
            )))?;
        let started = Instant::now();
        loop {
            if let Some(response) = pending
                .receive()
                .map_err(ctx(format!("receiving the answer to a {what}")))?
            {
                return read(response.user_header(), response.payload());
            }
            // A request sent while no server was connected reaches no one: say so at once.
            if pending.number_of_server_connections() == 0 && started.elapsed() > NO_SERVER_GRACE {
                return Err(self.error(format!("no server of {} is connected", self.spec.name)));
            }
            let left = timeout.saturating_sub(started.elapsed());
            if left.is_zero() {
                return Err(self.error(format!(
                    "no answer within {timeout:?} ({} server connected)",
                    pending.number_of_server_connections()
                )));
            }
            if !super::sleep_until_woken(&self.waitset, left.min(Duration::from_millis(50)))? {
                return Err(self.error("interrupted by a stop signal"));
            }
            self.answered.clear();
        }
    }
}

/// Server side of a request-response service.
pub(crate) struct RpcServer<Q: Wire, QH: Wire, R: Wire, RH: Wire> {
    server: Server<Ipc, [Q], QH, [R], RH>,
    /// Wakes when a client sent a request.
    pub(crate) ready: WakeListener,
    answered: Wake,
    spec: RpcSpec,
}

impl<Q: Wire, QH: Wire, R: Wire, RH: Wire> RpcServer<Q, QH, R, RH> {
    /// Opens the server, its responses sized for `max_response_len` elements (they grow in
    /// powers of two beyond that).
    pub(crate) fn open(
        node: &Node<Ipc>,
        sizing: Sizing,
        spec: RpcSpec,
        max_response_len: usize,
    ) -> Result<Self, ServiceError> {
        let server = open_service::<Q, QH, R, RH>(node, sizing, spec)?
            .server_builder()
            .initial_max_slice_len(max_response_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ctx(format!("creating the {} server", spec.name)))?;
        let listener = ready_event(node, spec.name, sizing, spec.clients, 2)?
            .listener_builder()
            .create()
            .map_err(ctx(format!("creating the {} listener", spec.name)))?;
        let notifier = answered_event(node, sizing, spec)?
            .notifier_builder()
            .create()
            .map_err(ctx(format!("creating the {} answered notifier", spec.name)))?;
        Ok(Self {
            server,
            ready: WakeListener { listener },
            answered: Wake { notifier },
            spec,
        })
    }

    /// Every request waiting now, in arrival order.
    pub(crate) fn receive_all(&self) -> Result<Vec<Request<Q, QH, R, RH>>, ServiceError> {
        let mut all = Vec::new();
        while let Some(request) = self
            .server
            .receive()
            .map_err(ctx(format!("receiving {}s", self.spec.what)))?
        {
            all.push(request);
        }
        Ok(all)
    }

    /// Answers `request`.
    pub(crate) fn answer(
        &self,
        request: Request<Q, QH, R, RH>,
        header: RH,
        payload: &[R],
    ) -> Result<(), ServiceError> {
        let what = self.spec.what;
        let mut response = request
            .loan_slice_uninit(payload.len())
            .map_err(ctx(format!("loaning the answer to a {what}")))?;
        *response.user_header_mut() = header;
        response
            .write_from_slice(payload)
            .send()
            .map_err(ctx(format!("sending the answer to a {what}")))?;
        Ok(())
    }

    /// Wakes the clients after a round of answers.
    pub(crate) fn notify_answered(&self) {
        self.answered.notify();
    }
}
