//! Starts the processes of a run, restarts a crashed one with exponential backoff up to a limit
//! within a time window, stops them all on Ctrl-C/SIGTERM/SIGHUP or when the actors have
//! finished, and removes the run's iceoryx2 resources at the end. Its children die with it: each
//! gets SIGTERM from the kernel when the supervisor dies, however it dies (PR_SET_PDEATHSIG), and
//! ignores the hang-up that reaches the whole process group when a terminal closes, so that the
//! supervisor stops them in order (final checkpoint first) instead.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use cash_proto::config::HostRole;
use cash_proto::{RunConfig, RunScope};
use tokio::signal::unix::{signal, SignalKind};
use tokio::sync::mpsc;

use crate::metrics::{self, MetricsWriter, RunStats};
use crate::plot;
use crate::progress::Progress;
use crate::run_dir::RunDir;

/// How a run is started.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The run config file.
    pub config: PathBuf,
    /// Run id; a fresh `<name>-<time>` when `None`. Reusing an id resumes that run's learner.
    pub run_id: Option<String>,
    /// Overrides `run.runs_dir`.
    pub runs_dir: Option<PathBuf>,
    /// Overrides `run.seed`; the run directory's config.toml records the seed used.
    pub seed: Option<u64>,
    /// Directory holding the binaries of the run's processes (`cash-learner`, `cash-actor`,
    /// `cash-planner`, `cash-cache-server`).
    pub bin_dir: PathBuf,
}

/// What a finished run reports.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RunOutcome {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Env steps of all actors.
    pub env_steps: u64,
    /// Learner updates.
    pub updates: u64,
    /// The last evaluation's mean return.
    pub last_eval: Option<f64>,
    /// Restarts of crashed processes.
    pub restarts: u32,
    /// The run's wall-clock seconds, over all its starts (metrics.csv's `wall_s`).
    pub wall_s: f64,
    /// Whether the run stopped because it was asked to (signal) before finishing.
    pub interrupted: bool,
    /// Every restart: process, how it had exited, the run's wall-clock seconds then.
    #[serde(default)]
    pub restart_log: Vec<(String, String, f64)>,
    /// The run had finished before this start: nothing was run, the outcome is the one recorded.
    #[serde(default)]
    pub already_finished: bool,
}

/// What a process of a run does; each role is one binary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Learner,
    Planner,
    CacheServer,
    /// Actor `index` of `actor.count`.
    Actor(usize),
    /// The host-to-host link of a multi-host run (`[link]`).
    Link,
}

impl Role {
    /// The processes `config` runs on this host, learner first: the learner unless this is an
    /// actors host; the planner and cache-server where actors run (plans and cache queries do not
    /// cross hosts); this host's actors; the link in a multi-host run.
    fn all(config: &RunConfig) -> Vec<Role> {
        let link = &config.link;
        let mut roles = Vec::new();
        if link.role != HostRole::Actors {
            roles.push(Role::Learner);
        }
        let actors = link.local_actors(config.actor.count);
        if !actors.is_empty() {
            if config.plans() {
                roles.push(Role::Planner);
            }
            if config.cache.serve {
                roles.push(Role::CacheServer);
            }
        }
        roles.extend(actors.into_iter().map(Role::Actor));
        if link.enabled() {
            roles.push(Role::Link);
        }
        roles
    }

    /// The name of its log files and of its `restart` rows.
    fn name(self) -> String {
        match self {
            Role::Learner => "learner".into(),
            Role::Planner => "planner".into(),
            Role::CacheServer => "cache-server".into(),
            Role::Actor(i) => format!("actor-{i}"),
            Role::Link => "link".into(),
        }
    }

    fn binary(self) -> &'static str {
        match self {
            Role::Learner => "cash-learner",
            Role::Planner => "cash-planner",
            Role::CacheServer => "cash-cache-server",
            Role::Actor(_) => "cash-actor",
            Role::Link => "cash-link",
        }
    }

    /// Arguments besides those every process gets; `resumed`: the run already has env steps (a
    /// resumed run, or a process started again), so an actor waits for the learner, and actor 0
    /// learns where the run last evaluated (`evaluated_through`, its env steps then).
    fn extra_args(self, resumed: bool, evaluated_through: u64) -> Vec<String> {
        match self {
            Role::Actor(i) if resumed => {
                let mut args = vec!["--index".into(), i.to_string(), "--await-learner".into()];
                if i == 0 && evaluated_through > 0 {
                    args.extend(["--evaluated-through".into(), evaluated_through.to_string()]);
                }
                args
            }
            Role::Actor(i) => vec!["--index".into(), i.to_string()],
            Role::Learner | Role::Planner | Role::CacheServer | Role::Link => Vec::new(),
        }
    }

    /// Whether it ends by itself when the run is done (actors, learner), rather than serving
    /// until it is stopped (planner, cache-server).
    fn runs_to_end(self) -> bool {
        matches!(self, Role::Learner | Role::Actor(_))
    }

    /// Threads for its products (candle and OpenBLAS).
    fn threads(self, config: &RunConfig) -> usize {
        match self {
            Role::Learner => config.learner.threads,
            Role::Planner | Role::CacheServer | Role::Actor(_) | Role::Link => 1,
        }
    }
}

struct Proc {
    role: Role,
    name: String,
    /// The binary, in the directory of the run's binaries.
    path: PathBuf,
    threads: usize,
    pid: Option<u32>,
    generation: u32,
    /// When this process was restarted within the current window.
    recent_restarts: std::collections::VecDeque<tokio::time::Instant>,
    finished: bool,
    restart_at: Option<tokio::time::Instant>,
}

impl Proc {
    /// A process not started yet, of `role`, its binary in `bin_dir` (checked to exist).
    fn new(role: Role, config: &RunConfig, bin_dir: &Path) -> anyhow::Result<Self> {
        let path = bin_dir.join(role.binary());
        let build = match role {
            // A workspace of its own (zenoh): see the root Cargo.toml.
            Role::Link => "deploy/cash build-link",
            _ => "cargo build --release",
        };
        anyhow::ensure!(
            path.is_file(),
            "{}: binary not found (build with `{build}`)",
            path.display()
        );
        Ok(Self {
            role,
            name: role.name(),
            path,
            threads: role.threads(config),
            pid: None,
            generation: 0,
            recent_restarts: Default::default(),
            finished: false,
            restart_at: None,
        })
    }
}

struct Exit {
    name: String,
    generation: u32,
    success: bool,
    status: String,
}

/// The process an exit report is about (`None` for a stale report of an earlier generation).
fn exited<'a>(procs: &'a mut [Proc], exit: &Exit) -> Option<&'a mut Proc> {
    procs
        .iter_mut()
        .find(|p| p.name == exit.name && p.generation == exit.generation)
}

fn send_signal(pid: u32, sig: libc::c_int) {
    // SAFETY: kill(2) has no memory effects; a stale pid at worst yields ESRCH.
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

/// Runs the config's processes to the end of the run.
pub async fn run(opts: RunOptions) -> anyhow::Result<RunOutcome> {
    let mut config = RunConfig::load(&opts.config)?;
    if let Some(seed) = opts.seed {
        config.run.seed = seed;
    }
    let runs_dir = opts
        .runs_dir
        .clone()
        .unwrap_or_else(|| config.run.runs_dir.clone());
    let id = opts
        .run_id
        .clone()
        .unwrap_or_else(|| RunDir::new_id(&config.run.name));
    let scope = RunScope::new(&id).map_err(anyhow::Error::msg)?;
    let dir = RunDir::create(&runs_dir, &id, &config)?;
    if let Ok(text) = std::fs::read_to_string(dir.finished_json()) {
        let mut outcome: RunOutcome = serde_json::from_str(&text).map_err(|e| {
            anyhow::anyhow!("{}: not a run outcome: {e}", dir.finished_json().display())
        })?;
        outcome.already_finished = true;
        tracing::info!(run_id = %id, "run already finished; nothing to do");
        return Ok(outcome);
    }
    let mut procs = Role::all(&config)
        .into_iter()
        .map(|role| Proc::new(role, &config, &opts.bin_dir))
        .collect::<anyhow::Result<Vec<_>>>()?;
    tracing::info!(run_id = %id, dir = %dir.root.display(), "run starting");

    let (metrics_tx, mut metrics_rx) = mpsc::unbounded_channel();
    let stop_metrics = Arc::new(AtomicBool::new(false));
    let receiver = metrics::spawn_receiver(
        scope.clone(),
        config.actor.count,
        metrics_tx,
        stop_metrics.clone(),
    );
    let (exit_tx, mut exit_rx) = mpsc::unbounded_channel::<Exit>();
    let tensorboard = config.supervisor.tensorboard.then(|| dir.tensorboard());
    let mut csv = MetricsWriter::open(
        &dir.metrics_csv(),
        tensorboard.as_deref(),
        config.learner.algorithm,
    )?;
    // A resumed run's stats hold its earlier starts' rows too: its plot shows the whole run, and
    // a restarted actor 0 learns where the run last evaluated.
    let mut stats = RunStats::continuing(
        &dir.metrics_csv(),
        config.actor.count,
        config.learner.algorithm,
    )?;
    let mut progress = Progress::new(config.run.total_env_steps);

    for p in &mut procs {
        spawn(p, &dir, &exit_tx, stats.evaluated_through())?;
    }
    write_processes(&dir, &procs);

    let mut sigterm = signal(SignalKind::terminate())?;
    let mut sigint = signal(SignalKind::interrupt())?;
    let mut sighup = signal(SignalKind::hangup())?;
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    let mut last_plot = Instant::now();
    let mut interrupted = false;
    let mut failure: Option<String> = None;
    let mut restart_log = Vec::new();
    let window = Duration::from_secs(config.supervisor.restart_window_s);
    let backoff = |restarts: usize| {
        let ms = config
            .supervisor
            .restart_backoff_ms
            .saturating_mul(1 << restarts.min(16));
        Duration::from_millis(ms.min(config.supervisor.restart_backoff_max_ms))
    };

    loop {
        tokio::select! {
            _ = sigterm.recv() => { interrupted = true; break; }
            _ = sigint.recv() => { interrupted = true; break; }
            _ = sighup.recv() => { interrupted = true; break; }
            Some(record) = metrics_rx.recv() => {
                metrics::ingest(&mut stats, &mut csv, &record)?;
                progress.update(&stats);
            }
            Some(exit) = exit_rx.recv() => {
                let Some(p) = exited(&mut procs, &exit) else { continue };
                p.pid = None;
                if exit.success && p.role.runs_to_end() {
                    p.finished = true;
                    tracing::info!(process = %p.name, "finished");
                } else {
                    let now = tokio::time::Instant::now();
                    while p.recent_restarts.front().is_some_and(|t| now.duration_since(*t) >= window) {
                        p.recent_restarts.pop_front();
                    }
                    if p.recent_restarts.len() >= config.supervisor.max_restarts as usize {
                        failure = Some(format!("{} exited ({}) after {} restarts within supervisor.restart_window_s = {} s (supervisor.max_restarts = {}); see {}", p.name, exit.status, p.recent_restarts.len(), config.supervisor.restart_window_s, config.supervisor.max_restarts, dir.stderr(&p.name).display()));
                        break;
                    }
                    let wait = backoff(p.recent_restarts.len());
                    tracing::warn!(process = %p.name, status = %exit.status, restart_in_ms = wait.as_millis() as u64, "process exited; restarting");
                    progress.println(format!("{} exited ({}); restarting in {} ms", p.name, exit.status, wait.as_millis()));
                    csv.write_restart(&p.name, &exit.status, stats.env_steps(), stats.updates)?;
                    restart_log.push((p.name.clone(), exit.status.clone(), csv.run_seconds()));
                    p.recent_restarts.push_back(now);
                    p.restart_at = Some(now + wait);
                }
            }
            _ = tick.tick() => {
                progress.tick(&stats);
                let now = tokio::time::Instant::now();
                let mut spawned = false;
                for p in procs.iter_mut().filter(|p| p.restart_at.is_some_and(|t| t <= now)) {
                    p.restart_at = None;
                    spawn(p, &dir, &exit_tx, stats.evaluated_through())?;
                    spawned = true;
                }
                if spawned {
                    write_processes(&dir, &procs);
                }
                if last_plot.elapsed().as_secs() >= config.supervisor.plot_every_s {
                    last_plot = Instant::now();
                    csv.flush()?;
                    if let Err(e) = plot::draw(&dir.curves_png(), &config.run.name, &stats, config.run.total_env_steps) {
                        tracing::warn!(error = %e, "curves.png not drawn");
                    }
                }
                if procs.iter().filter(|p| p.role.runs_to_end()).all(|p| p.finished) {
                    break;
                }
            }
        }
    }

    // Stop whatever is still running: SIGTERM, then SIGKILL after the grace period.
    let timeout = Duration::from_millis(config.supervisor.stop_timeout_ms);
    for p in procs.iter().filter(|p| p.pid.is_some()) {
        send_signal(p.pid.unwrap_or_default(), libc::SIGTERM);
    }
    let deadline = tokio::time::Instant::now() + timeout;
    while procs.iter().any(|p| p.pid.is_some()) {
        tokio::select! {
            Some(exit) = exit_rx.recv() => {
                if let Some(p) = exited(&mut procs, &exit) {
                    p.pid = None;
                }
            }
            Some(record) = metrics_rx.recv() => {
                metrics::ingest(&mut stats, &mut csv, &record)?;
            }
            _ = tokio::time::sleep_until(deadline) => {
                for p in procs.iter().filter(|p| p.pid.is_some()) {
                    tracing::warn!(process = %p.name, "did not stop in time; killed");
                    send_signal(p.pid.unwrap_or_default(), libc::SIGKILL);
                }
                break;
            }
        }
    }
    // Give killed processes a moment to be reaped before their resources are removed.
    while let Ok(Some(exit)) =
        tokio::time::timeout(Duration::from_millis(500), exit_rx.recv()).await
    {
        if let Some(p) = exited(&mut procs, &exit) {
            p.pid = None;
        }
        if procs.iter().all(|p| p.pid.is_none()) {
            break;
        }
    }

    stop_metrics.store(true, Ordering::Relaxed);
    match tokio::task::spawn_blocking(move || receiver.join()).await? {
        Ok(Ok(())) => {}
        Ok(Err(e)) => tracing::warn!(error = %e, "metrics receiver failed"),
        Err(_) => tracing::warn!("metrics receiver panicked"),
    }
    while let Ok(record) = metrics_rx.try_recv() {
        metrics::ingest(&mut stats, &mut csv, &record)?;
    }
    csv.flush()?;
    if let Err(e) = plot::draw(
        &dir.curves_png(),
        &config.run.name,
        &stats,
        config.run.total_env_steps,
    ) {
        tracing::warn!(error = %e, "curves.png not drawn");
    }
    progress.finish(&stats);
    let removed = scope.remove_resources()?;
    tracing::info!(removed, "iceoryx2 resources of the run removed");
    let outcome = RunOutcome {
        run_dir: dir.root.clone(),
        env_steps: stats.env_steps(),
        updates: stats.updates,
        last_eval: stats.evals.last().map(|e| e.1),
        restarts: restart_log.len() as u32,
        wall_s: csv.run_seconds(),
        interrupted,
        restart_log,
        already_finished: false,
    };
    match failure {
        Some(f) => Err(anyhow::anyhow!(f)),
        None => {
            if !interrupted {
                let path = dir.finished_json();
                std::fs::write(&path, serde_json::to_vec_pretty(&outcome)?)
                    .map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", path.display()))?;
            }
            Ok(outcome)
        }
    }
}

fn spawn(
    p: &mut Proc,
    dir: &RunDir,
    exits: &mpsc::UnboundedSender<Exit>,
    evaluated_through: u64,
) -> anyhow::Result<()> {
    let stderr = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.stderr(&p.name))?;
    let bin = &p.path;
    let supervisor = std::process::id() as libc::pid_t;
    let mut command = tokio::process::Command::new(bin);
    // SAFETY: between fork and exec the closure makes only async-signal-safe calls (prctl,
    // signal, getppid, _exit) and touches no memory of the parent.
    unsafe {
        command.pre_exec(move || {
            // SIGTERM when the thread that forked us (the supervisor's only runtime thread)
            // dies, SIGKILL included: a clean stop, final checkpoint and all.
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // A supervisor that died before the line above leaves us re-parented already.
            if libc::getppid() != supervisor {
                libc::_exit(1);
            }
            // The terminal's hang-up reaches the whole group; the supervisor stops us in order.
            libc::signal(libc::SIGHUP, libc::SIG_IGN);
            Ok(())
        });
    }
    let mut child = command
        .arg("--config")
        .arg(dir.config())
        .arg("--run-id")
        .arg(&dir.id)
        .arg("--run-dir")
        .arg(&dir.root)
        .arg("--log")
        .arg(dir.log(&p.name))
        .args(
            p.role
                .extra_args(dir.resumed || p.generation > 0, evaluated_through),
        )
        // candle and OpenBLAS (cash-model's products) use this many threads; OpenBLAS also
        // starts no idle worker threads beyond it.
        .env("RAYON_NUM_THREADS", p.threads.to_string())
        .env("OPENBLAS_NUM_THREADS", p.threads.to_string())
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(stderr)
        .kill_on_drop(true)
        .spawn()
        .map_err(|e| anyhow::anyhow!("{}: cannot start: {e}", bin.display()))?;
    p.generation += 1;
    p.pid = child.id();
    tracing::info!(process = %p.name, pid = p.pid, generation = p.generation, "started");
    let (name, generation, exits) = (p.name.clone(), p.generation, exits.clone());
    tokio::spawn(async move {
        let (success, status) = match child.wait().await {
            Ok(s) => (s.success(), s.to_string()),
            Err(e) => (false, e.to_string()),
        };
        let _ = exits.send(Exit {
            name,
            generation,
            success,
            status,
        });
    });
    Ok(())
}

fn write_processes(dir: &RunDir, procs: &[Proc]) {
    let table: HashMap<&str, u32> = procs
        .iter()
        .filter_map(|p| Some((p.name.as_str(), p.pid?)))
        .collect();
    let tmp = dir.processes_json().with_extension("tmp");
    let written = serde_json::to_vec_pretty(&table)
        .map_err(std::io::Error::other)
        .and_then(|bytes| std::fs::write(&tmp, bytes))
        .and_then(|()| std::fs::rename(&tmp, dir.processes_json()));
    if let Err(e) = written {
        tracing::warn!(error = %e, "processes.json not written");
    }
}
