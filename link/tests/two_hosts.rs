//! Two hosts on one machine: two network namespaces joined by a veth pair, made by this test
//! (as root) and removed after it. A learner host in one namespace, an actors host in the other,
//! each its own supervisor, run directory and iceoryx2 namespace (run id); zenoh over TCP
//! between the two addresses this test gave its namespaces, with multicast scouting off, so that
//! no traffic leaves them. SAC on Pendulum must learn with every env step made on the actors host.
//!
//! Needs the main workspace's binaries beside this crate's (`deploy/cash test` builds both into
//! one target directory). Skipped, with the reason printed, where namespaces cannot be made.

use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::time::{Duration, Instant};

mod common {
    pub(crate) mod netns;
}
use common::netns::{is_root, learner_address, Namespaces};

/// The subnets of this test's namespaces: 10.213.<host>.0/24.
const NET: u8 = 213;

/// The directory of the run's binaries: this test's own target directory (tests run from
/// `<target>/release/deps`).
fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().and_then(Path::parent).unwrap().to_path_buf()
}

/// A directory of this test's own, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("cash-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The shipped SAC Pendulum config at `total` env steps, its runs under `runs`, with `link`
/// appended as this host's `[link]` section.
fn host_config(dir: &Path, name: &str, runs: &Path, total: u64, link: &str) -> PathBuf {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/sac-pendulum.toml");
    let mut text = std::fs::read_to_string(shipped).unwrap();
    for (from, to) in [
        (
            "total_env_steps = 20000".to_string(),
            format!("total_env_steps = {total}"),
        ),
        ("eval_every = 2000".into(), format!("eval_every = {total}")),
        (
            "runs_dir = \"runs\"".into(),
            format!("runs_dir = \"{}\"", runs.display()),
        ),
    ] {
        assert!(
            text.contains(&from),
            "sac-pendulum.toml no longer holds `{from}`"
        );
        text = text.replace(&from, &to);
    }
    text.push_str(link);
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// Waits for `child` up to `deadline`; kills it past that.
fn wait(mut child: Child, deadline: Instant) -> (Output, bool) {
    let mut late = false;
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            late = true;
            let _ = child.kill();
            break;
        }
        // A test harness waiting on its children; the system under test never polls.
        std::thread::sleep(Duration::from_millis(200));
    }
    (child.wait_with_output().unwrap(), late)
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// A two-host run of the shipped SAC Pendulum config at `total` env steps: its namespaces, its
/// configs and run ids, and where each host keeps its runs.
struct TwoHostRun {
    hosts: Namespaces,
    tmp: TempDir,
    supervisor: PathBuf,
    configs: [PathBuf; 2],
    ids: [String; 2],
}

/// Index of the learner host and of the actors host in a [`TwoHostRun`]'s arrays.
const LEARNER: usize = 0;
const ACTORS: usize = 1;
const RUNS: [&str; 2] = ["learner-runs", "actor-runs"];

impl TwoHostRun {
    /// The run's namespaces and configs; `Err` with the reason where namespaces cannot be made.
    fn make(tag: &str, total: u64) -> Result<Self, String> {
        if !is_root() {
            return Err("network namespaces need root".into());
        }
        let hosts = Namespaces::make(tag, std::process::id(), 1, NET)
            .map_err(|e| format!("network namespaces cannot be made here ({e})"))?;
        let supervisor = bin_dir().join("cash-supervisor");
        assert!(
            supervisor.is_file() && bin_dir().join("cash-link").is_file(),
            "{}: cash-supervisor and cash-link must be built into one target directory (deploy/cash test does)",
            bin_dir().display()
        );
        let tmp = TempDir::new(tag);
        let endpoint = format!("tcp/{}:7447", learner_address(NET, ACTORS));
        let links = [
            format!("\n[link]\nrole = \"learner\"\nlisten = [\"{endpoint}\"]\nactors = []\n"),
            format!("\n[link]\nrole = \"actors\"\nconnect = [\"{endpoint}\"]\nactors = [0]\n"),
        ];
        let configs = [LEARNER, ACTORS].map(|h| {
            let runs = tmp.path().join(RUNS[h]);
            host_config(tmp.path(), RUNS[h], &runs, total, &links[h])
        });
        let pid = std::process::id();
        let ids = [format!("t{tag}l{pid}"), format!("t{tag}a{pid}")];
        Ok(Self {
            hosts,
            tmp,
            supervisor,
            configs,
            ids,
        })
    }

    /// Starts host `h`'s supervisor (a second start of the actors host resumes its run).
    fn start(&self, h: usize) -> Child {
        let args = [
            "run".into(),
            "--config".into(),
            self.configs[h].display().to_string(),
            "--run-id".into(),
            self.ids[h].clone(),
        ];
        self.hosts
            .command(h, &self.supervisor)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }

    /// A file of host `h`'s run directory.
    fn file(&self, h: usize, name: &str) -> PathBuf {
        self.tmp.path().join(RUNS[h]).join(&self.ids[h]).join(name)
    }

    /// The env steps the learner host's metrics.csv records so far.
    fn learner_env_steps(&self) -> u64 {
        let csv = std::fs::read_to_string(self.file(LEARNER, "metrics.csv")).unwrap_or_default();
        metric_rows(&csv).map(|(_, steps)| steps).max().unwrap_or(0)
    }

    /// Waits (the harness, not the system, polls) until the learner host has `steps` env steps.
    fn await_learner_env_steps(&self, steps: u64, deadline: Instant) {
        while self.learner_env_steps() < steps {
            assert!(
                Instant::now() < deadline,
                "the learner host never reached {steps} env steps"
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// Brings the actors host's end of the veth pair down or up.
    fn set_link(&self, up: bool) {
        self.hosts.set_link(ACTORS, up).unwrap();
    }
}

/// `(wall_s, env_steps)` of each row of a run's metrics.csv.
fn metric_rows(csv: &str) -> impl Iterator<Item = (f64, u64)> + '_ {
    csv.lines().skip(1).filter_map(|l| {
        let cols: Vec<&str> = l.split(',').collect();
        Some((cols.first()?.parse().ok()?, cols.get(3)?.parse().ok()?))
    })
}

/// Waits for both hosts' supervisors and asserts that both finished.
fn await_both(learner: Child, actors: Child) -> [String; 2] {
    let deadline = Instant::now() + Duration::from_secs(600);
    let (learner_out, learner_late) = wait(learner, deadline);
    let (actors_out, actors_late) = wait(actors, deadline);
    let (l_text, a_text) = (text(&learner_out), text(&actors_out));
    assert!(
        !learner_late && !actors_late && learner_out.status.success() && actors_out.status.success(),
        "learner host (late: {learner_late}):\n{l_text}\nactors host (late: {actors_late}):\n{a_text}"
    );
    [l_text, a_text]
}

/// `"key":<number>` in a JSON log line.
fn json_number(line: &str, key: &str) -> Option<u64> {
    let rest = line.split(&format!("\"{key}\":")).nth(1)?;
    rest.split([',', '}']).next()?.trim().parse().ok()
}

#[test]
fn sac_learns_pendulum_with_every_env_step_made_on_the_other_host() {
    let total = 5000;
    let run = match TwoHostRun::make("lk", total) {
        Ok(r) => r,
        Err(reason) => {
            println!("skipped: {reason}");
            return;
        }
    };
    let [l_text, _] = await_both(run.start(LEARNER), run.start(ACTORS));

    // Which processes ran where.
    let processes = |h: usize| std::fs::read_to_string(run.file(h, "processes.json")).unwrap();
    let (l_procs, a_procs) = (processes(LEARNER), processes(ACTORS));
    assert!(
        l_procs.contains("learner") && !l_procs.contains("actor-") && l_procs.contains("link"),
        "learner host ran {l_procs}"
    );
    assert!(
        a_procs.contains("actor-0") && !a_procs.contains("\"learner\"") && a_procs.contains("link"),
        "actors host ran {a_procs}"
    );
    // The learner host's record: every env step of the run, all made on the other host, and an
    // evaluation far above a random policy's (about −1 200 to −1 600).
    let eval: f64 = l_text
        .split("last evaluation return ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no evaluation on the learner host: {l_text}"));
    assert!(
        eval > -700.0,
        "evaluation return {eval} after {total} env steps: {l_text}"
    );
    assert!(
        l_text.contains(&format!(": {total} env steps")),
        "the learner host does not report {total} env steps: {l_text}"
    );
}

/// The actors host's supervisor killed (SIGKILL) and started again, the veth cut for 10 s, then
/// the learner host's supervisor killed and started again: the run goes on from where the
/// learner stands, the restarted learner resumes from its checkpoint and replay log while the
/// actors wait, and the learner's exact counts show every env step taken once, none lost.
#[test]
fn hosts_killed_and_restarted_and_a_cut_link_lose_no_transition() {
    let total = 6000;
    let run = match TwoHostRun::make("kc", total) {
        Ok(r) => r,
        Err(reason) => {
            println!("skipped: {reason}");
            return;
        }
    };
    let deadline = Instant::now() + Duration::from_secs(600);
    let learner = run.start(LEARNER);
    let mut actors = run.start(ACTORS);
    run.await_learner_env_steps(1500, deadline);
    actors.kill().unwrap();
    let killed = actors.wait_with_output().unwrap();
    let before_kill = run.learner_env_steps();
    let actors = run.start(ACTORS);
    run.await_learner_env_steps(before_kill + 1000, deadline);
    let cut_at = run.learner_env_steps();
    run.set_link(false);
    std::thread::sleep(Duration::from_secs(10));
    run.set_link(true);
    run.await_learner_env_steps(cut_at + 1000, deadline);
    let mut learner = learner;
    learner.kill().unwrap();
    let learner_killed = learner.wait_with_output().unwrap();
    let learner_killed_at = run.learner_env_steps();
    let [l_text, a_text] = await_both(run.start(LEARNER), actors);
    let context = format!(
        "learner host, first start:\n{}\nsecond start:\n{l_text}\nactors host, first start:\n{}\nsecond start:\n{a_text}",
        text(&learner_killed),
        text(&killed)
    );

    // The restarted actor resumed from the learner's count instead of starting again from zero.
    let actor_log = std::fs::read_to_string(run.file(ACTORS, "logs/actor-0.jsonl")).unwrap();
    let resumed = actor_log
        .lines()
        .find(|l| l.contains("resuming after a restart"))
        .and_then(|l| json_number(l, "env_steps"))
        .unwrap_or_else(|| panic!("the restarted actor did not resume: {actor_log}\n{context}"));
    // Its predecessor's last count (it stopped at the supervisor's death, and said so).
    let killed_at = actor_log
        .lines()
        .find(|l| l.contains("actor finished"))
        .and_then(|l| l.split("env_steps: ").nth(1))
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.trim().parse::<u64>().ok())
        .unwrap_or_else(|| panic!("the killed actor left no summary: {actor_log}\n{context}"));
    assert!(
        resumed > 0 && resumed <= killed_at,
        "resumed at {resumed} after the first actor stopped at {killed_at}: {actor_log}\n{context}"
    );
    // The cut stalled the stream (the learner's records pause for most of it), and after it
    // every env step arrived exactly once.
    let csv = std::fs::read_to_string(run.file(LEARNER, "metrics.csv")).unwrap();
    let rows: Vec<(f64, u64)> = metric_rows(&csv).collect();
    let stall = rows
        .windows(2)
        .filter(|w| w[0].1 >= cut_at && w[1].1 <= learner_killed_at)
        .map(|w| w[1].0 - w[0].0)
        .fold(0.0, f64::max);
    assert!(
        stall >= 8.0,
        "no pause of the learner's records after {cut_at} env steps: {csv}"
    );
    let learner_log = std::fs::read_to_string(run.file(LEARNER, "logs/learner.jsonl")).unwrap();
    assert!(
        learner_log.contains("resumed from checkpoint") && learner_log.contains("replay restored"),
        "the restarted learner did not resume: {learner_log}\n{context}"
    );
    // The restarted learner's summary: the last one.
    let finished = learner_log
        .lines()
        .rfind(|l| l.contains("learner finished"))
        .unwrap_or_else(|| panic!("no learner summary: {learner_log}\n{context}"));
    let count =
        |key: &str| json_number(finished, key).unwrap_or_else(|| panic!("{key}: {finished}"));
    assert_eq!(
        (
            count("env_steps"),
            count("replay"),
            count("lost"),
            count("taken_twice")
        ),
        (total, total, 0, 0),
        "{finished}\n{context}"
    );
}
