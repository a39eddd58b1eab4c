//! `deploy/cash bench cache`: cache query latency and throughput of the real `cash-cache-server`
//! process, over iceoryx2 (as actors ask) and over HTTP (as other tools do), for 1, 8 and 64
//! cached policies and K = 8 and 64 candidate actions, on dm_control walker's dimensions (obs
//! 24, act 6) with `cpu`-preset world models; then queries/s with 4 concurrent iceoryx2 clients.
//!
//! Reference: `scripts/bench_tdmpc_reference.py query`, the same query in one Python process
//! (PyTorch world models, SciPy's kendalltau), one thread — what a researcher would write without
//! a service — over as many models as the server ranks (the stored ones and the online one). Its
//! latencies have no transport at all; ours include the round trip.
//! `CASH_BENCH_OURS_ONLY=1` skips it.

use std::collections::HashMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[path = "../../learner/benches/common/pytorch.rs"]
mod pytorch;
use pytorch::pytorch_reference_values;

use cash::policy::{CachedPolicy, NetworkKind};
use cash::store::{Entry, Store};
use cash_proto::config::TdmpcConfig;
use cash_proto::services::{self, CacheClient, Sizing};
use cash_proto::RunScope;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

const OBS: usize = 24;
const ACT: usize = 6;
const POLICIES: [usize; 3] = [1, 8, 64];
const CANDIDATES: [usize; 2] = [8, 64];
const SECONDS: f64 = 2.0;
const CLIENTS: usize = 4;
const TIMEOUT: Duration = Duration::from_secs(30);

struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn kind() -> NetworkKind {
    NetworkKind::Tdmpc {
        obs_dim: OBS,
        act_dim: ACT,
        config: Box::new(TdmpcConfig::default()),
    }
}

/// A store of `n` world models with parameters from N(0, 0.02), as the reference draws them.
fn fill_store(dir: &Path, n: usize) {
    let (mut store, _) = Store::open(dir).unwrap();
    let normal = Normal::new(0.0f32, 0.02).unwrap();
    for i in 0..n {
        let mut policy = CachedPolicy::untrained(&kind()).unwrap();
        let layout = policy.layout();
        let mut rng = StdRng::seed_from_u64(i as u64);
        let params: Vec<f32> = (0..layout.len()).map(|_| normal.sample(&mut rng)).collect();
        let header = cash_proto::ParamsHeader {
            layout_hash: layout.hash(),
            len: params.len() as u32,
            ..Default::default()
        };
        policy.load_published(&header, &params).unwrap();
        let entry = Entry::new(
            &format!("policy-{i}"),
            "dmc-walker-walk",
            "bench",
            kind(),
            layout.hash(),
        );
        let tensors: HashMap<_, _> = policy.named_tensors().into_iter().collect();
        store.insert(entry, tensors).unwrap();
    }
}

fn start_server(run_dir: &Path, run_id: &str, port: u16) -> Server {
    let config = run_dir.join("config.toml");
    std::fs::write(
        &config,
        format!(
            "[env]\nid = \"dmc-walker-walk\"\n[learner]\nalgorithm = \"tdmpc\"\n[cache]\nhttp_addr = \"127.0.0.1:{port}\"\n"
        ),
    )
    .unwrap();
    let exe = std::env::current_exe().unwrap();
    let bin = exe
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .join("cash-cache-server");
    let child = Command::new(&bin)
        .args(["--config", config.to_str().unwrap(), "--run-id", run_id])
        .args(["--run-dir", run_dir.to_str().unwrap()])
        .arg("--log")
        .arg(run_dir.join("cache-server.jsonl"))
        .env("OPENBLAS_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{}: {e} (deploy/cash bench cache builds it)", bin.display()));
    Server(child)
}

struct Query {
    state: Vec<f32>,
    candidates: Vec<f32>,
    estimates: Vec<f64>,
}

impl Query {
    fn random(k: usize, seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        Self {
            state: (0..OBS).map(|_| rng.random_range(-1.0..1.0)).collect(),
            candidates: (0..k * ACT).map(|_| rng.random_range(-1.0..1.0)).collect(),
            estimates: (0..k).map(|_| rng.random_range(0.0..1.0)).collect(),
        }
    }

    fn json(&self) -> String {
        serde_json::json!({
            "state": self.state,
            "candidates": self.candidates.chunks(ACT).collect::<Vec<_>>(),
            "estimates": self.estimates,
        })
        .to_string()
    }
}

/// p50 and p99 of `ask`'s latency in µs over `SECONDS` (at least 5 calls).
fn latencies(mut ask: impl FnMut()) -> (f64, f64) {
    for _ in 0..2 {
        ask();
    }
    let mut times = Vec::new();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < SECONDS || times.len() < 5 {
        let t = Instant::now();
        ask();
        times.push(t.elapsed().as_secs_f64() * 1e6);
    }
    times.sort_by(f64::total_cmp);
    let p99 = times[((times.len() as f64 * 0.99) as usize).min(times.len() - 1)];
    (times[times.len() / 2], p99)
}

fn client(
    run_id: &str,
    name: &str,
    k: usize,
) -> (iceoryx2::prelude::Node<services::Ipc>, CacheClient) {
    let scope = RunScope::new(run_id).unwrap();
    let node = services::node(&scope, name).unwrap();
    let client = CacheClient::open(&node, Sizing { actors: 1 }, 0, (OBS, ACT, k)).unwrap();
    (node, client)
}

/// Queries/s of `CLIENTS` iceoryx2 clients asking at once, each from its own thread and node.
fn concurrent(run_id: &str, k: usize) -> f64 {
    let start = Instant::now();
    let threads: Vec<_> = (0..CLIENTS)
        .map(|c| {
            let run_id = run_id.to_owned();
            std::thread::spawn(move || {
                let (_node, client) = client(&run_id, &format!("bench-client-{c}"), k);
                let q = Query::random(k, 100 + c as u64);
                let mut n = 0u64;
                while start.elapsed().as_secs_f64() < SECONDS {
                    client
                        .query(&q.state, &q.candidates, &q.estimates, TIMEOUT)
                        .unwrap();
                    n += 1;
                }
                n
            })
        })
        .collect();
    let total: u64 = threads.into_iter().map(|t| t.join().unwrap()).sum();
    total as f64 / start.elapsed().as_secs_f64()
}

fn main() {
    let only_ours = std::env::var_os("CASH_BENCH_OURS_ONLY").is_some();
    let mut lines = Vec::new();
    for &policies in &POLICIES {
        let tmp = tempfile::tempdir().unwrap();
        fill_store(&tmp.path().join("cache"), policies);
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let run_id = format!("bcache{}p{policies}", std::process::id());
        let _server = start_server(tmp.path(), &run_id, port);
        let agent: ureq::Agent = ureq::Agent::config_builder().build().into();
        let url = format!("http://127.0.0.1:{port}/v1/query");
        for &k in &CANDIDATES {
            let q = Query::random(k, k as u64);
            let (_node, ipc) = client(&run_id, "bench-client", k);
            // The server may still be loading its store.
            let ready = Instant::now();
            while ipc
                .query(&q.state, &q.candidates, &q.estimates, TIMEOUT)
                .is_err()
            {
                assert!(
                    ready.elapsed() < Duration::from_secs(120),
                    "the cache-server did not answer"
                );
                std::thread::sleep(Duration::from_millis(100));
            }
            let answer = ipc
                .query(&q.state, &q.candidates, &q.estimates, TIMEOUT)
                .unwrap();
            assert_eq!(
                answer.ranking.len(),
                policies + 1,
                "every stored policy and the online one"
            );
            let (ipc50, ipc99) = latencies(|| {
                ipc.query(&q.state, &q.candidates, &q.estimates, TIMEOUT)
                    .unwrap();
            });
            let body = q.json();
            let (http50, http99) = latencies(|| {
                let mut r = agent
                    .post(&url)
                    .header("content-type", "application/json")
                    .send(&body)
                    .unwrap();
                r.body_mut().read_to_string().unwrap();
            });
            let qps = concurrent(&run_id, k);
            let reference = if only_ours {
                vec![f64::NAN; 3]
            } else {
                // The server ranks the online policy beside the stored ones: so does the reference.
                let (p, kk) = ((policies + 1).to_string(), k.to_string());
                pytorch_reference_values(&["query", &p, &kk, &SECONDS.to_string()], 3)
            };
            let name = format!("policies{policies}_k{k}");
            for (what, ours, r) in [
                ("ipc_p50", ipc50, reference[0]),
                ("ipc_p99", ipc99, reference[1]),
                ("http_p50", http50, reference[0]),
                ("http_p99", http99, reference[1]),
            ] {
                lines.push(format!(
                    "BENCH cache_{what}_{name}_vs_pytorch ours={ours:.1} ref={r:.1} ratio={:.3} unit=us",
                    r / ours
                ));
            }
            lines.push(format!(
                "BENCH cache_ipc_{CLIENTS}clients_{name}_vs_pytorch ours={qps:.1} ref={:.1} ratio={:.3} unit=queries/s",
                reference[2],
                qps / reference[2]
            ));
            eprintln!("{}", lines[lines.len() - 5..].join("\n"));
        }
    }
    for line in lines {
        println!("{line}");
    }
}
