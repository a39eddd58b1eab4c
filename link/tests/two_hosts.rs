//! Two hosts on one machine: two network namespaces joined by a veth pair, made by this test
//! (as root) and removed after it. A learner host in one namespace, an actors host in the other,
//! each its own supervisor, run directory and iceoryx2 namespace (run id); zenoh over TCP
//! between the two addresses this test gave its namespaces, with multicast scouting off, so that
//! no traffic leaves them. SAC on Pendulum must learn with every env step made on the actors host.
//!
//! Needs the main workspace's binaries beside this crate's (`deploy/cash test` builds both into
//! one target directory). Skipped, with the reason printed, where namespaces cannot be made.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The directory of the run's binaries: this test's own target directory (tests run from
/// `<target>/release/deps`).
fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().and_then(Path::parent).unwrap().to_path_buf()
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// Two namespaces joined by a veth pair, `addresses[i]` in `names[i]`; removed when dropped.
struct TwoHosts {
    names: [String; 2],
    veth: [String; 2],
    addresses: [String; 2],
}

impl TwoHosts {
    fn make() -> Result<Self, String> {
        let pid = std::process::id();
        let subnet = 20 + pid % 200;
        let hosts = Self {
            names: [format!("cashl{pid}"), format!("casha{pid}")],
            veth: [format!("cvl{pid}"), format!("cva{pid}")],
            addresses: [format!("10.213.{subnet}.1"), format!("10.213.{subnet}.2")],
        };
        for n in &hosts.names {
            ip(&["netns", "add", n])?;
        }
        ip(&[
            "link",
            "add",
            &hosts.veth[0],
            "type",
            "veth",
            "peer",
            "name",
            &hosts.veth[1],
        ])?;
        for i in 0..2 {
            let (ns, dev) = (&hosts.names[i], &hosts.veth[i]);
            ip(&["link", "set", dev, "netns", ns])?;
            ip(&[
                "-n",
                ns,
                "addr",
                "add",
                &format!("{}/24", hosts.addresses[i]),
                "dev",
                dev,
            ])?;
            ip(&["-n", ns, "link", "set", dev, "up"])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
        }
        Ok(hosts)
    }

    /// Starts `program args` in namespace `i`.
    fn spawn(&self, i: usize, program: &Path, args: &[String]) -> Child {
        Command::new("ip")
            .args(["netns", "exec", &self.names[i]])
            .arg(program)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        // Deleting a namespace deletes the veth end inside it, and with it the pair.
        for n in &self.names {
            let _ = ip(&["netns", "del", n]);
        }
    }
}

/// Whether this process runs as root (uid 0), read from /proc.
fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status").is_ok_and(|s| {
        s.lines()
            .find(|l| l.starts_with("Uid:"))
            .and_then(|l| l.split_whitespace().nth(1))
            == Some("0")
    })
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

#[test]
fn sac_learns_pendulum_with_every_env_step_made_on_the_other_host() {
    if !is_root() {
        println!("skipped: network namespaces need root");
        return;
    }
    let hosts = match TwoHosts::make() {
        Ok(h) => h,
        Err(e) => {
            println!("skipped: network namespaces cannot be made here ({e})");
            return;
        }
    };
    let supervisor = bin_dir().join("cash-supervisor");
    assert!(
        supervisor.is_file() && bin_dir().join("cash-link").is_file(),
        "{}: cash-supervisor and cash-link must be built into one target directory (deploy/cash test does)",
        bin_dir().display()
    );
    let tmp = TempDir::new("two-hosts");
    let endpoint = format!("tcp/{}:7447", hosts.addresses[0]);
    let total = 5000;
    let learner = host_config(
        tmp.path(),
        "learner",
        &tmp.path().join("learner-runs"),
        total,
        &format!("\n[link]\nrole = \"learner\"\nlisten = [\"{endpoint}\"]\nactors = []\n"),
    );
    let actors = host_config(
        tmp.path(),
        "actors",
        &tmp.path().join("actor-runs"),
        total,
        &format!("\n[link]\nrole = \"actors\"\nconnect = [\"{endpoint}\"]\nactors = [0]\n"),
    );
    let pid = std::process::id();
    let (learner_id, actors_id) = (format!("tlkl{pid}"), format!("tlka{pid}"));
    let run = |config: &Path, id: &str| -> Vec<String> {
        vec![
            "run".into(),
            "--config".into(),
            config.display().to_string(),
            "--run-id".into(),
            id.into(),
        ]
    };
    let learner_host = hosts.spawn(0, &supervisor, &run(&learner, &learner_id));
    let actors_host = hosts.spawn(1, &supervisor, &run(&actors, &actors_id));
    let deadline = Instant::now() + Duration::from_secs(600);
    let (learner_out, learner_late) = wait(learner_host, deadline);
    let (actors_out, actors_late) = wait(actors_host, deadline);
    let (l_text, a_text) = (text(&learner_out), text(&actors_out));
    assert!(
        !learner_late && !actors_late && learner_out.status.success() && actors_out.status.success(),
        "learner host (late: {learner_late}):\n{l_text}\nactors host (late: {actors_late}):\n{a_text}"
    );

    // Which processes ran where.
    let processes = |runs: &str, id: &str| {
        std::fs::read_to_string(tmp.path().join(runs).join(id).join("processes.json")).unwrap()
    };
    let (l_procs, a_procs) = (
        processes("learner-runs", &learner_id),
        processes("actor-runs", &actors_id),
    );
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
