//! What the host-to-host link process (`cash-link`) holds on its host.
//!
//! It opens every service it carries with the run's own settings before iceoryx2's link looks at
//! them: the link mirrors a service that a peer offers and this host lacks with iceoryx2's
//! default settings, which the run's processes then could not open with theirs (their bounds
//! exceed the defaults, or fall short of them). It listens on the event beside each carried
//! service, so that it wakes when a process of this host published, and it notifies that event
//! after it delivered samples from another host, so that this host's readers wake. The events
//! themselves do not cross: a wake-up that overtook its sample on the way would find nothing.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;

use super::{
    ctx, metrics_service, params_service, ready_event, service_name, transitions_service, Ipc,
    ServiceError, Sizing, METRICS, PARAMS, TRANSITIONS,
};

/// Service of the wake-up from the link's zenoh side (a sample or an offer arrived from another
/// host), forwarded to the link's wait set by its own thread.
pub const LINK_WAKE: &str = "cash/link/wake";

/// Event id of the notifications the link sends itself, so that its own wake-ups of this
/// host's readers do not wake it again. Processes notify with the default id 0.
const LINK_EVENT: usize = 1;

/// One carried service's event, as the link uses it.
struct CarriedEvent {
    listener: Listener<Ipc>,
    notifier: Notifier<Ipc>,
}

/// The port factories of the services a link carries; they keep each service open with the
/// run's settings for as long as the link runs.
enum Carried {
    Transitions(#[allow(dead_code)] super::TransitionsFactory),
    Params(#[allow(dead_code)] super::ParamsFactory),
    Metrics(#[allow(dead_code)] super::MetricsFactory),
}

/// The link's hold on its host's side of the carried services.
pub struct LinkPorts {
    _services: Vec<Carried>,
    events: Vec<CarriedEvent>,
    remote_wake: Listener<Ipc>,
}

impl LinkPorts {
    /// Opens `services` (names among `TRANSITIONS`, `PARAMS`, `METRICS`; the run config
    /// validated them) with the run's settings, and the link's wake service.
    pub fn open(
        node: &Node<Ipc>,
        sizing: Sizing,
        services: &[String],
    ) -> Result<Self, ServiceError> {
        let mut carried = Vec::new();
        let mut events = Vec::new();
        for name in services {
            let (service, writers, readers) = match name.as_str() {
                TRANSITIONS => (
                    Carried::Transitions(transitions_service(node, sizing)?),
                    sizing.transition_writers(),
                    sizing.transition_readers(),
                ),
                PARAMS => (
                    Carried::Params(params_service(node, sizing)?),
                    sizing.params_writers(),
                    sizing.params_subscribers(),
                ),
                METRICS => (
                    Carried::Metrics(metrics_service(node, sizing)?),
                    sizing.metrics_writers(),
                    sizing.metrics_readers(),
                ),
                other => {
                    return Err(ServiceError::Iceoryx {
                        what: format!("linking service {other:?}"),
                        detail:
                            "a link carries only cash/transitions, cash/params and cash/metrics"
                                .into(),
                    })
                }
            };
            let event = ready_event(node, name, sizing, writers, readers)?;
            events.push(CarriedEvent {
                listener: event
                    .listener_builder()
                    .create()
                    .map_err(ctx(format!("creating the link's listener on {name}")))?,
                notifier: event
                    .notifier_builder()
                    .default_event_id(EventId::new(LINK_EVENT))
                    .create()
                    .map_err(ctx(format!("creating the link's notifier on {name}")))?,
            });
            carried.push(service);
        }
        let remote_wake = open_link_wake(node)?
            .listener_builder()
            .create()
            .map_err(ctx("creating the link's wake listener"))?;
        Ok(Self {
            _services: carried,
            events,
            remote_wake,
        })
    }

    /// Every listener the link's wait set attaches: one per carried service, and the wake from
    /// the zenoh side.
    pub fn listeners(&self) -> impl Iterator<Item = &Listener<Ipc>> {
        self.events
            .iter()
            .map(|e| &e.listener)
            .chain(std::iter::once(&self.remote_wake))
    }

    /// Consumes every pending notification; returns whether a process of this host published
    /// (a notification the link did not send itself) and whether the zenoh side woke the link.
    pub fn take_wakes(&self) -> Result<(bool, bool), ServiceError> {
        let mut local = false;
        for e in &self.events {
            e.listener
                .try_wait(|activation| local |= activation.id != EventId::new(LINK_EVENT))
                .map_err(ctx("reading the link's notifications"))?;
        }
        let mut remote = false;
        self.remote_wake
            .try_wait(|_| remote = true)
            .map_err(ctx("reading the link's wake"))?;
        Ok((local, remote))
    }

    /// Wakes this host's readers of every carried service (after the link delivered samples
    /// from another host).
    pub fn wake_readers(&self) {
        for e in &self.events {
            if let Err(e) = e.notifier.notify() {
                tracing::warn!(error = ?e, "link notification failed");
            }
        }
    }
}

fn open_link_wake(
    node: &Node<Ipc>,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, ServiceError> {
    node.service_builder(&service_name(LINK_WAKE)?)
        .event()
        .max_notifiers(2)
        .max_listeners(2)
        .open_or_create()
        .map_err(ctx(format!("opening event service {LINK_WAKE}")))
}

/// The notifier of the link's wake service, for the thread that forwards the zenoh side's
/// wake-ups (it makes its own node: iceoryx2's inter-process ports stay on their thread).
pub struct LinkWakeNotifier {
    notifier: Notifier<Ipc>,
    _node: Node<Ipc>,
}

impl LinkWakeNotifier {
    /// Opens it in `scope` (from the forwarding thread).
    pub fn open(scope: &crate::scope::RunScope) -> Result<Self, ServiceError> {
        let node = super::node(scope, "link-wake")?;
        let notifier = open_link_wake(&node)?
            .notifier_builder()
            .create()
            .map_err(ctx("creating the link's wake notifier"))?;
        Ok(Self {
            notifier,
            _node: node,
        })
    }

    /// Wakes the link's wait set.
    pub fn notify(&self) {
        if let Err(e) = self.notifier.notify() {
            tracing::warn!(error = ?e, "link wake failed");
        }
    }
}
