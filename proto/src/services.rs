//! Every iceoryx2 service of a run, with its settings in one place.
//!
//! Each data service has an event service beside it: writers `notify()` after `send()`, readers
//! attach the listener to a `WaitSet` and sleep until woken. Nothing here polls.
//!
//! Sizing follows the measured rule that a publisher preallocates
//! `max_subscribers × (buffer + borrowed) + history + loaned` chunks of its largest slice; every
//! bound below is chosen from the number of actors so that memory stays small and a restarted
//! process (whose dead predecessor still counts until cleaned) finds a free port.

use std::fmt::Debug;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;

use crate::messages::{
    MetricsSample, ParamsHeader, ProtocolError, TransitionHeader, TransitionLayout,
};
use crate::scope::RunScope;

mod cache;
mod link;
mod plan;
mod rpc;
pub use cache::{CacheAnswer, CacheClient, CacheRequest, CacheServer, CACHE};
pub use link::{LinkPorts, LinkWakeNotifier, LINK_WAKE};
pub use plan::{PlanAnswer, PlanClient, PlanRequest, PlanServer, PLAN};

/// The iceoryx2 service flavour of every process (inter-process, single-threaded ports).
pub type Ipc = ipc::Service;

/// Service name of the transitions stream (actors → learner).
pub const TRANSITIONS: &str = "cash/transitions";
/// Service name of the parameter broadcast (learner → actors, planner, cache-server).
pub const PARAMS: &str = "cash/params";
/// Service name of the metrics stream (every process → supervisor).
pub const METRICS: &str = "cash/metrics";
/// Suffix of the event service beside each data service.
const READY: &str = "/ready";

/// Samples a transitions subscriber can hold unread before the publisher has to wait.
const TRANSITION_BUFFER: usize = 256;
/// How long an actor retries a full transitions buffer before it keeps that sample for later.
const TRANSITION_BACKPRESSURE_TIMEOUT: Duration = Duration::from_secs(2);
/// Publications an actor sees after delivering a sample before it takes the sample as lost in
/// transport (in the buffer of a learner that was killed) and sends it again, with every later
/// one. Two, because the learner drains its buffer before it publishes, but a sample may arrive
/// between the drain and the publication that follows it.
const RESEND_AFTER_PUBLICATIONS: u64 = 2;
/// Confirmed sample buffers an actor keeps for reuse.
const SPARE_BUFFERS: usize = 64;
/// Unread metrics records a subscriber keeps (the newest win on overflow).
const METRICS_BUFFER: usize = 1024;
/// Ports a host-to-host link (`cash-link`) holds of each kind on every service it carries:
/// iceoryx2's link opens one publisher and one subscriber on each bridged publish-subscribe
/// service (it relays both ways); `cash-link` itself one notifier and one listener on the event
/// beside each (proto/src/services/link.rs); one port of each kind more for a restarted link.
const LINK_PORTS: usize = 2;

/// A failure to open or use a service, with what was being done.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// iceoryx2 refused an operation.
    #[error("{what}: {detail}")]
    Iceoryx {
        /// What was being done.
        what: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A peer's message was refused.
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
}

fn ctx<E: Debug>(what: impl Into<String>) -> impl FnOnce(E) -> ServiceError {
    let what = what.into();
    move |e| ServiceError::Iceoryx {
        what,
        detail: format!("{e:?}"),
    }
}

/// Bounds of a run's services, derived from its number of actors.
#[derive(Debug, Clone, Copy)]
pub struct Sizing {
    /// Actor processes of the run.
    pub actors: usize,
}

impl Sizing {
    /// Ports of one kind whose owners may be restarted: a dead predecessor still holds its port
    /// until a new node cleans it up.
    fn with_restarts(n: usize) -> usize {
        2 * n + 2
    }
    fn max_nodes(self) -> usize {
        Self::with_restarts(self.actors) + 8 + LINK_PORTS
    }
    /// Subscribers of the params service: actors plus learner-side readers (planner, cache-server, tools).
    fn params_subscribers(self) -> usize {
        Self::with_restarts(self.actors) + 4 + LINK_PORTS
    }
    /// Writers of the transitions stream: the actors (restarts included) and a link.
    fn transition_writers(self) -> usize {
        Self::with_restarts(self.actors) + LINK_PORTS
    }
    /// Readers of the transitions stream: the learner, one spare for a restarted learner or a
    /// recording tool, and a link.
    fn transition_readers(self) -> usize {
        2 + LINK_PORTS
    }
    /// Writers of the parameter broadcast: the learner, a restarted learner while its dead
    /// predecessor is not yet cleaned, and a link.
    fn params_writers(self) -> usize {
        2 + LINK_PORTS
    }
    /// Writers of the metrics stream: every process (restarts included) and a link.
    fn metrics_writers(self) -> usize {
        Self::with_restarts(self.actors + 3) + LINK_PORTS
    }
    /// Readers of the metrics stream: the supervisor, spares for dashboards and tests, a link.
    fn metrics_readers(self) -> usize {
        4 + LINK_PORTS
    }
}

/// Creates this process's node in the run's namespace.
pub fn node(scope: &RunScope, name: &str) -> Result<Node<Ipc>, ServiceError> {
    let config = scope.iceoryx_config().map_err(|e| ServiceError::Iceoryx {
        what: "iceoryx2 config".into(),
        detail: e,
    })?;
    let node_name = NodeName::new(name).map_err(ctx(format!("node name {name:?}")))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(&config)
        .create::<Ipc>()
        .map_err(ctx(format!(
            "creating node {name:?} of run {}",
            scope.run_id()
        )))
}

/// Removes the run's iceoryx2 files ([`RunScope::remove_resources`]) when no node of the run is
/// alive, or being made, any more: what iceoryx2 leaves after its last node is gone (the run's
/// global management files, a killed node's segments). Call after this process's own node is
/// dropped; returns the files removed (0 while any other node lives).
pub fn remove_run_files_if_last(scope: &RunScope) -> Result<usize, ServiceError> {
    let config = scope.iceoryx_config().map_err(|e| ServiceError::Iceoryx {
        what: "iceoryx2 config".into(),
        detail: e,
    })?;
    let mut others = 0;
    Node::<Ipc>::list(&config, |state| {
        if !matches!(state, NodeState::Dead(_)) {
            others += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(ctx(format!("listing the nodes of run {}", scope.run_id())))?;
    if others > 0 {
        return Ok(0);
    }
    scope.remove_resources().map_err(|e| ServiceError::Iceoryx {
        what: format!("removing the iceoryx2 files of run {}", scope.run_id()),
        detail: e.to_string(),
    })
}

fn service_name(name: &str) -> Result<ServiceName, ServiceError> {
    ServiceName::new(name).map_err(ctx(format!("service name {name:?}")))
}

/// Opens the wake-up event service beside data service `name`.
fn ready_event(
    node: &Node<Ipc>,
    name: &str,
    sizing: Sizing,
    notifiers: usize,
    listeners: usize,
) -> Result<EventFactory, ServiceError> {
    let full = format!("{name}{READY}");
    node.service_builder(&service_name(&full)?)
        .event()
        .max_nodes(sizing.max_nodes())
        .max_notifiers(notifiers)
        .max_listeners(listeners)
        .open_or_create()
        .map_err(ctx(format!("opening event service {full}")))
}

type EventFactory = iceoryx2::service::port_factory::event::PortFactory<Ipc>;

/// The event beside `cash/transitions`, bounded as the stream is.
fn transitions_ready(node: &Node<Ipc>, sizing: Sizing) -> Result<EventFactory, ServiceError> {
    let (writers, readers) = (sizing.transition_writers(), sizing.transition_readers());
    ready_event(node, TRANSITIONS, sizing, writers, readers)
}

/// The event beside `cash/params`, bounded as the broadcast is.
fn params_ready(node: &Node<Ipc>, sizing: Sizing) -> Result<EventFactory, ServiceError> {
    let (writers, readers) = (sizing.params_writers(), sizing.params_subscribers());
    ready_event(node, PARAMS, sizing, writers, readers)
}

/// The event beside `cash/metrics`, bounded as the stream is.
fn metrics_ready(node: &Node<Ipc>, sizing: Sizing) -> Result<EventFactory, ServiceError> {
    let (writers, readers) = (sizing.metrics_writers(), sizing.metrics_readers());
    ready_event(node, METRICS, sizing, writers, readers)
}

/// Set once a stop signal was seen, and never cleared.
///
/// Why: iceoryx2 keeps only the last signal and hands it to whichever check reads it first (its
/// `SignalHandler::last_signal` swaps the slot empty; wait sets and `Node::wait` read it the
/// same way). A check whose answer was not acted on — a plan request cut short by the signal,
/// after which the actor falls back to its policy network — ate the stop: the actor then ran on
/// with its supervisor dead. Every check goes through [`stop_requested`] and this latch instead.
static STOP_REQUESTED: AtomicBool = AtomicBool::new(false);

/// Whether SIGTERM or SIGINT arrived at any time since [`capture_stop_signals`](crate::process::capture_stop_signals); once true,
/// true for the rest of the process.
pub fn stop_requested() -> bool {
    if STOP_REQUESTED.load(Ordering::Acquire) {
        return true;
    }
    let requested = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
    if requested {
        note_stop_request();
    }
    requested
}

/// Records a stop request that another iceoryx2 call (a wait set's wait) took from the signal
/// slot, so that [`stop_requested`] answers true from now on.
fn note_stop_request() {
    STOP_REQUESTED.store(true, Ordering::Release);
}

/// Sleeps on `waitset` until an attached event arrives or `timeout` passes. Returns `Ok(false)`
/// when SIGTERM or SIGINT arrived, now or at any time before (see
/// [`stop_requested`]), so that the caller stops cleanly.
pub fn sleep_until_woken(waitset: &WaitSet<Ipc>, timeout: Duration) -> Result<bool, ServiceError> {
    use iceoryx2::waitset::WaitSetRunResult;
    if stop_requested() {
        return Ok(false);
    }
    match waitset.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout) {
        Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => {
            note_stop_request();
            Ok(false)
        }
        Ok(_) => Ok(true),
        Err(e) => Err(ServiceError::Iceoryx {
            what: "waiting on the wait set".into(),
            detail: format!("{e:?}"),
        }),
    }
}

/// Wakes the readers of a data service.
pub struct Wake {
    notifier: Notifier<Ipc>,
}

impl Wake {
    /// Wakes every listener; a failure is only logged, since readers also wake on their timeout.
    pub fn notify(&self) {
        if let Err(e) = self.notifier.notify() {
            tracing::warn!(error = ?e, "event notification failed");
        }
    }
}

/// The listening side of a data service's event: attach it to a `WaitSet`.
pub struct WakeListener {
    listener: Listener<Ipc>,
}

impl WakeListener {
    /// The port to attach to a `WaitSet`.
    pub fn port(&self) -> &Listener<Ipc> {
        &self.listener
    }
    /// Consumes pending notifications (after a wake-up, before draining the data).
    pub fn clear(&self) {
        if let Err(e) = self.listener.try_wait(|_| {}) {
            tracing::warn!(error = ?e, "clearing event notifications failed");
        }
    }
}

/// Actor side of the transitions stream. It keeps every sample until the learner's parameters
/// confirm it ([`Self::confirm`]): a sample that reached no learner (none running, or a full
/// buffer) is delivered later, and one that a learner received but never took (it was killed) is
/// sent again ([`Self::resend_stale`]). The learner drops what it has already taken, so no
/// transition is lost or taken twice while the actor lives.
pub struct TransitionsOut {
    service: TransitionsFactory,
    publisher: Publisher<Ipc, [f32], TransitionHeader>,
    wake: Wake,
    layout: TransitionLayout,
    actor: u32,
    outbox: std::collections::VecDeque<Unconfirmed>,
    /// Parameter publications this actor has seen (see [`Self::publication_seen`]).
    publications: u64,
    /// Buffers of confirmed samples, reused for the next ones: keeping a copy of every sample
    /// then costs one memcpy, no allocation.
    spare: Vec<Vec<f32>>,
}

/// A sample the learner has not confirmed yet.
struct Unconfirmed {
    records: Vec<f32>,
    header: TransitionHeader,
    /// The publications seen when it was last delivered to a learner; `None` while it waits
    /// for one.
    delivered: Option<u64>,
}

/// Learner side of the transitions stream.
pub struct TransitionsIn {
    subscriber: Subscriber<Ipc, [f32], TransitionHeader>,
    /// Wakes when an actor published.
    pub ready: WakeListener,
    layout: TransitionLayout,
}

type TransitionsFactory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [f32], TransitionHeader>;

fn transitions_service(
    node: &Node<Ipc>,
    sizing: Sizing,
) -> Result<TransitionsFactory, ServiceError> {
    node.service_builder(&service_name(TRANSITIONS)?)
        .publish_subscribe::<[f32]>()
        .user_header::<TransitionHeader>()
        .max_nodes(sizing.max_nodes())
        .max_publishers(sizing.transition_writers())
        .max_subscribers(sizing.transition_readers())
        .subscriber_max_buffer_size(TRANSITION_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        // Transitions are not to be lost: a full buffer makes the actor wait (bounded below).
        // iceoryx2 0.10 still delivers a small share of samples to no one when a publisher
        // floods a full buffer, so `TransitionsOut::send` resends those, and the learner counts
        // gaps in each actor's step counter (see the learner's `accept`).
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(ctx(format!("opening service {TRANSITIONS}")))
}

impl TransitionsOut {
    /// Opens the actor's publisher for samples of up to `max_records` records.
    pub fn open(
        node: &Node<Ipc>,
        sizing: Sizing,
        layout: TransitionLayout,
        actor: u32,
        max_records: usize,
    ) -> Result<Self, ServiceError> {
        let service = transitions_service(node, sizing)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_records * layout.stride())
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            .set_backpressure_handler(|info: &BackpressureInfo| {
                if info.elapsed_time < TRANSITION_BACKPRESSURE_TIMEOUT {
                    // iceoryx2 waits adaptively between retries (spin, yield, then sleep).
                    BackpressureAction::Retry
                } else {
                    tracing::error!(
                        waited_s = info.elapsed_time.as_secs_f64(),
                        "learner did not drain transitions; sample dropped"
                    );
                    BackpressureAction::DiscardData
                }
            })
            .create()
            .map_err(ctx("creating transitions publisher"))?;
        let notifier = transitions_ready(node, sizing)?
            .notifier_builder()
            .create()
            .map_err(ctx("creating transitions notifier"))?;
        Ok(Self {
            service,
            publisher,
            wake: Wake { notifier },
            layout,
            actor,
            outbox: Default::default(),
            publications: 0,
            spare: Vec::new(),
        })
    }

    /// Sends `records` (a whole number of records; `skipped` agent steps of their span carry
    /// none), ending at env step `actor_env_steps` of this actor, after every sample still
    /// waiting for a learner, and wakes the learner. Without records it is a position report:
    /// a restarted learner learns where this actor stands (never kept, never resent).
    pub fn send(
        &mut self,
        records: &[f32],
        skipped: u32,
        actor_env_steps: u64,
    ) -> Result<(), ServiceError> {
        let stride = self.layout.stride();
        debug_assert_eq!(records.len() % stride, 0);
        let header = TransitionHeader {
            layout_version: crate::LAYOUT_VERSION,
            obs_dim: self.layout.obs_dim as u32,
            act_dim: self.layout.act_dim as u32,
            count: (records.len() / stride) as u32,
            actor: self.actor,
            skipped,
            actor_env_steps,
        };
        if records.is_empty() && skipped == 0 {
            if self.deliver_waiting()? {
                self.deliver(&header, records)?;
            }
            return Ok(());
        }
        let mut copy = self.spare.pop().unwrap_or_default();
        copy.clear();
        copy.extend_from_slice(records);
        self.outbox.push_back(Unconfirmed {
            records: copy,
            header,
            delivered: None,
        });
        self.deliver_waiting()?;
        Ok(())
    }

    /// Counts one more parameter publication seen (from any learner, a restarted one included).
    pub fn publication_seen(&mut self) {
        self.publications += 1;
    }

    /// Forgets the samples that the learner's count of this actor's env steps covers.
    pub fn confirm(&mut self, learner_env_steps: u64) {
        while self
            .outbox
            .front()
            .is_some_and(|u| u.header.actor_env_steps <= learner_env_steps)
        {
            if let Some(done) = self.outbox.pop_front() {
                if self.spare.len() < SPARE_BUFFERS {
                    self.spare.push(done.records);
                }
            }
        }
    }

    /// Samples not yet confirmed.
    pub fn unconfirmed(&self) -> usize {
        self.outbox.len()
    }

    /// Sends every unconfirmed sample again, in order, when the oldest was delivered
    /// `RESEND_AFTER_PUBLICATIONS` publications ago and is still unconfirmed; returns how many
    /// were sent.
    pub fn resend_stale(&mut self) -> Result<usize, ServiceError> {
        let seen = self.publications;
        let stale = self
            .outbox
            .front()
            .and_then(|u| u.delivered)
            .is_some_and(|at| seen >= at + RESEND_AFTER_PUBLICATIONS);
        if !stale {
            return Ok(0);
        }
        tracing::info!(
            samples = self.outbox.len(),
            "the learner did not confirm these transitions; sending them again"
        );
        self.outbox.iter_mut().for_each(|u| u.delivered = None);
        self.deliver_waiting()?;
        Ok(self.outbox.len())
    }

    /// Delivers the samples that wait for a learner, oldest first; true when none is left.
    fn deliver_waiting(&mut self) -> Result<bool, ServiceError> {
        for i in 0..self.outbox.len() {
            if self.outbox[i].delivered.is_some() {
                continue;
            }
            let u = &self.outbox[i];
            if !self.deliver(&u.header, &u.records)? {
                return Ok(false);
            }
            self.outbox[i].delivered = Some(self.publications);
        }
        Ok(true)
    }

    /// Hands one sample to the learners and wakes them; false when it reached none.
    ///
    /// iceoryx2 0.10 occasionally accepts a sample and delivers it to no one while a flooded
    /// subscriber's buffer is full (measured: 2-9 % of samples at 1-20 M transitions/s). `send`
    /// reports the receivers reached, so a sample that reached none while a learner is connected
    /// is sent again after a short sleep, until `TRANSITION_BACKPRESSURE_TIMEOUT`.
    fn deliver(&self, header: &TransitionHeader, records: &[f32]) -> Result<bool, ServiceError> {
        let header = *header;
        let started = std::time::Instant::now();
        let mut pause = Duration::from_micros(20);
        loop {
            let mut sample = self
                .publisher
                .loan_slice_uninit(records.len())
                .map_err(ctx("loaning a transitions sample"))?;
            *sample.user_header_mut() = header;
            let reached = sample
                .write_from_slice(records)
                .send()
                .map_err(ctx("sending transitions"))?;
            self.wake.notify();
            let learners = self.service.dynamic_config().number_of_subscribers();
            if reached > 0 {
                return Ok(true);
            }
            if learners == 0 {
                return Ok(false);
            }
            if started.elapsed() > TRANSITION_BACKPRESSURE_TIMEOUT {
                tracing::warn!(
                    records = header.count,
                    "transitions reached no learner; kept for the next send"
                );
                return Ok(false);
            }
            std::thread::sleep(pause);
            pause = (pause * 2).min(Duration::from_millis(1));
        }
    }
}

impl TransitionsIn {
    /// Opens the learner's subscriber.
    pub fn open(
        node: &Node<Ipc>,
        sizing: Sizing,
        layout: TransitionLayout,
    ) -> Result<Self, ServiceError> {
        let subscriber = transitions_service(node, sizing)?
            .subscriber_builder()
            .buffer_size(TRANSITION_BUFFER)
            .create()
            .map_err(ctx("creating transitions subscriber"))?;
        let listener = transitions_ready(node, sizing)?
            .listener_builder()
            .create()
            .map_err(ctx("creating transitions listener"))?;
        Ok(Self {
            subscriber,
            ready: WakeListener { listener },
            layout,
        })
    }

    /// Hands every waiting sample to `accept`, or its refusal to `refuse`; returns the samples seen.
    pub fn drain(
        &self,
        mut accept: impl FnMut(&TransitionHeader, &[f32]),
        mut refuse: impl FnMut(ProtocolError),
    ) -> Result<usize, ServiceError> {
        let mut seen = 0;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(ctx("receiving transitions"))?
        {
            seen += 1;
            let header = sample.user_header();
            match header.validate(self.layout, sample.payload().len()) {
                Ok(()) => accept(header, sample.payload()),
                Err(e) => refuse(e),
            }
        }
        Ok(seen)
    }
}

type ParamsFactory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [f32], ParamsHeader>;

/// Learner side of the parameter broadcast.
pub struct ParamsOut {
    service: ParamsFactory,
    publisher: Publisher<Ipc, [f32], ParamsHeader>,
    wake: Wake,
    readers: std::cell::RefCell<Vec<iceoryx2::identifiers::UniqueSubscriberId>>,
}

/// Reader side of the parameter broadcast (history 1: a late joiner gets the latest set).
pub struct ParamsIn {
    subscriber: Subscriber<Ipc, [f32], ParamsHeader>,
    /// Wakes when the learner published.
    pub ready: WakeListener,
}

fn params_service(node: &Node<Ipc>, sizing: Sizing) -> Result<ParamsFactory, ServiceError> {
    node.service_builder(&service_name(PARAMS)?)
        .publish_subscribe::<[f32]>()
        .user_header::<ParamsHeader>()
        .max_nodes(sizing.max_nodes())
        .max_publishers(sizing.params_writers())
        .max_subscribers(sizing.params_subscribers())
        // Only the newest parameters matter: one slot, overwritten, and kept for late joiners.
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(ctx(format!("opening service {PARAMS}")))
}

impl ParamsOut {
    /// Opens the learner's publisher for parameter slices of `len` floats.
    pub fn open(node: &Node<Ipc>, sizing: Sizing, len: usize) -> Result<Self, ServiceError> {
        let subscribers = sizing.params_subscribers();
        let service = params_service(node, sizing)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(len)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            // The worst case (every subscriber holding one sample while another waits in its
            // buffer) would preallocate 2 × subscribers chunks of the whole parameter set. Readers
            // copy and release at once, so one chunk per reader plus spares is enough; a loan that
            // still finds none fails and is retried at the next publication.
            .override_sample_preallocation(move |_| subscribers / 2 + 3)
            .create()
            .map_err(ctx("creating params publisher"))?;
        let notifier = params_ready(node, sizing)?
            .notifier_builder()
            .create()
            .map_err(ctx("creating params notifier"))?;
        Ok(Self {
            service,
            publisher,
            wake: Wake { notifier },
            readers: std::cell::RefCell::new(Vec::new()),
        })
    }

    /// Hands the latest parameters to readers that joined since the last call and wakes them.
    /// iceoryx2 delivers history only when the publisher updates its connections (it does so on
    /// every send), so a publisher that is idle calls this while it waits.
    pub fn welcome_new_readers(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        // Compare identities, not counts: a restarted reader replaces a dead one, and the count
        // stays the same once the dead one is cleaned up.
        let mut now = Vec::new();
        self.service.dynamic_config().list_subscribers(|d| {
            now.push(d.subscriber_id);
            CallbackProgression::Continue
        });
        let known = self.readers.replace(now.clone());
        if now.iter().any(|id| !known.contains(id)) {
            if let Err(e) = self.publisher.update_connections() {
                tracing::warn!(error = ?e, "connecting new params readers failed");
            }
            self.wake.notify();
        }
    }

    /// Publishes one parameter set and wakes the readers.
    pub fn send(&self, header: ParamsHeader, params: &[f32]) -> Result<(), ServiceError> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(params.len())
            .map_err(ctx("loaning a params sample"))?;
        *sample.user_header_mut() = ParamsHeader {
            len: params.len() as u32,
            ..header
        };
        sample
            .write_from_slice(params)
            .send()
            .map_err(ctx("sending params"))?;
        self.wake.notify();
        Ok(())
    }
}

impl ParamsIn {
    /// Opens a reader of the parameter broadcast.
    pub fn open(node: &Node<Ipc>, sizing: Sizing) -> Result<Self, ServiceError> {
        let subscriber = params_service(node, sizing)?
            .subscriber_builder()
            .buffer_size(1)
            .history_request(1)
            .create()
            .map_err(ctx("creating params subscriber"))?;
        let listener = params_ready(node, sizing)?
            .listener_builder()
            .create()
            .map_err(ctx("creating params listener"))?;
        Ok(Self {
            subscriber,
            ready: WakeListener { listener },
        })
    }

    /// The newest waiting parameter set, if any, handed to `read` with its header.
    pub fn latest<T>(
        &self,
        mut read: impl FnMut(&ParamsHeader, &[f32]) -> T,
    ) -> Result<Option<T>, ServiceError> {
        let mut out = None;
        while let Some(sample) = self.subscriber.receive().map_err(ctx("receiving params"))? {
            out = Some(read(sample.user_header(), sample.payload()));
        }
        Ok(out)
    }
}

/// Writer side of the metrics stream.
pub struct MetricsOut {
    publisher: Publisher<Ipc, MetricsSample, ()>,
    wake: Wake,
}

/// Reader side of the metrics stream.
pub struct MetricsIn {
    subscriber: Subscriber<Ipc, MetricsSample, ()>,
    /// Wakes when a record was published.
    pub ready: WakeListener,
}

type MetricsFactory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, MetricsSample, ()>;

fn metrics_service(node: &Node<Ipc>, sizing: Sizing) -> Result<MetricsFactory, ServiceError> {
    node.service_builder(&service_name(METRICS)?)
        .publish_subscribe::<MetricsSample>()
        .max_nodes(sizing.max_nodes())
        .max_publishers(sizing.metrics_writers())
        .max_subscribers(sizing.metrics_readers())
        .subscriber_max_buffer_size(METRICS_BUFFER)
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(ctx(format!("opening service {METRICS}")))
}

impl MetricsOut {
    /// Opens a metrics writer.
    pub fn open(node: &Node<Ipc>, sizing: Sizing) -> Result<Self, ServiceError> {
        let publisher = metrics_service(node, sizing)?
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .map_err(ctx("creating metrics publisher"))?;
        let notifier = metrics_ready(node, sizing)?
            .notifier_builder()
            .create()
            .map_err(ctx("creating metrics notifier"))?;
        Ok(Self {
            publisher,
            wake: Wake { notifier },
        })
    }

    /// Publishes one record; metrics are best effort, so a failure is logged, not returned.
    pub fn send(&self, record: MetricsSample) {
        match self.publisher.send_copy(record) {
            Ok(_) => self.wake.notify(),
            Err(e) => tracing::warn!(error = ?e, "metrics record not sent"),
        }
    }
}

impl MetricsIn {
    /// Opens a metrics reader.
    pub fn open(node: &Node<Ipc>, sizing: Sizing) -> Result<Self, ServiceError> {
        let subscriber = metrics_service(node, sizing)?
            .subscriber_builder()
            .buffer_size(METRICS_BUFFER)
            .create()
            .map_err(ctx("creating metrics subscriber"))?;
        let listener = metrics_ready(node, sizing)?
            .listener_builder()
            .create()
            .map_err(ctx("creating metrics listener"))?;
        Ok(Self {
            subscriber,
            ready: WakeListener { listener },
        })
    }

    /// Hands every waiting record to `each`.
    pub fn drain(&self, mut each: impl FnMut(MetricsSample)) -> Result<usize, ServiceError> {
        let mut n = 0;
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(ctx("receiving metrics"))?
        {
            each(*sample.payload());
            n += 1;
        }
        Ok(n)
    }
}
