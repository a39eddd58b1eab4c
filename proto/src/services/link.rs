//! What the host-to-host link process (`cash-link`) holds on its host.
//!
//! It opens every service it carries with the run's own settings before iceoryx2's link looks at
//! them: the link mirrors a service that a peer offers and this host lacks with iceoryx2's
//! default settings, which the run's processes then could not open with theirs (their bounds
//! exceed the defaults, or fall short of them). It listens on the event beside each carried
//! service, so that it wakes when a process of this host published, and it notifies that event
//! after it delivered samples from another host, so that this host's readers wake. The events
//! themselves do not cross: a wake-up that overtook its sample on the way would find nothing.

use std::any::Any;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;

use super::{
    ctx, metrics_ready, metrics_service, params_ready, params_service, service_name,
    transitions_ready, transitions_service, EventFactory, Ipc, ServiceError, Sizing, METRICS,
    PARAMS, TRANSITIONS,
};

/// Service of the wake-up from the link's zenoh side (a sample or an offer arrived from another
/// host), forwarded to the link's wait set by its own thread.
pub const LINK_WAKE: &str = "cash/link/wake";

/// One carried service's event, as the link uses it.
struct CarriedEvent {
    listener: Listener<Ipc>,
    notifier: Notifier<Ipc>,
}

/// The link's hold on its host's side of the carried services.
pub struct LinkPorts {
    /// The port factories of the carried services, held only to keep each open with the run's
    /// settings for as long as the link runs.
    _services: Vec<Box<dyn Any>>,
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
            let (service, event): (Box<dyn Any>, EventFactory) = match name.as_str() {
                TRANSITIONS => (
                    Box::new(transitions_service(node, sizing)?),
                    transitions_ready(node, sizing)?,
                ),
                PARAMS => (
                    Box::new(params_service(node, sizing)?),
                    params_ready(node, sizing)?,
                ),
                METRICS => (
                    Box::new(metrics_service(node, sizing)?),
                    metrics_ready(node, sizing)?,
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
            events.push(CarriedEvent {
                listener: event
                    .listener_builder()
                    .create()
                    .map_err(ctx(format!("creating the link's listener on {name}")))?,
                notifier: event
                    .notifier_builder()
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

    /// Consumes every pending notification; returns whether the zenoh side woke the link (so
    /// that samples from another host may have come in).
    pub fn take_wakes(&self) -> Result<bool, ServiceError> {
        for e in &self.events {
            e.listener
                .try_wait(|_| {})
                .map_err(ctx("reading the link's notifications"))?;
        }
        let mut remote = false;
        self.remote_wake
            .try_wait(|_| remote = true)
            .map_err(ctx("reading the link's wake"))?;
        Ok(remote)
    }

    /// Wakes this host's readers of every carried service (after the link delivered samples
    /// from another host). The link's own listeners hear it too: one more cycle, which finds
    /// nothing from the zenoh side and so wakes no one again.
    pub fn wake_readers(&self) {
        for e in &self.events {
            if let Err(e) = e.notifier.notify() {
                tracing::warn!(error = ?e, "link notification failed");
            }
        }
    }
}

fn open_link_wake(node: &Node<Ipc>) -> Result<EventFactory, ServiceError> {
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
