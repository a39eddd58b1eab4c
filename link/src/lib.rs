//! The host-to-host link of a run: iceoryx2's own link (`iceoryx2-link`) with its tunnel over
//! a zenoh session (`iceoryx2-link-tunnel`, `iceoryx2-integrations-zenoh-link-carrier`).
//!
//! Every host of a multi-host run runs one `cash-link`. It opens the services named in
//! `link.services` with the run's settings ([`LinkPorts`]), admits only those to the link, and
//! then sleeps on one wait set until a process of this host published on one of them or the
//! zenoh side woke it (a sample or an offer from another host; a thread of its own forwards that
//! wake, since the zenoh side signals an in-process event). Each wake-up propagates what is
//! pending both ways and wakes this host's readers when something may have come in; discovery
//! (offers come and go as hosts join and leave) runs at most every `DISCOVERY_GAP` and at least
//! every `DISCOVERY_PERIOD`. Nothing here polls.
//!
//! What crosses is what iceoryx2's link carries: publish-subscribe samples as the bytes they are
//! (header and payload). Reliability is the run's own: actors keep each transition until the
//! learner's parameters confirm it and send again what was not confirmed
//! (`cash_proto::services::TransitionsOut`), so a cut link delays transitions and loses none.

use std::time::{Duration, Instant};

use anyhow::Context;
use cash_proto::config::{LinkConfig, RunConfig};
use cash_proto::process::ProcessArgs;
use cash_proto::scope::RunScope;
use cash_proto::services::{self, Ipc, LinkPorts, LinkWakeNotifier, Sizing};
use iceoryx2::prelude::*;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use iceoryx2_link::Link;
use iceoryx2_link_tunnel::Tunnel;

/// Longest sleep between discoveries when nothing wakes the link: a host whose services appear
/// without a wake-up (a restarted process re-opening them) is seen within this time.
const DISCOVERY_PERIOD: Duration = Duration::from_secs(1);
/// Shortest time between two discoveries (see the main loop).
const DISCOVERY_GAP: Duration = Duration::from_millis(100);

/// What a link did, logged when it stops.
#[derive(Debug, Default, Clone, Copy)]
pub struct LinkSummary {
    /// Wake-ups handled.
    pub cycles: u64,
    /// Cycles whose propagation failed (the link stays usable; the next cycle tries again).
    pub failed_propagations: u64,
    /// Cycles whose discovery failed.
    pub failed_discoveries: u64,
}

/// `cash-link`'s body: loads the config and runs the link until SIGTERM.
pub fn run_process(args: &ProcessArgs) -> anyhow::Result<()> {
    let (config, scope) = args.load().map_err(anyhow::Error::msg)?;
    let summary = run(&config, &scope)?;
    tracing::info!(?summary, "link stopped");
    Ok(())
}

/// The zenoh session's configuration for `link`: peer mode, exactly the endpoints the config
/// names (no default listener on every interface), multicast scouting as configured, and every
/// key under the run's namespace.
pub fn zenoh_config(link: &LinkConfig, run_name: &str) -> anyhow::Result<zenoh::Config> {
    let settings = [
        ("mode", "\"peer\"".to_string()),
        ("listen/endpoints", serde_json::to_string(&link.listen)?),
        ("connect/endpoints", serde_json::to_string(&link.connect)?),
        // Keep reconnecting to the endpoints for as long as the run lasts (a host that starts
        // later or comes back after a cut is reached), and do not give up on startup.
        ("connect/timeout_ms", "-1".into()),
        ("connect/exit_on_failure", "false".into()),
        (
            "scouting/multicast/enabled",
            link.multicast_scouting.to_string(),
        ),
        (
            "namespace",
            serde_json::to_string(&link.namespace_for(run_name))?,
        ),
        // The carrier's publishers put with zenoh's default congestion control, which drops a
        // sample when the transmission queue is full: a burst of large samples (measured: 0.35 %
        // of 11 KB transitions with 32 in flight, `deploy/cash bench link`) was lost on the way.
        // Blocking instead makes the link wait for the network; a link blocked for longer than
        // zenoh's `wait_before_close` (5 s) is closed and reconnected, and the actors resend
        // what did not arrive.
        (
            "qos/publication",
            r#"[{ key_exprs: ["**"], config: { congestion_control: "block" } }]"#.into(),
        ),
    ];
    let mut c = zenoh::Config::default();
    for (key, value) in settings {
        c.insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("zenoh setting {key} = {value}: {e}"))?;
    }
    Ok(c)
}

/// Runs the link of this host until SIGTERM.
pub fn run(config: &RunConfig, scope: &RunScope) -> anyhow::Result<LinkSummary> {
    let link_config = &config.link;
    let node = services::node(scope, "link")?;
    let sizing = Sizing {
        actors: config.actor.count,
    };
    let ports = LinkPorts::open(&node, sizing, &link_config.services)?;
    let zenoh = zenoh_config(link_config, &config.run.name)?;
    let carrier = ZenohCarrier::create(zenoh).map_err(|e| {
        anyhow::anyhow!(
            "opening the zenoh session (listen {:?}, connect {:?}): {e:?}",
            link_config.listen,
            link_config.connect
        )
    })?;
    let iceoryx = scope.iceoryx_config().map_err(anyhow::Error::msg)?;
    let carried: Vec<String> = link_config.services.clone();
    let mut link = Link::new(node, Tunnel::new(carrier, &iceoryx))
        .with_filter(move |name| carried.iter().any(|c| c.as_str() == name.as_str()));
    let zenoh_wake = link
        .listener()
        .map_err(|e| anyhow::anyhow!("creating the link's wake listener: {e:?}"))?;
    let forwarder = forward_zenoh_wakes(zenoh_wake, scope.clone());

    let waitset = WaitSetBuilder::new()
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("creating the link's wait set: {e:?}"))?;
    let _guards = ports
        .listeners()
        .map(|l| waitset.attach_notification(l))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| anyhow::anyhow!("attaching the link's listeners: {e:?}"))?;
    tracing::info!(
        listen = ?link_config.listen,
        connect = ?link_config.connect,
        services = ?link_config.services,
        "link running"
    );
    let mut summary = LinkSummary::default();
    let mut last_discovery: Option<Instant> = None;
    loop {
        let remote = ports.take_wakes()?;
        summary.cycles += 1;
        // Discovery lists every iceoryx2 service of this host, which costs far more than moving a
        // sample; samples flow through bridges already open without it (the carried services are
        // held open above, so their bridges stay), so a burst of samples is not slowed down by
        // one listing per wake-up. Offers that arrive meanwhile are seen within the gap.
        let due = last_discovery.is_none_or(|t| t.elapsed() >= DISCOVERY_GAP);
        if due {
            if let Err(e) = link.discover() {
                summary.failed_discoveries += 1;
                tracing::warn!(error = ?e, "link discovery failed; retried at the next wake-up");
            }
            last_discovery = Some(Instant::now());
        }
        if let Err(e) = link.propagate() {
            summary.failed_propagations += 1;
            tracing::warn!(error = ?e, "link propagation failed; retried at the next wake-up");
        }
        if remote {
            ports.wake_readers();
        }
        // A wake-up that found discovery not yet due comes back for it when the gap is over.
        let sleep = if due {
            DISCOVERY_PERIOD
        } else {
            DISCOVERY_GAP.saturating_sub(last_discovery.map_or(Duration::ZERO, |t| t.elapsed()))
        };
        if !services::sleep_until_woken(&waitset, sleep)? {
            break;
        }
    }
    // What the last wake-up brought (the learner's final parameters) goes out before the link.
    if let Err(e) = link.propagate() {
        tracing::warn!(error = ?e, "last link propagation failed");
    }
    drop(link);
    forwarder.join().ok();
    Ok(summary)
}

/// A thread that sleeps on the link's zenoh-side wake (an in-process event) and notifies the
/// link's inter-process wake service, which the main wait set attaches; it ends at a stop signal.
fn forward_zenoh_wakes(
    wake: iceoryx2::port::listener::Listener<iceoryx2_link_backend::WakeService>,
    scope: RunScope,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let notifier = match LinkWakeNotifier::open(&scope).context("link wake forwarder") {
            Ok(n) => n,
            Err(e) => {
                tracing::error!(error = %format!("{e:#}"), "link wake forwarder not started");
                return;
            }
        };
        while !services::stop_requested() {
            match wake.timed_wait(|_| {}, DISCOVERY_PERIOD) {
                Ok(0) => {}
                Ok(_) => notifier.notify(),
                Err(e) => {
                    tracing::error!(error = ?e, "waiting on the link's wake failed");
                    return;
                }
            }
        }
    })
}
