//! The cache-server as a real process: a policy inserted by the `cash-cache` CLI from a run's
//! checkpoint, the online policy from the params service, queries over iceoryx2 (as actors send
//! them) and over HTTP (as other tools do), and bad input refused with a reason on both.

use std::io::BufRead;
use std::path::Path;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use cash_model::tdmpc::{TdmpcShape, WorldModel};
use cash_model::{flat, Device};
use cash_proto::services::{self, CacheClient, ParamsOut, Sizing};
use cash_proto::{ParamsHeader, RunConfig, RunScope};

const OBS: usize = 3;
const ACT: usize = 1;
const K: usize = 8;

fn config(runs: &Path, port: u16) -> String {
    format!(
        r#"
[run]
name = "cache-test"
runs_dir = "{}"
[env]
id = "pendulum-v1"
[learner]
algorithm = "tdmpc"
[tdmpc]
latent_dim = 16
enc_dim = 32
mlp_dim = 32
bins = 21
[cache]
http_addr = "127.0.0.1:{port}"
http_max_body = 4096
"#,
        runs.display()
    )
}

struct Server(Child);

impl Server {
    /// Starts `cash-cache-server` as the supervisor does.
    fn start(config: &Path, run_id: &str, run_dir: &Path, log: &Path) -> Self {
        Self(
            Command::new(env!("CARGO_BIN_EXE_cash-cache-server"))
                .arg("--config")
                .arg(config)
                .args(["--run-id", run_id, "--run-dir"])
                .arg(run_dir)
                .arg("--log")
                .arg(log)
                .spawn()
                .unwrap(),
        )
    }

    /// Stops the server as a user would, with SIGTERM; true when it exited cleanly.
    fn stop(mut self) -> bool {
        // SAFETY: kill(2) has no memory effects.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        self.0.wait().is_ok_and(|s| s.success())
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // A test that failed midway: SIGKILL, and wait so that no orphan is left.
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A world model with every parameter set (the untrained one's heads are zero, so its Qs tie).
fn model(config: &RunConfig, seed: u64) -> (WorldModel, Vec<f32>) {
    let shape = TdmpcShape {
        obs_dim: OBS,
        act_dim: ACT,
        config: config.tdmpc.clone(),
    };
    let m = WorldModel::new(&shape, seed, &Device::Cpu).unwrap();
    let len = m.layout().len();
    let values: Vec<f32> = (0..len)
        .map(|i| (((i as u64 * 7919 + seed * 104_729) % 1000) as f32 / 1000.0 - 0.5) * 0.3)
        .collect();
    flat::import(&m.layout(), m.layout_vars(), &values).unwrap();
    (m, values)
}

fn cli(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_cash-cache"))
        .args(args)
        .output()
        .unwrap();
    let text = |b: Vec<u8>| String::from_utf8(b).unwrap();
    (out.status.success(), text(out.stdout), text(out.stderr))
}

fn http(method: &str, url: &str, body: &str) -> (u16, serde_json::Value) {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let mut response = if method == "GET" {
        agent.get(url).call().unwrap()
    } else {
        agent
            .post(url)
            .header("content-type", "application/json")
            .send(body)
            .unwrap()
    };
    let status = response.status().as_u16();
    let text = response.body_mut().read_to_string().unwrap();
    (
        status,
        serde_json::from_str(&text).unwrap_or(serde_json::Value::String(text)),
    )
}

#[test]
fn the_cache_server_ranks_stored_and_online_policies_for_actors_and_tools() {
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let run_dir = tmp.path().join("run");
    std::fs::create_dir_all(run_dir.join("checkpoints")).unwrap();
    let config_path = run_dir.join("config.toml");
    std::fs::write(&config_path, config(&tmp.path().join("runs"), port)).unwrap();
    let cfg = RunConfig::load(&config_path).unwrap();
    let store = run_dir.join("cache");
    let store_arg = store.to_str().unwrap();

    // 1. A trained policy goes into the store from a learner checkpoint, through the CLI.
    let (stored, _) = model(&cfg, 5);
    let tensors: Vec<_> = stored
        .named_published_vars()
        .into_iter()
        .map(|(n, v)| (n, v.as_tensor().clone()))
        .collect();
    let ckpt = cash_model::checkpoint::path_of(&run_dir.join("checkpoints"), "learner", 100);
    cash_model::checkpoint::save(&ckpt, &tensors, &serde_json::json!({})).unwrap();
    let insert = |name: &str| {
        let run = run_dir.to_str().unwrap();
        let (ok, out, err) = cli(&["insert", "--dir", store_arg, "--run", run, "--name", name]);
        assert!(ok, "{err}");
        out
    };
    let out = insert("swing-up");
    let id: u64 = out.trim().parse().unwrap();
    let (ok, out, _) = cli(&["list", "--dir", store_arg]);
    assert!(
        ok && out.contains("swing-up") && out.contains("pendulum-v1") && out.contains("tdmpc"),
        "{out}"
    );
    let (ok, _, err) = cli(&["show", "--dir", store_arg, "99"]);
    assert!(!ok && err.contains("no stored policy has id 99"), "{err}");

    // 2. The server, as the supervisor starts it.
    let run_id = format!("tcache{}", std::process::id());
    let log = tmp.path().join("cache.jsonl");
    let server = Server::start(&config_path, &run_id, &run_dir, &log);
    let scope = RunScope::new(&run_id).unwrap();
    let node = services::node(&scope, "test-actor").unwrap();
    let sizing = Sizing { actors: 1 };
    let client = CacheClient::open(&node, sizing, 0, (OBS, ACT, K)).unwrap();

    // Candidates and the rollout estimates that the stored policy's Q ranks exactly.
    let state = [0.3f32, -0.8, 0.1];
    let candidates: Vec<f32> = (0..K).map(|k| k as f32 / 4.0 - 1.0).collect();
    let mut estimates = Vec::new();
    cash::policy::CachedPolicy::Tdmpc(Box::new(stored))
        .q_values(&state, &candidates, K, 0.0, &mut estimates)
        .unwrap();
    let mut answer = None;
    let started = Instant::now();
    while answer.is_none() && started.elapsed() < Duration::from_secs(30) {
        answer = client
            .query(&state, &candidates, &estimates, Duration::from_secs(5))
            .ok();
    }
    let answer = answer.expect("the cache-server answered over iceoryx2");
    assert_eq!(answer.chosen, id, "{answer:?}");
    assert_eq!(
        answer.ranking.len(),
        1,
        "the stored policy only: the online one has no parameters yet (params_version 0) and \
         an untrained network's Q is not ranked"
    );
    assert_eq!(answer.ranking[0].distance, 0.0);
    assert_eq!(answer.params_version, 0);
    assert_eq!(answer.gap, 0.0, "no runner-up");

    // 3. The online policy arrives on the params service; equal to the stored one, it wins
    //    the tie (a cache that adds nothing never displaces it).
    let (_, values) = model(&cfg, 5);
    let params = ParamsOut::open(&node, sizing, values.len()).unwrap();
    let header = ParamsHeader {
        len: values.len() as u32,
        layout_hash: WorldModel::new(
            &TdmpcShape {
                obs_dim: OBS,
                act_dim: ACT,
                config: cfg.tdmpc.clone(),
            },
            0,
            &Device::Cpu,
        )
        .unwrap()
        .layout()
        .hash(),
        version: 4,
        ..ParamsHeader::default()
    };
    let mut answer = None;
    for _ in 0..100 {
        params.send(header, &values).unwrap();
        let a = client
            .query(&state, &candidates, &estimates, Duration::from_secs(5))
            .unwrap();
        if a.params_version == 4 {
            answer = Some(a);
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let answer = answer.expect("the online parameters arrived");
    assert_eq!((answer.chosen, answer.gap), (0, 0.0), "{answer:?}");

    // 4. Bad queries over iceoryx2: refused with the reason, the server goes on.
    let mut nan = estimates.clone();
    nan[3] = f64::NAN;
    let e = client
        .query(&state, &candidates, &nan, Duration::from_secs(5))
        .unwrap_err()
        .to_string();
    assert!(e.contains("InvalidEstimates"), "{e}");
    let e = client
        .query(&state[..2], &candidates, &estimates, Duration::from_secs(5))
        .unwrap_err()
        .to_string();
    assert!(e.contains("this client sends states of 3"), "{e}");
    assert!(client
        .query(&state, &candidates, &estimates, Duration::from_secs(5))
        .is_ok());

    // 5. HTTP, as another tool asks.
    let base = format!("http://127.0.0.1:{port}");
    let (status, health) = http("GET", &format!("{base}/v1/health"), "");
    assert_eq!(
        (
            status,
            health["policies"].as_u64(),
            health["params_version"].as_u64()
        ),
        (200, Some(1), Some(4))
    );
    let (status, list) = http("GET", &format!("{base}/v1/policies"), "");
    assert_eq!((status, list[0]["name"].as_str()), (200, Some("swing-up")));
    let (status, body) = http("GET", &format!("{base}/v1/policies/42"), "");
    assert_eq!(status, 404);
    assert!(body["error"]
        .as_str()
        .unwrap()
        .contains("no stored policy has id 42"));
    let query = serde_json::json!({
        "state": state,
        "candidates": candidates.iter().map(|c| vec![*c]).collect::<Vec<_>>(),
        "estimates": estimates,
    })
    .to_string();
    let (status, body) = http("POST", &format!("{base}/v1/query"), &query);
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["chosen"], 0);
    assert_eq!(body["online_ranked"], true);
    assert_eq!(body["ranking"][1]["name"], "swing-up");
    // Candidate actions outside the networks' [-1, 1] are refused by field, over HTTP too.
    let outside = query.replacen(&format!("[{}]", candidates[1]), "[5.0]", 1);
    let (status, body) = http("POST", &format!("{base}/v1/query"), &outside);
    assert_eq!(status, 400, "{body}");
    assert!(
        body["error"].as_str().unwrap().contains("outside [-1, 1]"),
        "{body}"
    );
    for (bad, expected) in [
        (
            r#"{"state": [0.3, -0.8, 0.1], "candidates": [[0.1]], "estimates": [1.0]}"#,
            "candidates: 1 given",
        ),
        (
            r#"{"state": [0.3], "candidates": [[0.1], [0.2]], "estimates": [1.0, 2.0]}"#,
            "state: 1 values",
        ),
        (
            r#"{"state": [0, 0, 0], "candidates": [[0.1], [0.2]], "estimates": [1e999, 2.0]}"#,
            "query: number out of range",
        ),
        (
            r#"{"state": [0, 0, 0], "candidates": [[0.1], [0.2]]}"#,
            "missing field `estimates`",
        ),
        (
            r#"{"state": [0, 0, 0], "extra": 1}"#,
            "unknown field `extra`",
        ),
    ] {
        let (status, body) = http("POST", &format!("{base}/v1/query"), bad);
        assert_eq!(status, 400, "{bad}: {body}");
        let message = body["error"].as_str().unwrap();
        assert!(message.contains(expected), "{bad}: {message}");
    }
    let huge = format!(r#"{{"state": [{}]}}"#, vec!["0.0"; 2000].join(","));
    let (status, body) = http("POST", &format!("{base}/v1/query"), &huge);
    assert_eq!(status, 413, "{body}");
    assert!(
        body["error"].as_str().unwrap().contains("length limit"),
        "{body}"
    );

    // 6. The CLI's query goes through the same API; a policy inserted while the server runs is
    //    served from the next query on.
    let query_file = tmp.path().join("query.json");
    std::fs::write(&query_file, &query).unwrap();
    let (ok, out, err) = cli(&["query", query_file.to_str().unwrap(), "--url", &base]);
    assert!(ok, "{err}");
    assert!(out.contains("\"chosen\":0"), "{out}");
    insert("again");
    let a = client
        .query(&state, &candidates, &estimates, Duration::from_secs(5))
        .unwrap();
    assert_eq!(a.ranking.len(), 3, "{a:?}");
    // The study's adversary: a copy with Q negated, stored beside its original.
    let (ok, out, err) = cli(&[
        "adversary",
        "--dir",
        store_arg,
        &id.to_string(),
        "--name",
        "anti",
    ]);
    assert!(ok, "{err}");
    let anti: u64 = out.trim().parse().unwrap();
    let (_, out, _) = cli(&["show", "--dir", store_arg, &anti.to_string()]);
    assert!(
        out.contains("\"anti\"") && out.contains("Q negated"),
        "{out}"
    );
    let idstr = id.to_string();
    let acting = ["adversary", "--dir", store_arg, &idstr, "--name", "against"];
    let (ok, out, err) = cli(&[&acting[..], &["--negate", "actions"]].concat());
    assert!(ok, "{err}");
    let (_, out, _) = cli(&["show", "--dir", store_arg, out.trim()]);
    assert!(out.contains("actions negated"), "{out}");
    let (ok, _, err) = cli(&[&acting[..], &["--negate", "rewards"]].concat());
    assert!(!ok && err.contains("--negate"), "{err}");
    let (ok, _, err) = cli(&["adversary", "--dir", store_arg, "99", "--name", "x"]);
    assert!(!ok && err.contains("no stored policy has id 99"), "{err}");
    // A policy copied into another store acts there as it does here, under its own name.
    let other = tmp.path().join("other-store");
    let other_arg = other.to_str().unwrap();
    let (ok, out, err) = cli(&["copy", "--dir", other_arg, "--from", store_arg, &idstr]);
    assert!(ok, "{err}");
    let copy: u64 = out.trim().parse().unwrap();
    let (here, _) = cash::store::Store::open(Path::new(store_arg)).unwrap();
    let (there, _) = cash::store::Store::open(&other).unwrap();
    let ((original, a), (copied, b)) = (here.get(id).unwrap(), there.get(copy).unwrap());
    assert_eq!(
        (&copied.name, &copied.source),
        (&original.name, &original.source)
    );
    let (mut act_a, mut act_b) = (vec![0.0; ACT], vec![0.0; ACT]);
    a.act(&state, &mut act_a).unwrap();
    b.act(&state, &mut act_b).unwrap();
    assert_eq!(act_a, act_b);
    let (ok, _, err) = cli(&["copy", "--dir", other_arg, "--from", store_arg, "99"]);
    assert!(!ok && err.contains("no stored policy has id 99"), "{err}");

    // The log names what was refused.
    let lines: Vec<String> = std::io::BufReader::new(std::fs::File::open(&log).unwrap())
        .lines()
        .map(Result::unwrap)
        .collect();
    assert!(
        lines
            .iter()
            .any(|l| l.contains("cache query refused") && l.contains("estimates")),
        "{lines:?}"
    );

    // SIGTERM stops the server cleanly; once this test's own ports are gone too, nothing of
    // the run is left in /dev/shm or the iceoryx2 root.
    assert!(
        server.stop(),
        "the cache-server did not exit cleanly on SIGTERM"
    );
    drop((client, params, node));
    // This test's process is the run's last: it removes what is left, as each of ours does.
    assert!(services::remove_run_files_if_last(&scope).unwrap() > 0);
    let left = scope.leftovers();
    assert!(left.is_empty(), "iceoryx2 files left: {left:?}");
}

#[test]
fn a_lone_cache_server_serves_a_store_for_tools_and_leaves_nothing_on_sigterm() {
    // The server binary with a minimal config, no training run: the store serves other tools.
    let tmp = tempfile::tempdir().unwrap();
    let port = free_port();
    let config_path = tmp.path().join("serve.toml");
    let store = tmp.path().join("store");
    let text = config(&tmp.path().join("runs"), port).replace(
        "[cache]",
        &format!("[cache]\ndir = \"{}\"", store.display()),
    );
    std::fs::write(&config_path, text).unwrap();
    let run_id = format!("tlone{}", std::process::id());
    let server = Server::start(
        &config_path,
        &run_id,
        tmp.path(),
        &tmp.path().join("cache.jsonl"),
    );
    let base = format!("http://127.0.0.1:{port}");
    let started = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the server never listened"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let (status, health) = http("GET", &format!("{base}/v1/health"), "");
    assert_eq!(
        (status, health["params_version"].as_u64()),
        (200, Some(0)),
        "{health}"
    );
    // No run publishes parameters: the online policy is left out, and the answer says so.
    let query =
        r#"{"state": [0.3, -0.8, 0.1], "candidates": [[0.1], [0.2]], "estimates": [1.0, 2.0]}"#;
    let (status, body) = http("POST", &format!("{base}/v1/query"), query);
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["online_ranked"], false, "{body}");
    assert_eq!(body["ranking"].as_array().map(Vec::len), Some(0), "{body}");
    assert!(
        server.stop(),
        "the cache-server did not exit cleanly on SIGTERM"
    );
    let left = RunScope::new(&run_id).unwrap().leftovers();
    assert!(left.is_empty(), "iceoryx2 files left: {left:?}");
}

#[test]
fn a_sigterm_at_any_point_after_start_stops_the_server_cleanly() {
    // The supervisor may stop a process that is still starting. The stop must be clean
    // whenever it comes: SIGTERM is captured before the process does anything (its first log
    // line comes after), not only once its wait set exists. Each round signals at the first
    // log line, so at a different point of the start-up.
    for round in 0..8 {
        let tmp = tempfile::tempdir().unwrap();
        let config_path = tmp.path().join("serve.toml");
        let config = config(&tmp.path().join("runs"), free_port());
        std::fs::write(&config_path, config).unwrap();
        let log = tmp.path().join("cache.jsonl");
        let run_id = format!("tstop{}r{round}", std::process::id());
        let server = Server::start(&config_path, &run_id, tmp.path(), &log);
        let started = Instant::now();
        while std::fs::metadata(&log).map_or(true, |m| m.len() == 0) {
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "the server never logged"
            );
            std::thread::sleep(Duration::from_micros(200));
        }
        assert!(
            server.stop(),
            "round {round}: the cache-server did not exit cleanly on a SIGTERM at start-up"
        );
        let left = RunScope::new(&run_id).unwrap().leftovers();
        assert!(
            left.is_empty(),
            "round {round}: iceoryx2 files left: {left:?}"
        );
    }
}
