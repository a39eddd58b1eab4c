//! `deploy/cash bench link`: the run's services across hosts through `cash-link` (iceoryx2's
//! link over zenoh) against the same bytes with bincode 2 over a plain TCP socket, between the
//! same network namespaces, in one run. Needs root: it makes a learner namespace and two actor
//! namespaces, each joined to the learner's by a veth pair of its own (10.215.1.0/24 and
//! 10.215.2.0/24), and removes them after; no traffic leaves them.
//!
//! 1. Transitions/s from a process in an actor namespace to one in the learner's, batches of 16,
//!    64 and 256 records (Pendulum's layout, 11 floats a record; 64 is `publish_batch`), with the
//!    transitions lost or duplicated on the way.
//! 2. A 4 MB and a 20 MB parameter set from the learner namespace to readers in 1 and 2 actor
//!    namespaces, each copying it and acknowledging over TCP (both sides ack the same way); the
//!    time until all acknowledged.
//! 3. A real run (SAC Pendulum, two actors, the learner's ratio low enough that actors set the
//!    pace): env steps/s with one actors host, then with the second added mid-run.
//!
//! The binary re-executes itself inside the namespaces for the child roles (`--child ...`).

use std::io::{BufReader, BufWriter, ErrorKind, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use cash_proto::services::{self, Ipc, ParamsIn, ParamsOut, Sizing, TransitionsIn, TransitionsOut};
use cash_proto::{ParamsHeader, RunScope, TransitionLayout};
use iceoryx2::prelude::*;

const LAYOUT: TransitionLayout = TransitionLayout {
    obs_dim: 3,
    act_dim: 1,
};
/// Two actor hosts' worth of ports on every service, as the run's config says (`actor.count`).
const SIZING: Sizing = Sizing { actors: 2 };
const REPEATS: usize = 3;
const BROADCAST_ROUNDS: u64 = 10;
/// Ports of the learner namespace: zenoh, the bench's control connections, the TCP reference.
const ZENOH_PORT: u16 = 7447;
const CONTROL_PORT: u16 = 7500;
const DATA_PORT: u16 = 7501;

#[path = "../../deploy/benches/shared/reference_wire.rs"]
mod reference_wire;
use reference_wire::{bench_line, broadcast_reader, broadcast_rounds, cfg, median, Frame};

#[path = "../tests/common/netns.rs"]
mod netns;
use netns::Namespaces;

/// The subnets of this bench's namespaces: 10.215.<host>.0/24.
const NET: u8 = 215;

/// The learner namespace (index 0) and two actor namespaces, as the bench's processes use them.
struct Hosts(Namespaces);

impl Hosts {
    /// The namespaces the launching process made.
    fn named() -> Self {
        Self(Namespaces::named("bl", bench_id(), 2))
    }

    fn make() -> Self {
        Self(Namespaces::make("bl", bench_id(), 2, NET).expect("making the namespaces"))
    }

    /// Runs `program args` in namespace `ns`, its stdin a pipe the parent closes to release it.
    fn spawn(&self, ns: usize, program: &Path, args: &[String]) -> Child {
        self.0
            .command(ns, program)
            .args(args)
            .env("CASH_BENCH_ID", bench_id().to_string())
            .stdin(Stdio::piped())
            .spawn()
            .expect("spawning in a namespace")
    }

    /// This bench re-executed in namespace `ns` as child role `args[0]`.
    fn child(&self, ns: usize, args: &[String]) -> Child {
        let mut all = vec!["--child".to_string()];
        all.extend_from_slice(args);
        self.spawn(ns, &std::env::current_exe().unwrap(), &all)
    }
}

/// The learner namespace's address on actor host `h`'s subnet.
fn learner_address(h: usize) -> String {
    netns::learner_address(NET, h)
}

/// Where the run's binaries are: this bench's target directory.
fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().and_then(Path::parent).unwrap().to_path_buf()
}

/// The run config of host `ns` (0: learner, 1 and 2: actors), written into `dir`: the shipped
/// SAC Pendulum config with two actors and this host's `[link]`, `edits` applied first.
fn host_config(dir: &Path, ns: usize, edits: &[(&str, &str)]) -> PathBuf {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/sac-pendulum.toml");
    let mut text = std::fs::read_to_string(shipped).unwrap();
    let mut all = vec![
        ("name = \"sac-pendulum\"", "name = \"bench-link\""),
        ("count = 1", "count = 2"),
    ];
    all.extend_from_slice(edits);
    for (from, to) in all {
        assert!(
            text.contains(from),
            "sac-pendulum.toml no longer holds `{from}`"
        );
        text = text.replacen(from, to, 1);
    }
    let endpoint = |h: usize| format!("\"tcp/{}:{ZENOH_PORT}\"", learner_address(h));
    text.push_str(&match ns {
        0 => format!(
            "\n[link]\nrole = \"learner\"\nlisten = [{}, {}]\nactors = []\n",
            endpoint(1),
            endpoint(2)
        ),
        h => format!(
            "\n[link]\nrole = \"actors\"\nconnect = [{}]\nactors = [{}]\n",
            endpoint(h),
            h - 1
        ),
    });
    let path = dir.join(format!("host{ns}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// Each host's iceoryx2 namespace (run id) for the service measurements.
fn run_id(ns: usize) -> String {
    format!("bl{ns}x{}", bench_id())
}

/// What names this bench's namespaces, run ids and files: the launching process's id, which
/// its children inherit through `CASH_BENCH_ID`.
fn bench_id() -> u32 {
    std::env::var("CASH_BENCH_ID")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(std::process::id)
}

/// Sends SIGTERM to `child` and waits for it.
fn stop(mut child: Child) {
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let _ = child.wait();
}

/// The `cash-link` of host `ns`, under the service measurements' run id.
fn start_link(hosts: &Hosts, dir: &Path, ns: usize) -> Child {
    let config = host_config(dir, ns, &[]);
    let run_dir = dir.join(format!("link{ns}"));
    std::fs::create_dir_all(&run_dir).unwrap();
    let args = [
        "--config".into(),
        config.display().to_string(),
        "--run-id".into(),
        run_id(ns),
        "--run-dir".into(),
        run_dir.display().to_string(),
        "--log".into(),
        run_dir.join("link.jsonl").display().to_string(),
    ];
    hosts.spawn(ns, &bin_dir().join("cash-link"), &args)
}

/// Accepts `n` control connections (one per child) on the learner namespace's address `h`.
fn accept(listener: &TcpListener, n: usize) -> Vec<TcpStream> {
    (0..n).map(|_| listener.accept().unwrap().0).collect()
}

fn listen(h: usize, port: u16) -> TcpListener {
    TcpListener::bind((learner_address(h).as_str(), port)).unwrap()
}

fn records(batch: usize) -> Vec<f32> {
    (0..batch * LAYOUT.stride())
        .map(|i| (i % 97) as f32 * 0.01)
        .collect()
}

// ---- transitions ----

/// Samples the bench's actor keeps unacknowledged, as a run's actors wait for the learner's
/// confirmations. Half the zenoh carrier's inbox: iceoryx2-integrations-zenoh-link-carrier 0.10
/// holds 64 arrived frames until the receiving link's next cycle and drops what comes past
/// that. Unpaced, a sender at TCP's rate lost 57-96 % of its samples there, and a burst of more
/// than the transitions buffer (256 samples) taken in in one cycle stalled the receiving
/// iceoryx2 link for good (its own subscriber on the service, which it drains only at the start
/// of a cycle, fills with its own publications, and the service does not overflow); a run's
/// actors stay far below both (a few unconfirmed samples each).
const WINDOW: usize = 32;

/// Transitions/s (millions) from actor host 1 over the link, and the share lost (negative:
/// duplicated); the actor keeps at most `WINDOW` samples unacknowledged.
fn link_transitions(hosts: &Hosts, batch: usize, total: usize) -> (f64, f64) {
    let scope = RunScope::new(&run_id(0)).unwrap();
    let node = services::node(&scope, "bench-learner").unwrap();
    let rx = TransitionsIn::open(&node, SIZING, LAYOUT).unwrap();
    let waitset = WaitSetBuilder::new().create::<Ipc>().unwrap();
    let _g = waitset.attach_notification(rx.ready.port()).unwrap();
    let control = listen(1, CONTROL_PORT);
    let mut child = hosts.child(
        1,
        &["link-actor".into(), batch.to_string(), total.to_string()],
    );
    let mut control = accept(&control, 1).remove(0);
    control.set_nodelay(true).unwrap();
    let (mut got, mut samples, mut started) = (0usize, 0u64, false);
    let (mut first, mut last) = (None, Instant::now());
    // Until nothing more arrived for a second, so that lost and duplicated samples both show.
    let deadline = Instant::now() + Duration::from_secs(120);
    while first.is_none() || last.elapsed() < Duration::from_secs(1) {
        assert!(
            Instant::now() < deadline,
            "no transitions through the link in 120 s"
        );
        waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Stop,
                Duration::from_millis(200),
            )
            .unwrap();
        rx.ready.clear();
        let before = samples;
        rx.drain(
            |h, _| {
                if h.count == 0 {
                    // The actor's probe: the path through both links is up.
                    if !started {
                        started = true;
                        control.write_all(&0u64.to_le_bytes()).unwrap();
                    }
                    return;
                }
                first.get_or_insert_with(Instant::now);
                last = Instant::now();
                got += h.count as usize;
                samples += 1;
            },
            |e| panic!("{e}"),
        )
        .unwrap();
        if samples > before {
            // What has arrived, for the actor's window.
            let _ = control.write_all(&samples.to_le_bytes());
        }
    }
    let secs = last.duration_since(first.unwrap()).as_secs_f64();
    drop(control);
    assert!(child.wait().unwrap().success(), "the bench's actor failed");
    (got as f64 / secs / 1e6, 1.0 - got as f64 / total as f64)
}

fn link_actor(batch: usize, total: usize) {
    let scope = RunScope::new(&run_id(1)).unwrap();
    let node = services::node(&scope, "bench-actor").unwrap();
    let mut tx = TransitionsOut::open(&node, SIZING, LAYOUT, 0, batch).unwrap();
    let mut control = TcpStream::connect((learner_address(1).as_str(), CONTROL_PORT)).unwrap();
    control.set_nodelay(true).unwrap();
    // Probes (empty samples) until the reader saw one: the links have discovered each other.
    control
        .set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let mut ack = [0u8; 8];
    loop {
        tx.send(&[], 0, 0).unwrap();
        tx.confirm(0);
        match control.read_exact(&mut ack) {
            Ok(()) => break,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(e) => panic!("control: {e}"),
        }
    }
    // An actor that hears nothing for this long takes the missing samples as lost.
    control
        .set_read_timeout(Some(Duration::from_secs(2)))
        .unwrap();
    let data = records(batch);
    let mut delivered = 0u64;
    for i in 0..total / batch {
        let steps = ((i + 1) * batch) as u64;
        tx.send(&data, 0, steps).unwrap();
        // Confirmed at once, as in the transport bench: the figure is delivery alone.
        tx.confirm(steps);
        while i as u64 + 1 - delivered >= WINDOW as u64 {
            delivered = match control.read_exact(&mut ack) {
                Ok(()) => u64::from_le_bytes(ack),
                // Silence: what is in flight is taken as lost (the reader counts it).
                Err(_) => i as u64 + 1,
            };
        }
    }
    control.set_read_timeout(None).unwrap();
    // Until the reader is done (acknowledgements still coming are skipped).
    while control.read_exact(&mut ack).is_ok() {}
}

fn tcp_transitions(hosts: &Hosts, batch: usize, total: usize) -> f64 {
    let listener = listen(1, DATA_PORT);
    let child = hosts.child(
        1,
        &["tcp-actor".into(), batch.to_string(), total.to_string()],
    );
    let stream = accept(&listener, 1).remove(0);
    let mut reader = BufReader::with_capacity(1 << 20, &stream);
    let mut child = child;
    let (mut got, mut first) = (0usize, None);
    while got < total {
        let frame: Frame = bincode::decode_from_std_read(&mut reader, cfg()).unwrap();
        first.get_or_insert_with(Instant::now);
        assert_eq!(frame.records.len(), frame.count as usize * LAYOUT.stride());
        got += frame.count as usize;
    }
    let secs = first.unwrap().elapsed().as_secs_f64();
    drop(reader);
    drop(stream);
    assert!(
        child.wait().unwrap().success(),
        "the bench's TCP actor failed"
    );
    total as f64 / secs / 1e6
}

fn tcp_actor(batch: usize, total: usize) {
    let stream = TcpStream::connect((learner_address(1).as_str(), DATA_PORT)).unwrap();
    stream.set_nodelay(true).unwrap();
    let mut writer = BufWriter::with_capacity(1 << 20, &stream);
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
    drop(writer);
    let mut end = [0u8; 1];
    let _ = (&stream).read(&mut end);
}

// ---- parameter broadcast ----

/// CPU seconds (user and system, all threads) that the processes `pids` have used so far: what
/// a broadcast costs the machine, beside what it takes in time. (The kernel's work on a veth
/// transmit runs in the sender's system time, a receive in the reader's.)
fn cpu_seconds(pids: &[u32]) -> f64 {
    // USER_HZ, the unit of /proc's times, is 100 on Linux.
    const TICKS_PER_SECOND: f64 = 100.0;
    let ticks = |stat: String| -> Option<f64> {
        // The fields after the command's closing parenthesis: state is the first, utime the
        // twelfth, stime the thirteenth (proc(5)'s fields 3, 14 and 15).
        let fields: Vec<&str> = stat[stat.rfind(')')? + 2..].split(' ').collect();
        Some(fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?)
    };
    pids.iter()
        .filter_map(|p| std::fs::read_to_string(format!("/proc/{p}/stat")).ok())
        .filter_map(ticks)
        .sum::<f64>()
        / TICKS_PER_SECOND
}

/// A broadcast's median milliseconds until every reader acknowledged, and the CPU milliseconds
/// one broadcast cost the processes of every host taking part and those of the learner host
/// alone (the sender's part, which hosts with cores of their own would not share).
struct Broadcast {
    ms: f64,
    cpu_ms: f64,
    sender_cpu_ms: f64,
}

/// A set of `floats` to readers on `readers` actor hosts through the links `links` (the
/// processes of cash-link on the learner host, first, and on each reader's host).
fn link_broadcast(hosts: &Hosts, floats: usize, readers: usize, links: &[u32]) -> Broadcast {
    let scope = RunScope::new(&run_id(0)).unwrap();
    let node = services::node(&scope, "bench-learner").unwrap();
    let tx = ParamsOut::open(&node, SIZING, floats).unwrap();
    let controls: Vec<TcpListener> = (1..=readers).map(|h| listen(h, CONTROL_PORT)).collect();
    let children: Vec<Child> = (1..=readers)
        .map(|h| hosts.child(h, &["link-reader".into(), h.to_string()]))
        .collect();
    let mut acks: Vec<TcpStream> = controls.iter().flat_map(|l| accept(l, 1)).collect();
    let params: Vec<f32> = (0..floats).map(|i| i as f32).collect();
    // Version 1 until every reader has it (the links discover each other meanwhile).
    for a in &acks {
        a.set_read_timeout(Some(Duration::from_millis(300)))
            .unwrap();
    }
    let mut have = vec![false; readers];
    while have.iter().any(|h| !h) {
        tx.send(header(1), &params).unwrap();
        for (a, h) in acks.iter_mut().zip(&mut have) {
            let mut b = [0u8; 8];
            if !*h && a.read_exact(&mut b).is_ok() {
                *h = true;
            }
        }
    }
    for a in &acks {
        a.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    }
    let sender = [std::process::id(), links[0]];
    let mut pids: Vec<u32> = children.iter().map(Child::id).collect();
    pids.extend_from_slice(links);
    pids.push(std::process::id());
    let (cpu_before, sender_before) = (cpu_seconds(&pids), cpu_seconds(&sender));
    let mut times = Vec::new();
    for round in 2..=BROADCAST_ROUNDS + 1 {
        let start = Instant::now();
        tx.send(header(round), &params).unwrap();
        for a in &mut acks {
            // Each reader acknowledges every version it saw; wait for this round's.
            loop {
                let mut b = [0u8; 8];
                a.read_exact(&mut b).expect("a reader's acknowledgement");
                if u64::from_le_bytes(b) == round {
                    break;
                }
            }
        }
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    let per_round = |now: f64, before: f64| (now - before) * 1e3 / BROADCAST_ROUNDS as f64;
    let cpu_ms = per_round(cpu_seconds(&pids), cpu_before);
    let sender_cpu_ms = per_round(cpu_seconds(&sender), sender_before);
    drop(acks);
    for mut c in children {
        assert!(c.wait().unwrap().success(), "a bench reader failed");
    }
    Broadcast {
        ms: median(times),
        cpu_ms,
        sender_cpu_ms,
    }
}

fn header(version: u64) -> ParamsHeader {
    ParamsHeader {
        version,
        ..Default::default()
    }
}

fn link_reader(h: usize) {
    let scope = RunScope::new(&run_id(h)).unwrap();
    let node = services::node(&scope, "bench-reader").unwrap();
    let rx = ParamsIn::open(&node, SIZING).unwrap();
    let waitset = WaitSetBuilder::new().create::<Ipc>().unwrap();
    let _g = waitset.attach_notification(rx.ready.port()).unwrap();
    let mut control = TcpStream::connect((learner_address(h).as_str(), CONTROL_PORT)).unwrap();
    control.set_nodelay(true).unwrap();
    let mut copy: Vec<f32> = Vec::new();
    let mut seen = 0;
    // The parent closes the control connection when it is done.
    let mut closed = control.try_clone().unwrap();
    closed.set_nonblocking(true).unwrap();
    loop {
        if matches!(closed.read(&mut [0u8; 1]), Ok(0)) {
            return;
        }
        waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Stop,
                Duration::from_secs(1),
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
        if let Some(version) = got.filter(|&v| v > seen) {
            seen = version;
            if control.write_all(&version.to_le_bytes()).is_err() {
                return;
            }
        }
    }
}

/// The same bytes with bincode over a TCP connection to each reader.
fn tcp_broadcast(hosts: &Hosts, floats: usize, readers: usize) -> Broadcast {
    let listeners: Vec<TcpListener> = (1..=readers).map(|h| listen(h, DATA_PORT)).collect();
    let children: Vec<Child> = (1..=readers)
        .map(|h| hosts.child(h, &["tcp-reader".into(), h.to_string()]))
        .collect();
    let streams: Vec<TcpStream> = listeners.iter().flat_map(|l| accept(l, 1)).collect();
    let mut pids: Vec<u32> = children.iter().map(Child::id).collect();
    pids.push(std::process::id());
    let sender = [std::process::id()];
    let (cpu_before, sender_before) = (cpu_seconds(&pids), cpu_seconds(&sender));
    let ms = broadcast_rounds(&streams, floats, BROADCAST_ROUNDS);
    // broadcast_rounds sends one untimed round before the timed ones.
    let per_round = |now: f64, before: f64| (now - before) * 1e3 / (BROADCAST_ROUNDS + 1) as f64;
    let cpu_ms = per_round(cpu_seconds(&pids), cpu_before);
    let sender_cpu_ms = per_round(cpu_seconds(&sender), sender_before);
    drop(streams);
    for mut c in children {
        assert!(c.wait().unwrap().success(), "a bench reader failed");
    }
    Broadcast {
        ms,
        cpu_ms,
        sender_cpu_ms,
    }
}

fn tcp_reader(h: usize) {
    let stream = TcpStream::connect((learner_address(h).as_str(), DATA_PORT)).unwrap();
    broadcast_reader(&stream);
}

// ---- a run that gains an actors host ----

/// Env steps/s of a real run with actor host 1 alone, then after actor host 2 joined.
fn run_gains_a_host(hosts: &Hosts, dir: &Path) -> (f64, f64) {
    let runs = dir.join("runs");
    let runs_line = format!("runs_dir = \"{}\"", runs.display());
    let edits = [
        ("total_env_steps = 20000", "total_env_steps = 10000000"),
        ("eval_every = 2000", "eval_every = 10000000"),
        // A learner that holds back no actor: 1 update every 1 000 env steps, so that the actors
        // set the pace (each on a core of its own where the machine has them).
        (
            "updates_per_transition = 1.0",
            "updates_per_transition = 0.001",
        ),
        ("runs_dir = \"runs\"", runs_line.as_str()),
    ];
    let id = bench_id();
    let supervisor = |ns: usize| {
        let config = host_config(dir, ns, &edits);
        let args = [
            "run".into(),
            "--config".into(),
            config.display().to_string(),
            "--run-id".into(),
            format!("blr{ns}x{id}"),
        ];
        // Each actors host on cores of its own where the machine has them: the namespaces
        // share this machine's cores, and a host that joins adds cores only if it is given
        // some. With 2 cores: the first actors host alone on core 0, the learner host and the
        // second actors host on core 1 (the learner, at 1 update per 1 000 env steps, and the
        // links leave most of it free).
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let core = match ns {
            0 => cores - 1,
            1 => 0,
            _ => 1.min(cores - 1),
        };
        let mut c = Command::new("taskset");
        c.args([
            "-c",
            &core.to_string(),
            "ip",
            "netns",
            "exec",
            &hosts.0.names[ns],
        ])
        .arg(bin_dir().join("cash-supervisor"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null());
        c.spawn().expect("starting a supervisor")
    };
    let metrics = runs.join(format!("blr0x{id}")).join("metrics.csv");
    let env_steps = || -> u64 {
        let csv = std::fs::read_to_string(&metrics).unwrap_or_default();
        csv.lines()
            .skip(1)
            .filter_map(|l| l.split(',').nth(3)?.parse::<u64>().ok())
            .max()
            .unwrap_or(0)
    };
    let rate_over = |secs: u64| {
        let (t0, s0) = (Instant::now(), env_steps());
        std::thread::sleep(Duration::from_secs(secs));
        (env_steps() - s0) as f64 / t0.elapsed().as_secs_f64()
    };
    let learner = supervisor(0);
    let first = supervisor(1);
    // Past the seed phase and the start-up of both hosts.
    let deadline = Instant::now() + Duration::from_secs(120);
    while env_steps() < 3000 {
        assert!(
            Instant::now() < deadline,
            "the run never passed 3 000 env steps"
        );
        std::thread::sleep(Duration::from_millis(250));
    }
    let one = rate_over(20);
    let second = supervisor(2);
    std::thread::sleep(Duration::from_secs(10));
    let two = rate_over(20);
    for c in [second, first, learner] {
        stop(c);
    }
    (two, one)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    if let Some(pos) = args.iter().position(|a| a == "--child") {
        let a = &args[pos + 1..];
        let n = |i: usize| a[i].parse::<usize>().unwrap();
        match a[0].as_str() {
            "link-actor" => link_actor(n(1), n(2)),
            "tcp-actor" => tcp_actor(n(1), n(2)),
            "link-reader" => link_reader(n(1)),
            "tcp-reader" => tcp_reader(n(1)),
            "measure" => measure(),
            other => panic!("unknown child role {other}"),
        }
        return;
    }
    if !netns::is_root() {
        eprintln!("cash bench link: making network namespaces needs root");
        std::process::exit(1);
    }
    // The measurements run inside the learner namespace (its addresses are there); this
    // process makes the namespaces, waits, and removes them whatever happened.
    let hosts = Hosts::make();
    let status = hosts
        .child(0, &["measure".into()])
        .wait()
        .expect("waiting for the measurements");
    drop(hosts);
    std::process::exit(if status.success() { 0 } else { 1 });
}

/// Every measurement, from inside the learner namespace.
fn measure() {
    let hosts = Hosts::named();
    let dir = std::env::temp_dir().join(format!("cash-bench-link-{}", bench_id()));
    std::fs::create_dir_all(&dir).unwrap();
    println!(
        "# link: cash-link (iceoryx2 link over zenoh, ours) vs bincode 2 over TCP (ref), between network namespaces"
    );
    let links = [start_link(&hosts, &dir, 0), start_link(&hosts, &dir, 1)];
    // Totals are whole batches: each side counts records until it has them all.
    for (batch, total) in [
        (16usize, 16 * 12_500),
        (64, 64 * 15_625),
        (256, 256 * 7_800),
    ] {
        let reference = median(
            (0..REPEATS)
                .map(|_| tcp_transitions(&hosts, batch, total))
                .collect(),
        );
        let runs: Vec<(f64, f64)> = (0..REPEATS)
            .map(|_| link_transitions(&hosts, batch, total))
            .collect();
        let worst = runs
            .iter()
            .map(|r| r.1)
            .fold(0.0, |m: f64, r| if r.abs() > m.abs() { r } else { m });
        println!(
            "# batch {batch}: {total} transitions a run; through the link {:+.3} % lost (negative: duplicated) at worst",
            100.0 * worst
        );
        let ours = median(runs.into_iter().map(|r| r.0).collect());
        bench_line(
            &format!("link_transitions_batch{batch}"),
            ours,
            reference,
            true,
            "Mtransitions/s",
        );
    }
    let sizes = [(4usize, 1usize << 20), (20, 5 << 20)];
    let mut pids: Vec<u32> = links.iter().map(Child::id).collect();
    let mut one_host = Vec::new();
    for (mb, floats) in sizes {
        let (ours, reference) = (
            link_broadcast(&hosts, floats, 1, &pids),
            tcp_broadcast(&hosts, floats, 1),
        );
        bench_line(
            &format!("link_params_{mb}MB_1host"),
            ours.ms,
            reference.ms,
            false,
            "ms",
        );
        one_host.push((ours, reference));
    }
    let third = start_link(&hosts, &dir, 2);
    pids.push(third.id());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    for ((mb, floats), (ours_1, ref_1)) in sizes.into_iter().zip(one_host) {
        let (ours, reference) = (
            link_broadcast(&hosts, floats, 2, &pids),
            tcp_broadcast(&hosts, floats, 2),
        );
        bench_line(
            &format!("link_params_{mb}MB_2hosts"),
            ours.ms,
            reference.ms,
            false,
            "ms",
        );
        // What bounds the ratio below where the hosts share one machine's cores: the CPU time a
        // broadcast costs all of them, which a second host adds to, spread over `cores`.
        println!(
            "# {mb} MB: CPU ms per broadcast, all hosts' processes (the learner host's): to 1 host ours {:.0} ({:.0}) ref {:.0} ({:.0}), to 2 hosts ours {:.0} ({:.0}) ref {:.0} ({:.0}); on {cores} cores the time to 2 hosts is at least ours {:.0} ms ref {:.0} ms",
            ours_1.cpu_ms,
            ours_1.sender_cpu_ms,
            ref_1.cpu_ms,
            ref_1.sender_cpu_ms,
            ours.cpu_ms,
            ours.sender_cpu_ms,
            reference.cpu_ms,
            reference.sender_cpu_ms,
            ours.cpu_ms / cores as f64,
            reference.cpu_ms / cores as f64,
        );
        // Time to 2 hosts over time to 1: 1.0 is perfectly flat.
        bench_line(
            &format!("link_params_{mb}MB_2hosts_over_1host"),
            ours.ms / ours_1.ms,
            reference.ms / ref_1.ms,
            false,
            "x",
        );
    }
    for c in links.into_iter().chain([third]) {
        stop(c);
    }
    for ns in 0..3 {
        let _ = RunScope::new(&run_id(ns)).map(|s| s.remove_resources());
    }
    let (two, one) = run_gains_a_host(&hosts, &dir);
    // Ours: the run with both actor hosts; ref: the same run before the second joined.
    bench_line(
        "link_run_env_steps_2hosts_vs_1host",
        two,
        one,
        true,
        "env steps/s",
    );
    let _ = std::fs::remove_dir_all(&dir);
}
