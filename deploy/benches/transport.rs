//! `deploy/cash bench transport`: the run's real iceoryx2 services against the same data sent
//! over a Unix socket with bincode 2, between real processes, in one run.
//!
//! 1. Transitions/s from an actor process to a learner process, batches of 1, 16, 64 and 256 records
//!    (Pendulum's layout, 11 floats a record; 64 is the actor's default `publish_batch`).
//! 2. Broadcast of 4 MB and 20 MB parameter sets to 1 and 4 subscriber processes, each copying the
//!    set into memory of its own and acknowledging; the time until all acknowledged.
//!
//! The binary re-executes itself for the child roles (`--child ...`).

use std::io::{BufReader, BufWriter, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use cash_proto::services::{self, Ipc, ParamsIn, ParamsOut, Sizing, TransitionsIn, TransitionsOut};
use cash_proto::{ParamsHeader, RunScope, TransitionLayout};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;

const LAYOUT: TransitionLayout = TransitionLayout {
    obs_dim: 3,
    act_dim: 1,
};
const REPEATS: usize = 3;
const BROADCAST_ROUNDS: usize = 15;

#[path = "shared/reference_wire.rs"]
mod reference_wire;
use reference_wire::{bench_line, broadcast_reader, broadcast_rounds, cfg, median, Frame};

/// Starts a child role. Its stdin is a pipe that the parent closes (by dropping `Child::stdin`)
/// once it has everything: a publisher that exits while its samples are still unread would take
/// them with it.
fn child(args: &[String]) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .arg("--child")
        .args(args)
        .stdin(std::process::Stdio::piped())
        .spawn()
        .expect("spawning a bench child")
}

fn wait_for_parent() {
    let mut sink = Vec::new();
    let _ = std::io::stdin().read_to_end(&mut sink);
}

fn release(c: &mut Child) {
    drop(c.stdin.take());
    assert!(c.wait().unwrap().success());
}

fn scope(tag: &str) -> RunScope {
    RunScope::new(&format!("bench-{tag}-{}", std::process::id())).unwrap()
}

fn records(batch: usize) -> Vec<f32> {
    (0..batch * LAYOUT.stride())
        .map(|i| (i % 97) as f32 * 0.01)
        .collect()
}

// ---- transitions over iceoryx2 ----

/// Delivered transitions/s and the share of transitions lost (positive) or duplicated (negative).
fn iox_transitions(batch: usize, total: usize) -> (f64, f64) {
    let scope = scope("tr");
    let (got, secs) = iox_transitions_in(&scope, batch, total);
    scope.remove_resources().unwrap();
    (got as f64 / secs / 1e6, 1.0 - got as f64 / total as f64)
}

fn iox_transitions_in(scope: &RunScope, batch: usize, total: usize) -> (usize, f64) {
    let node = services::node(scope, "bench-learner").unwrap();
    let sizing = Sizing { actors: 1 };
    let rx = TransitionsIn::open(&node, sizing, LAYOUT).unwrap();
    let waitset = WaitSetBuilder::new().create::<Ipc>().unwrap();
    let _g = waitset.attach_notification(rx.ready.port()).unwrap();
    let mut c = child(&[
        "iox-actor".into(),
        scope.run_id().into(),
        batch.to_string(),
        total.to_string(),
    ]);
    let (mut got, mut first, mut last) = (0usize, None, Instant::now());
    // Until nothing more arrived for 300 ms, so lost and duplicated samples both show.
    while first.is_none() || last.elapsed() < Duration::from_millis(300) {
        let woke = waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Stop,
                Duration::from_millis(200),
            )
            .unwrap();
        assert!(
            !matches!(
                woke,
                WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt
            ),
            "interrupted"
        );
        rx.ready.clear();
        rx.drain(
            |h, _| {
                first.get_or_insert_with(Instant::now);
                last = Instant::now();
                got += h.count as usize;
            },
            |e| panic!("{e}"),
        )
        .unwrap();
    }
    let secs = last.duration_since(first.unwrap()).as_secs_f64();
    release(&mut c);
    (got, secs)
}

fn iox_actor(run_id: &str, batch: usize, total: usize) {
    let scope = RunScope::new(run_id).unwrap();
    let node = services::node(&scope, "bench-actor").unwrap();
    let mut tx = TransitionsOut::open(&node, Sizing { actors: 1 }, LAYOUT, 0, batch).unwrap();
    let data = records(batch);
    std::thread::sleep(Duration::from_millis(100)); // let the subscriber connect
    for i in 0..total / batch {
        let steps = ((i + 1) * batch) as u64;
        tx.send(&data, 0, steps).unwrap();
        // The bench's reader confirms nothing: what was delivered is forgotten at once, so the
        // figure counts the actor's copy into its outbox and the delivery, as in a run.
        tx.confirm(steps);
    }
    wait_for_parent();
}

// ---- transitions over a Unix socket ----

fn socket_transitions(batch: usize, total: usize) -> f64 {
    let path = std::env::temp_dir().join(format!("cash-bench-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path).unwrap();
    let mut c = child(&[
        "socket-actor".into(),
        path.display().to_string(),
        batch.to_string(),
        total.to_string(),
    ]);
    let (stream, _) = listener.accept().unwrap();
    let mut reader = BufReader::with_capacity(1 << 20, stream);
    let (mut got, mut first) = (0usize, None);
    while got < total {
        let frame: Frame = bincode::decode_from_std_read(&mut reader, cfg()).unwrap();
        first.get_or_insert_with(Instant::now);
        assert_eq!(frame.records.len(), frame.count as usize * LAYOUT.stride());
        got += frame.count as usize;
    }
    let secs = first.unwrap().elapsed().as_secs_f64();
    release(&mut c);
    let _ = std::fs::remove_file(&path);
    total as f64 / secs / 1e6
}

fn socket_actor(path: &str, batch: usize, total: usize) {
    let stream = UnixStream::connect(path).unwrap();
    let mut writer = BufWriter::with_capacity(1 << 20, stream);
    let data = records(batch);
    for i in 0..total / batch {
        let frame = Frame {
            actor: 0,
            count: batch as u32,
            actor_env_steps: (i * batch) as u64,
            records: data.clone(),
        };
        bincode::encode_into_std_write(&frame, &mut writer, cfg()).unwrap();
        // Each sample goes out when it is ready, as the actor's publish does.
        writer.flush().unwrap();
    }
    writer.flush().unwrap();
    wait_for_parent();
}

// ---- parameter broadcast over iceoryx2 ----

const ACK: &str = "bench/params-ack";

fn ack_event(node: &Node<Ipc>) -> iceoryx2::service::port_factory::event::PortFactory<Ipc> {
    node.service_builder(&ACK.try_into().unwrap())
        .event()
        .event_id_max_value(16)
        .max_notifiers(8)
        .max_listeners(2)
        .open_or_create()
        .unwrap()
}

fn iox_broadcast(floats: usize, subscribers: usize) -> f64 {
    let scope = scope("bc");
    let node = services::node(&scope, "bench-learner").unwrap();
    let sizing = Sizing {
        actors: subscribers,
    };
    let tx = ParamsOut::open(&node, sizing, floats).unwrap();
    let acks = ack_event(&node).listener_builder().create().unwrap();
    let mut children: Vec<Child> = (0..subscribers)
        .map(|i| {
            child(&[
                "iox-reader".into(),
                scope.run_id().into(),
                subscribers.to_string(),
                i.to_string(),
            ])
        })
        .collect();
    // Every reader announces itself once it is subscribed.
    let mut ready = 0;
    while ready < subscribers {
        acks.timed_wait(|_| ready += 1, Duration::from_secs(10))
            .unwrap();
    }
    let params: Vec<f32> = (0..floats).map(|i| i as f32).collect();
    let mut times = Vec::new();
    for round in 1..=BROADCAST_ROUNDS as u64 + 1 {
        let start = Instant::now();
        tx.send(
            ParamsHeader {
                version: round,
                ..Default::default()
            },
            &params,
        )
        .unwrap();
        let mut got = 0;
        while got < subscribers {
            acks.timed_wait(|_| got += 1, Duration::from_secs(10))
                .unwrap();
        }
        if round > 1 {
            times.push(start.elapsed().as_secs_f64() * 1e3); // the first round warms up
        }
    }
    tx.send(
        ParamsHeader {
            version: u64::MAX,
            ..Default::default()
        },
        &[],
    )
    .unwrap();
    children.iter_mut().for_each(release);
    drop((acks, tx, node));
    scope.remove_resources().unwrap();
    median(times)
}

fn iox_reader(run_id: &str, subscribers: usize, index: usize) {
    // Each reader acknowledges with its own event id: notifications of one id may coalesce.
    let id = EventId::new(index + 1);
    let scope = RunScope::new(run_id).unwrap();
    let node = services::node(&scope, "bench-reader").unwrap();
    let rx = ParamsIn::open(
        &node,
        Sizing {
            actors: subscribers,
        },
    )
    .unwrap();
    let ack = ack_event(&node).notifier_builder().create().unwrap();
    let waitset = WaitSetBuilder::new().create::<Ipc>().unwrap();
    let _g = waitset.attach_notification(rx.ready.port()).unwrap();
    ack.notify_with_custom_event_id(id).unwrap();
    let mut copy: Vec<f32> = Vec::new();
    loop {
        waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Stop,
                Duration::from_secs(10),
            )
            .unwrap();
        rx.ready.clear();
        let got = rx
            .latest(|h, p| {
                copy.clear();
                copy.extend_from_slice(p);
                h.version
            })
            .unwrap();
        match got {
            Some(u64::MAX) => return,
            Some(_) => {
                ack.notify_with_custom_event_id(id).unwrap();
            }
            None => {}
        }
    }
}

// ---- parameter broadcast over Unix sockets ----

fn socket_broadcast(floats: usize, subscribers: usize) -> f64 {
    let path = std::env::temp_dir().join(format!("cash-bench-bc-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path).unwrap();
    let mut children: Vec<Child> = (0..subscribers)
        .map(|_| child(&["socket-reader".into(), path.display().to_string()]))
        .collect();
    let streams: Vec<UnixStream> = (0..subscribers)
        .map(|_| listener.accept().unwrap().0)
        .collect();
    let ms = broadcast_rounds(&streams, floats, BROADCAST_ROUNDS as u64);
    drop(streams);
    children.iter_mut().for_each(release);
    let _ = std::fs::remove_file(&path);
    ms
}

fn socket_reader(path: &str) {
    broadcast_reader(&UnixStream::connect(path).unwrap());
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(pos) = args.iter().position(|a| a == "--child") {
        let a = &args[pos + 1..];
        let n = |i: usize| a[i].parse::<usize>().unwrap();
        iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
        match a[0].as_str() {
            "iox-actor" => iox_actor(&a[1], n(2), n(3)),
            "socket-actor" => socket_actor(&a[1], n(2), n(3)),
            "iox-reader" => iox_reader(&a[1], n(2), n(3)),
            "socket-reader" => socket_reader(&a[1]),
            other => panic!("unknown child role {other}"),
        }
        return;
    }
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    println!("# transport: iceoryx2 (ours) vs Unix socket + bincode 2 (ref), separate processes, median of {REPEATS}");
    for (batch, total) in [
        (1usize, 200_000usize),
        (16, 2_000_000),
        (64, 4_000_000),
        (256, 4_000_000),
    ] {
        let runs: Vec<(f64, f64)> = (0..REPEATS)
            .map(|_| iox_transitions(batch, total))
            .collect();
        let worst = runs.iter().map(|r| r.1.abs()).fold(0.0, f64::max);
        println!(
            "# batch {batch}: {total} transitions a run; iceoryx2 off by {:.3} % at most (lost or duplicated)",
            100.0 * worst
        );
        let ours = median(runs.into_iter().map(|r| r.0).collect());
        let reference = median(
            (0..REPEATS)
                .map(|_| socket_transitions(batch, total))
                .collect(),
        );
        bench_line(
            &format!("transitions_batch{batch}"),
            ours,
            reference,
            true,
            "Mtransitions/s",
        );
    }
    let mut flat = Vec::new();
    for (mb, floats) in [(4usize, 1usize << 20), (20, 5 << 20)] {
        let mut pair = Vec::new();
        for subs in [1usize, 4] {
            let ours = iox_broadcast(floats, subs);
            let reference = socket_broadcast(floats, subs);
            bench_line(
                &format!("params_{mb}MB_{subs}sub"),
                ours,
                reference,
                false,
                "ms",
            );
            pair.push((ours, reference));
        }
        flat.push((mb, pair[1].0 / pair[0].0, pair[1].1 / pair[0].1));
    }
    for (mb, ours, reference) in flat {
        // Time with 4 subscribers over time with 1: 1.0 is perfectly flat.
        bench_line(
            &format!("params_{mb}MB_4sub_over_1sub"),
            ours,
            reference,
            false,
            "x",
        );
    }
}
