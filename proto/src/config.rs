//! The run configuration: one TOML file with every knob of a run, each a documented field.
//!
//! Unknown or ill-typed fields are rejected with the file, line and column of the offending text;
//! values out of range are rejected by [`RunConfig::validate`] naming the field and its line.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::messages::MAX_ACTORS;

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{file}: cannot read run config: {source}")]
    Io {
        /// The config file.
        file: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The text is not valid TOML for a run config (syntax, unknown or ill-typed field).
    #[error("{file}:{line}:{column}: {message}")]
    Parse {
        /// The config file.
        file: String,
        /// 1-based line of the offending text.
        line: usize,
        /// 1-based column of the offending text.
        column: usize,
        /// What is wrong.
        message: String,
    },
    /// A field holds a value outside its range.
    #[error("{file}:{line}: `{field}` {message}")]
    Invalid {
        /// The config file.
        file: String,
        /// 1-based line of the field (0 when the field is not written in the file).
        line: usize,
        /// Dotted path of the field.
        field: String,
        /// What is wrong.
        message: String,
    },
}

mod cash;
mod link;
mod loop_sac;
mod planner;
mod preset;
mod sac;
mod tdmpc;
pub use cash::{CashConfig, FollowOnline, OnlineActs, Selection};
pub use link::{HostRole, LinkConfig, LINKABLE};
pub use loop_sac::LoopConfig;
pub use planner::PlannerConfig;
pub use preset::Preset;
pub use sac::{SacConfig, SacCritic};
pub use tdmpc::{BehaviourOn, TdmpcConfig, TdmpcCritic, TdmpcFormulation};

/// `Ok` if `ok`, else the `(field, message)` that validation reports.
fn check(ok: bool, field: &str, message: &str) -> Result<(), (String, String)> {
    if ok {
        Ok(())
    } else {
        Err((field.to_owned(), message.to_owned()))
    }
}

/// A whole run: which environment, how many actors, which algorithm with which settings.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Run-wide settings.
    pub run: RunSection,
    /// The environment every actor simulates.
    pub env: EnvSection,
    /// Rollout actors.
    pub actor: ActorConfig,
    /// The learner process.
    pub learner: LearnerConfig,
    /// Soft Actor-Critic hyperparameters (learner algorithm `sac`).
    pub sac: SacConfig,
    /// TD-MPC's world model and training (learner algorithm `tdmpc`).
    pub tdmpc: TdmpcConfig,
    /// LOOP's dynamics ensemble and ARC planner (learner algorithm `loop`; SAC's part is
    /// `[sac]`).
    #[serde(rename = "loop")]
    pub loop_sac: LoopConfig,
    /// The planner service (served from the TD-MPC issue on; not started yet).
    pub planner: PlannerConfig,
    /// The policy cache service.
    pub cache: CacheConfig,
    /// CASH's control loop (actor mode `cash`).
    pub cash: CashConfig,
    /// The process supervisor.
    pub supervisor: SupervisorConfig,
    /// This host's part in a run across machines (none: the whole run here).
    pub link: LinkConfig,
}

/// Run-wide settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSection {
    /// Name of the run; the run id is `<name>-<timestamp>` unless given on the command line.
    pub name: String,
    /// Master seed: actor i seeds its environments and exploration from `seed + 1000·i`,
    /// the learner its networks and sampling from `seed`.
    pub seed: u64,
    /// Env steps of all actors together after which the run ends (seed phase included).
    pub total_env_steps: u64,
    /// Directory under which run directories are created.
    pub runs_dir: PathBuf,
}

impl Default for RunSection {
    fn default() -> Self {
        Self {
            name: "run".into(),
            seed: 1,
            total_env_steps: 20_000,
            runs_dir: "runs".into(),
        }
    }
}

/// Environments the sim crate provides.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum EnvId {
    /// Gymnasium's Pendulum-v1 (pure Rust, Gymnasium's dynamics).
    #[serde(rename = "pendulum-v1")]
    PendulumV1,
    /// Gymnasium's Walker2d-v5 (MuJoCo 3.17, bit-identical to Gymnasium).
    #[serde(rename = "walker2d-v5")]
    Walker2dV5,
    /// Gymnasium's Humanoid-v5, the 3D biped (MuJoCo 3.17, bit-identical to Gymnasium).
    #[serde(rename = "humanoid-v5")]
    HumanoidV5,
    /// dm_control's walker, stand task (reward for an upright torso above 1.2 m).
    #[serde(rename = "dmc-walker-stand")]
    DmcWalkerStand,
    /// dm_control's walker, walk task (standing while moving forward at 1 m/s or more).
    #[serde(rename = "dmc-walker-walk")]
    DmcWalkerWalk,
    /// dm_control's walker, run task (standing while moving forward at 8 m/s or more).
    #[serde(rename = "dmc-walker-run")]
    DmcWalkerRun,
}

impl EnvId {
    /// Whether an episode can end before its time limit (Gymnasium's health rules: a fall).
    pub fn terminates(self) -> bool {
        matches!(self, EnvId::Walker2dV5 | EnvId::HumanoidV5)
    }

    /// Every environment, in the order the docs list them.
    pub const ALL: [EnvId; 6] = [
        EnvId::PendulumV1,
        EnvId::Walker2dV5,
        EnvId::HumanoidV5,
        EnvId::DmcWalkerStand,
        EnvId::DmcWalkerWalk,
        EnvId::DmcWalkerRun,
    ];

    /// The id as run configs write it.
    pub fn name(self) -> &'static str {
        match self {
            EnvId::PendulumV1 => "pendulum-v1",
            EnvId::Walker2dV5 => "walker2d-v5",
            EnvId::HumanoidV5 => "humanoid-v5",
            EnvId::DmcWalkerStand => "dmc-walker-stand",
            EnvId::DmcWalkerWalk => "dmc-walker-walk",
            EnvId::DmcWalkerRun => "dmc-walker-run",
        }
    }
}

impl std::str::FromStr for EnvId {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        EnvId::ALL
            .into_iter()
            .find(|id| id.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = EnvId::ALL.iter().map(|id| id.name()).collect();
                format!(
                    "unknown environment `{s}`; expected one of {}",
                    names.join(", ")
                )
            })
    }
}

/// The environment every actor simulates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvSection {
    /// Environment id: `"pendulum-v1"`, `"walker2d-v5"`, `"humanoid-v5"`, `"dmc-walker-stand"`,
    /// `"dmc-walker-walk"` or `"dmc-walker-run"`.
    pub id: EnvId,
    /// Each agent step repeats its action this many environment steps and sums their rewards
    /// (TD-MPC uses 2 on dm_control's walker: 500 agent steps per 1000-step episode). Every
    /// step count of the config and the metrics (`run.total_env_steps`, `actor.seed_steps`,
    /// `actor.eval_every`, `planner.schedule_steps`, the `env_steps` column) counts env steps,
    /// agent steps × `action_repeat`, as TD-MPC and TD-MPC2 report them.
    pub action_repeat: u32,
}

impl Default for EnvSection {
    fn default() -> Self {
        Self {
            id: EnvId::PendulumV1,
            action_repeat: 1,
        }
    }
}

/// Rollout actors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorConfig {
    /// Number of actor processes (1 to 32).
    pub count: usize,
    /// Environments each actor steps as one batch.
    pub envs: usize,
    /// Env steps of all actors together taken with uniformly random actions before the policy acts.
    pub seed_steps: u64,
    /// Transitions per published sample: batching is what makes the transport fast.
    pub publish_batch: usize,
    /// Actor 0 evaluates the deterministic policy every this many of its env steps (0: never).
    pub eval_every: u64,
    /// Episodes per evaluation.
    pub eval_episodes: usize,
    /// How the actor chooses actions after the seed phase: `"policy"` (the learner's policy
    /// network alone), `"planner"` (ask the planner process; learner algorithm `tdmpc`) or
    /// `"cash"` (CASH over the policy cache, settings in `[cash]`; `tdmpc` and `cache.serve`).
    pub mode: ActorMode,
}

/// How an actor acts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ActorMode {
    /// The published policy network (SAC's policy, or TD-MPC's π over the encoded state).
    #[serde(rename = "policy")]
    Policy,
    /// MPPI plans from the planner service (TD-MPC).
    #[serde(rename = "planner")]
    Planner,
    /// CASH: every m steps the cache chooses which policy acts, the online one or a cached one.
    #[serde(rename = "cash")]
    Cash,
}

impl RunConfig {
    /// Whether the run needs the planner process: an actor plans, or CASH's online policy acts
    /// through it.
    pub fn plans(&self) -> bool {
        match self.actor.mode {
            ActorMode::Planner => true,
            ActorMode::Cash => self.cash.online == OnlineActs::Planner,
            ActorMode::Policy => false,
        }
    }
}

impl ActorConfig {
    /// The most environments one plan request of an actor holds: its training batch, or its
    /// evaluation episodes, which are planned side by side. Both ends of `cash/plan` size their
    /// buffers by it.
    pub fn plan_request_envs(&self) -> usize {
        self.envs.max(self.eval_episodes)
    }
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            count: 1,
            envs: 1,
            seed_steps: 1000,
            publish_batch: 64,
            eval_every: 2000,
            eval_episodes: 5,
            mode: ActorMode::Policy,
        }
    }
}

/// Learning algorithms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Algorithm {
    /// Soft Actor-Critic (Haarnoja et al. 2018, automatic temperature).
    #[serde(rename = "sac")]
    Sac,
    /// TD-MPC's world model (Hansen et al. 2022/2024), settings in `[tdmpc]`.
    #[serde(rename = "tdmpc")]
    Tdmpc,
    /// LOOP (Sikchi et al. 2021): SAC plus a probabilistic dynamics ensemble that ARC plans
    /// with, settings in `[sac]` and `[loop]`.
    #[serde(rename = "loop")]
    Loop,
}

impl Algorithm {
    /// The name a config file gives it (`learner.algorithm`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Sac => "sac",
            Self::Tdmpc => "tdmpc",
            Self::Loop => "loop",
        }
    }

    /// What this algorithm's learner reports in a train record, in order: the names of
    /// metrics.csv's columns between `episode_length` and `updates_per_s` (at most
    /// [`crate::TRAIN_VALUES`]).
    pub fn train_columns(self) -> &'static [&'static str] {
        match self {
            // LOOP's learner is its SAC; the ensemble's fits are logged by the learner.
            Self::Sac | Self::Loop => &["q_loss", "policy_loss", "alpha", "entropy"],
            Self::Tdmpc => &[
                "value_loss",
                "policy_loss",
                "consistency_loss",
                "reward_loss",
                "termination_loss",
            ],
        }
    }
}

/// The learner process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// Which algorithm trains.
    pub algorithm: Algorithm,
    /// Transitions per gradient update.
    pub batch_size: usize,
    /// Gradient updates per transition after the seed phase (the update-to-data ratio; one
    /// transition is one agent step, `env.action_repeat` env steps, as TD-MPC counts it). The
    /// learner enforces it by granting actors an env-step budget with each parameter publication.
    pub updates_per_transition: f64,
    /// Transitions the replay keeps (oldest dropped first).
    pub replay_capacity: usize,
    /// Publish the policy parameters every this many updates.
    pub publish_every: u64,
    /// Write a checkpoint every this many updates (and on a clean stop).
    pub checkpoint_every: u64,
    /// Checkpoints kept on disk; older ones are deleted.
    pub keep_checkpoints: usize,
    /// Publish training statistics every this many updates.
    pub metrics_every: u64,
    /// Compute threads of the learner (one per core is the natural layout on small machines).
    pub threads: usize,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            algorithm: Algorithm::Sac,
            batch_size: 256,
            updates_per_transition: 1.0,
            replay_capacity: 1_000_000,
            publish_every: 50,
            checkpoint_every: 2000,
            keep_checkpoints: 3,
            metrics_every: 250,
            threads: 1,
        }
    }
}

/// Settings of the policy cache service (`cash-cache-server`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CacheConfig {
    /// Whether the supervisor starts the cache-server with the run.
    pub serve: bool,
    /// Directory of the policy store, relative to the run directory (or absolute, to share one
    /// store between runs).
    pub dir: PathBuf,
    /// Address of the HTTP JSON API (`host:port`; port 0 picks a free one, which the server
    /// logs).
    pub http_addr: String,
    /// Serve HTTP on an address that is not loopback (off: such an address is refused, since
    /// the API has no authentication).
    pub http_allow_remote: bool,
    /// Largest HTTP request body in bytes (larger ones are refused with 413).
    pub http_max_body: usize,
    /// Penalty of a pair tied in exactly one ranking (Kendall tau with ties).
    pub tie_penalty: f64,
    /// β ≥ 0: a TD-MPC policy ranks the candidates by its Q ensemble's mean less β times the
    /// members' standard deviation (0, default: the mean, the paper's Q). The members disagree at
    /// actions unlike their training data, where a learned Q tends to overvalue them; measured
    /// by `deploy/cash ranking --q-pessimism` (docs/cash-study.md, part 4).
    pub q_pessimism: f64,
    /// Most candidate actions a query may hold.
    pub max_candidates: usize,
}

impl Default for CacheConfig {
    fn default() -> Self {
        Self {
            serve: false,
            dir: "cache".into(),
            http_addr: "127.0.0.1:7878".into(),
            http_allow_remote: false,
            http_max_body: 1 << 20,
            tie_penalty: 0.5,
            q_pessimism: 0.0,
            max_candidates: 256,
        }
    }
}

/// The process supervisor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SupervisorConfig {
    /// Restarts of one process within `restart_window_s` after which the run is stopped as
    /// failed (Erlang/OTP's intensity and period, systemd's StartLimitBurst and interval).
    pub max_restarts: u32,
    /// The window over which `max_restarts` counts, in seconds: older restarts are forgotten,
    /// and so is the backoff they built up once a process has run this long without one.
    pub restart_window_s: u64,
    /// Wait before the first restart of a crashed process; doubled at each further restart
    /// within the window.
    pub restart_backoff_ms: u64,
    /// Upper bound of the restart wait.
    pub restart_backoff_max_ms: u64,
    /// Time a process is given to exit after SIGTERM before it is killed.
    pub stop_timeout_ms: u64,
    /// Seconds between redraws of curves.png.
    pub plot_every_s: u64,
    /// Write every metrics.csv row as TensorBoard scalars too, into `runs/<id>/tb/` (a new
    /// event file each time the run is started or resumed; `tensorboard --logdir runs`).
    pub tensorboard: bool,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        Self {
            max_restarts: 5,
            restart_window_s: 600,
            restart_backoff_ms: 250,
            restart_backoff_max_ms: 8000,
            stop_timeout_ms: 10_000,
            plot_every_s: 10,
            tensorboard: true,
        }
    }
}

impl RunConfig {
    /// Reads, parses and validates a run config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            file: file.clone(),
            source,
        })?;
        Self::parse(&text, &file)
    }

    /// Parses and validates config text; `file` names its origin in errors.
    pub fn parse(text: &str, file: &str) -> Result<Self, ConfigError> {
        // A section's `preset` decides the defaults of the rest of it, so the presets are read
        // first (text that does not parse fails below, with its position).
        let presets = preset::Presets::of(text);
        let parsed = preset::with_defaults(presets, || toml::from_str::<Self>(text));
        let mut config: Self = parsed.map_err(|e| {
            let offset = e.span().map_or(0, |s| s.start);
            let (line, column) = line_column(text, offset);
            // toml names an unknown field but not an ill-typed one: quote the offending line.
            let quoted = text
                .lines()
                .nth(line - 1)
                .map(str::trim)
                .unwrap_or_default();
            ConfigError::Parse {
                file: file.to_owned(),
                line,
                column,
                message: format!("{} (in `{quoted}`)", e.message().trim()),
            }
        })?;
        // TD-MPC's episodic mode follows the task unless the file says otherwise.
        config.tdmpc.episodic = Some(config.tdmpc.episodic.unwrap_or(config.env.id.terminates()));
        config
            .validate()
            .map_err(|(field, message)| ConfigError::Invalid {
                file: file.to_owned(),
                line: line_of_field(text, &field),
                field,
                message,
            })?;
        // Checked equal to tdmpc.horizon: one value, kept in one place.
        config.planner.legacy_horizon = None;
        Ok(config)
    }

    /// The config as TOML (the resolved config a run directory keeps).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a run config always serialises")
    }

    /// The first field, in dotted form, whose value differs between `self` and `other`, with
    /// both values; `[supervisor]` is left out (how processes are kept, not the experiment).
    pub fn first_difference(&self, other: &RunConfig) -> Option<(String, String, String)> {
        fn walk(path: &str, a: &toml::Value, b: &toml::Value) -> Option<(String, String, String)> {
            match (a, b) {
                (toml::Value::Table(x), toml::Value::Table(y)) => {
                    let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
                    keys.sort();
                    keys.dedup();
                    keys.into_iter().find_map(|k| {
                        let field = if path.is_empty() {
                            k.clone()
                        } else {
                            format!("{path}.{k}")
                        };
                        match (x.get(k), y.get(k)) {
                            (Some(a), Some(b)) => walk(&field, a, b),
                            (a, b) => Some((field, shown(a), shown(b))),
                        }
                    })
                }
                _ if a == b => None,
                _ => Some((path.to_owned(), a.to_string(), b.to_string())),
            }
        }
        fn shown(v: Option<&toml::Value>) -> String {
            v.map_or_else(|| "(absent)".to_owned(), ToString::to_string)
        }
        let table = |c: &RunConfig| {
            let mut v = toml::Value::try_from(c).expect("a run config always serialises");
            if let toml::Value::Table(t) = &mut v {
                t.remove("supervisor");
            }
            v
        };
        walk("", &table(self), &table(other))
    }

    /// Checks every value's range; the error names the dotted field and what is wrong.
    pub fn validate(&self) -> Result<(), (String, String)> {
        check(!self.run.name.is_empty(), "run.name", "must not be empty")?;
        check(
            self.run.total_env_steps > 0,
            "run.total_env_steps",
            "must be ≥ 1",
        )?;
        check(
            (1..=100).contains(&self.env.action_repeat),
            "env.action_repeat",
            "must be 1 to 100",
        )?;
        let a = &self.actor;
        check(
            (1..=MAX_ACTORS).contains(&a.count),
            "actor.count",
            "must be 1 to 32",
        )?;
        check(a.envs >= 1, "actor.envs", "must be ≥ 1")?;
        check(a.publish_batch >= 1, "actor.publish_batch", "must be ≥ 1")?;
        check(
            (1..=crate::messages::MAX_PLAN_ENVS).contains(&a.eval_episodes),
            "actor.eval_episodes",
            "must be 1 to 32 (the episodes run side by side, one plan request per step)",
        )?;
        check(
            a.mode != ActorMode::Planner || self.learner.algorithm != Algorithm::Sac,
            "actor.mode",
            "\"planner\" needs learner.algorithm = \"tdmpc\" (MPPI) or \"loop\" (ARC)",
        )?;
        check(
            a.mode != ActorMode::Cash || self.learner.algorithm == Algorithm::Tdmpc,
            "actor.mode",
            "\"cash\" needs learner.algorithm = \"tdmpc\"",
        )?;
        check(
            a.mode != ActorMode::Cash || self.cache.serve,
            "actor.mode",
            "\"cash\" needs cache.serve = true (the cache-server ranks the policies)",
        )?;
        check(
            self.tdmpc.behaviour_on != BehaviourOn::Cached || a.mode == ActorMode::Cash,
            "tdmpc.behaviour_on",
            "\"cached\" imitates the actions of cached policies, which act only in \
             actor.mode = \"cash\"",
        )?;
        check(
            a.mode == ActorMode::Policy || a.envs <= crate::messages::MAX_PLAN_ENVS,
            "actor.envs",
            "must be at most 32 in planner and cash modes (one plan request per actor batch)",
        )?;
        let l = &self.learner;
        check(l.batch_size >= 1, "learner.batch_size", "must be ≥ 1")?;
        check(
            l.updates_per_transition.is_finite() && l.updates_per_transition > 0.0,
            "learner.updates_per_transition",
            "must be a positive number",
        )?;
        check(
            l.replay_capacity >= l.batch_size,
            "learner.replay_capacity",
            "must be ≥ learner.batch_size",
        )?;
        check(l.publish_every >= 1, "learner.publish_every", "must be ≥ 1")?;
        check(
            l.checkpoint_every >= 1,
            "learner.checkpoint_every",
            "must be ≥ 1",
        )?;
        check(
            l.keep_checkpoints >= 1,
            "learner.keep_checkpoints",
            "must be ≥ 1",
        )?;
        check(l.metrics_every >= 1, "learner.metrics_every", "must be ≥ 1")?;
        check(
            (1..=256).contains(&l.threads),
            "learner.threads",
            "must be 1 to 256",
        )?;
        self.sac.validate()?;
        self.tdmpc.validate()?;
        self.loop_sac.validate()?;
        self.planner.validate(self.tdmpc.horizon)?;
        let c = &self.cache;
        check(
            (0.0..=1.0).contains(&c.tie_penalty),
            "cache.tie_penalty",
            "must lie in [0, 1]",
        )?;
        check(
            c.q_pessimism.is_finite() && (0.0..=100.0).contains(&c.q_pessimism),
            "cache.q_pessimism",
            "must be a number from 0 to 100",
        )?;
        check(
            !c.serve || self.learner.algorithm == Algorithm::Tdmpc,
            "cache.serve",
            "needs learner.algorithm = \"tdmpc\" (the cache ranks policies by their Q, which \
             SAC does not publish)",
        )?;
        check(
            (2..=4096).contains(&c.max_candidates),
            "cache.max_candidates",
            "must be 2 to 4096",
        )?;
        check(
            (1024..=1 << 30).contains(&c.http_max_body),
            "cache.http_max_body",
            "must be 1 KiB to 1 GiB",
        )?;
        let addr = c.http_addr.parse::<std::net::SocketAddr>();
        check(
            addr.is_ok(),
            "cache.http_addr",
            "must be an address host:port, e.g. 127.0.0.1:7878",
        )?;
        check(
            c.http_allow_remote || addr.is_ok_and(|a| a.ip().is_loopback()),
            "cache.http_addr",
            "is not a loopback address; set cache.http_allow_remote = true to serve beyond this machine",
        )?;
        self.cash.validate(c.max_candidates)?;
        self.link.validate(self.actor.count)?;
        let v = &self.supervisor;
        check(
            v.restart_window_s >= 1,
            "supervisor.restart_window_s",
            "must be at least 1",
        )?;
        check(
            v.restart_backoff_ms <= v.restart_backoff_max_ms,
            "supervisor.restart_backoff_ms",
            "must be ≤ supervisor.restart_backoff_max_ms",
        )?;
        check(
            v.plot_every_s >= 1,
            "supervisor.plot_every_s",
            "must be ≥ 1",
        )?;
        Ok(())
    }
}

/// 1-based line and column of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}

/// 1-based line where `section.key` is written, or 0 when it is not in the text.
fn line_of_field(text: &str, field: &str) -> usize {
    let Some((section, key)) = field.rsplit_once('.') else {
        return 0;
    };
    let mut current = String::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if let Some(header) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            current = header.trim().to_owned();
        } else if current == section {
            if let Some((k, _)) = line.split_once('=') {
                if k.trim() == key {
                    return i + 1;
                }
            }
        }
    }
    0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip() {
        let mut config = RunConfig::default();
        // What parsing resolves from the task.
        config.tdmpc.episodic = Some(config.env.id.terminates());
        config.validate().unwrap();
        let again = RunConfig::parse(&config.to_toml(), "resolved.toml").unwrap();
        assert_eq!(config, again);
    }

    #[test]
    fn tdmpc_is_episodic_by_default_exactly_where_episodes_end_at_a_fall() {
        let episodic = |text: &str| RunConfig::parse(text, "t.toml").unwrap().tdmpc.episodic;
        assert_eq!(episodic("[env]\nid = \"walker2d-v5\"\n"), Some(true));
        assert_eq!(episodic("[env]\nid = \"humanoid-v5\"\n"), Some(true));
        assert_eq!(episodic("[env]\nid = \"dmc-walker-walk\"\n"), Some(false));
        assert_eq!(episodic("[env]\nid = \"pendulum-v1\"\n"), Some(false));
        let off = "[env]\nid = \"walker2d-v5\"\n[tdmpc]\nepisodic = false\n";
        assert_eq!(episodic(off), Some(false), "the file decides when it says");
    }

    #[test]
    fn the_first_difference_is_named_by_its_dotted_field() {
        let a = RunConfig::default();
        let mut b = a.clone();
        assert_eq!(a.first_difference(&b), None);
        b.supervisor.max_restarts += 1;
        assert_eq!(
            a.first_difference(&b),
            None,
            "[supervisor] is not the experiment"
        );
        b.learner.batch_size = 7;
        b.sac.gamma = 0.5;
        let (field, ours, theirs) = a.first_difference(&b).unwrap();
        assert_eq!(field, "learner.batch_size");
        assert_eq!(
            (ours, theirs),
            (a.learner.batch_size.to_string(), "7".to_owned())
        );
    }

    #[test]
    fn crossq_fields_are_checked_by_name() {
        let ok = "[sac]\ncritic = \"batch_renorm\"\ncritic_hidden = [64]\npolicy_delay = 3\n";
        let config = RunConfig::parse(ok, "ok.toml").unwrap();
        assert_eq!(
            (config.sac.critic, config.sac.critic_widths()),
            (SacCritic::BatchRenorm, &[64][..])
        );
        for (text, want) in [
            (
                "[sac]\npolicy_delay = 0\n",
                "bad.toml:2: `sac.policy_delay`",
            ),
            ("[sac]\nadam_beta1 = 1.0\n", "bad.toml:2: `sac.adam_beta1`"),
            (
                "[sac]\ncritic_hidden = []\n",
                "bad.toml:2: `sac.critic_hidden`",
            ),
            (
                "[sac]\nrenorm_momentum = 0.0\n",
                "bad.toml:2: `sac.renorm_momentum`",
            ),
            ("[sac]\ncritic = \"layer_norm\"\n", "bad.toml:2:"),
        ] {
            let err = RunConfig::parse(text, "bad.toml").unwrap_err().to_string();
            assert!(err.starts_with(want), "{text}: {err}");
        }
    }

    #[test]
    fn unknown_field_is_rejected_with_file_and_line() {
        let text = "[run]\nname = \"x\"\n\n[learner]\nbatch_sise = 3\n";
        let err = RunConfig::parse(text, "bad.toml").unwrap_err().to_string();
        assert!(err.starts_with("bad.toml:5:"), "{err}");
        assert!(err.contains("batch_sise"), "{err}");
    }

    #[test]
    fn ill_typed_field_is_rejected_with_file_and_line() {
        let text = "[learner]\nbatch_size = \"many\"\n";
        let err = RunConfig::parse(text, "bad.toml").unwrap_err().to_string();
        assert!(err.starts_with("bad.toml:2:"), "{err}");
        assert!(err.contains("batch_size"), "{err}");
        let text = "[env]\nid = \"cartpole\"\n";
        let err = RunConfig::parse(text, "bad.toml").unwrap_err().to_string();
        assert!(err.contains("pendulum-v1"), "lists the known ids: {err}");
    }

    #[test]
    fn out_of_range_value_is_rejected_naming_field_and_line() {
        let text = "[run]\nname = \"x\"\n[sac]\nhidden = [64]\ngamma = 1.5\n";
        let err = RunConfig::parse(text, "bad.toml").unwrap_err().to_string();
        assert_eq!(err, "bad.toml:5: `sac.gamma` must lie in (0, 1)");
        let text = "[actor]\ncount = 0\n";
        let err = RunConfig::parse(text, "bad.toml").unwrap_err().to_string();
        assert!(err.contains("actor.count"), "{err}");
        for td_steps in [0, 17] {
            let text =
                format!("[learner]\nalgorithm = \"tdmpc\"\n[tdmpc]\ntd_steps = {td_steps}\n");
            let err = RunConfig::parse(&text, "bad.toml").unwrap_err().to_string();
            assert!(
                err.starts_with("bad.toml:4: `tdmpc.td_steps` must be"),
                "{err}"
            );
        }
        let text = "[learner]\nalgorithm = \"tdmpc\"\n[tdmpc]\ncritic = \"batch_renorm\"\n\
                    encoded_coef = 1.0\n";
        let err = RunConfig::parse(text, "bad.toml").unwrap_err().to_string();
        assert!(err.contains("`tdmpc.encoded_coef` must be 0"), "{err}");
        let text = "[learner]\nalgorithm = \"tdmpc\"\n[tdmpc]\nhorizon = 3\ncritic_steps = 4\n";
        let err = RunConfig::parse(text, "bad.toml").unwrap_err().to_string();
        assert!(
            err.contains("`tdmpc.critic_steps` must be at most"),
            "{err}"
        );
        let text = "[learner]\nalgorithm = \"tdmpc\"\n[tdmpc]\ncritic = \"renorm\"\n";
        let err = RunConfig::parse(text, "bad.toml").unwrap_err().to_string();
        assert!(err.contains("critic"), "{err}");
    }

    #[test]
    fn the_cache_serves_loopback_only_unless_told_and_only_tdmpc() {
        let err = |text: &str| RunConfig::parse(text, "c.toml").unwrap_err().to_string();
        let e = err("[cache]\nhttp_addr = \"0.0.0.0:7878\"\n");
        assert!(
            e.contains("cache.http_addr") && e.contains("http_allow_remote"),
            "{e}"
        );
        let open = "[cache]\nhttp_addr = \"0.0.0.0:7878\"\nhttp_allow_remote = true\n";
        assert!(RunConfig::parse(open, "c.toml").is_ok());
        let e = err("[cache]\nhttp_addr = \"localhost\"\n");
        assert!(e.contains("must be an address host:port"), "{e}");
        let e = err("[cache]\nserve = true\n");
        assert!(e.contains("cache.serve") && e.contains("tdmpc"), "{e}");
        let tdmpc = "[learner]\nalgorithm = \"tdmpc\"\n[cache]\nserve = true\n";
        assert!(RunConfig::parse(tdmpc, "c.toml").is_ok());
        assert!(err("[cache]\nmax_candidates = 1\n").contains("cache.max_candidates"));
        for beta in ["-1.0", "nan", "1e3"] {
            let e = err(&format!("[cache]\nq_pessimism = {beta}\n"));
            assert!(e.contains("cache.q_pessimism"), "{beta}: {e}");
        }
        assert!(RunConfig::parse("[cache]\nq_pessimism = 1.5\n", "c.toml").is_ok());
    }

    #[test]
    fn cash_mode_needs_the_cache_and_sane_horizons() {
        let err = |text: &str| RunConfig::parse(text, "c.toml").unwrap_err().to_string();
        let base = "[learner]\nalgorithm = \"tdmpc\"\n[actor]\nmode = \"cash\"\n";
        let e = err(base);
        assert!(e.contains("actor.mode") && e.contains("cache.serve"), "{e}");
        let e = err("[learner]\nalgorithm = \"tdmpc\"\n[tdmpc]\nbehaviour_on = \"cached\"\n");
        assert!(
            e.contains("tdmpc.behaviour_on") && e.contains("cash"),
            "{e}"
        );
        let serving = format!("{base}[cache]\nserve = true\nmax_candidates = 16\n");
        let config = RunConfig::parse(&serving, "c.toml").unwrap();
        assert!(
            config.plans(),
            "the online policy acts through the planner by default"
        );
        let policy = format!("{serving}[cash]\nonline = \"policy\"\n");
        assert!(!RunConfig::parse(&policy, "c.toml").unwrap().plans());
        let e = err(&format!("{serving}[cash]\ncandidates = 17\n"));
        assert!(e.contains("cash.candidates") && e.contains("16"), "{e}");
        let e = err(&format!("{serving}[cash]\nrollout_steps = 300\n"));
        assert!(e.contains("cash.rollout_max"), "{e}");
        let e = err(&format!("{serving}[cash]\nsample_std = -1.0\n"));
        assert!(
            e.starts_with("c.toml:9:") && e.contains("cash.sample_std"),
            "{e}"
        );
        let e = err(&format!("{serving}[cash]\nselection = \"return\"\n"));
        assert!(
            e.contains("cash.trust_steps") && e.contains("return"),
            "{e}"
        );
        let e = err(&format!("{serving}[cash]\nselection = \"best\"\n"));
        assert!(e.contains("selection") && e.contains("kendall"), "{e}");
        let following = format!("{serving}[cash]\nselection = \"return\"\ntrust_steps = 10\n");
        let config = RunConfig::parse(&following, "c.toml").unwrap();
        assert_eq!(config.cash.selection, Selection::Return);
        assert_eq!(config.cash.follow_online, FollowOnline::Prior);
        let planned = format!("{following}follow_online = \"planner\"\n");
        let config = RunConfig::parse(&planned, "c.toml").unwrap();
        assert_eq!(config.cash.follow_online, FollowOnline::Planner);
        // Following the planner needs the return rule and the planner process.
        for (rule, names) in [
            ("selection = \"kendall\"", "return"),
            ("selection = \"return\"\nonline = \"policy\"", "cash.online"),
        ] {
            let text =
                format!("{serving}[cash]\ntrust_steps = 10\n{rule}\nfollow_online = \"planner\"\n");
            let e = err(&text);
            assert!(e.contains("cash.follow_online") && e.contains(names), "{e}");
        }
    }

    #[test]
    fn planner_schedules_follow_tdmpc_and_default_to_fixed() {
        let fixed = PlannerConfig::default();
        assert_eq!(fixed.scheduled(3, 0), (3, 0.05));
        assert_eq!(fixed.scheduled(3, 1_000_000), (3, 0.05));
        let tdmpc = PlannerConfig {
            schedule_steps: 25_000,
            ..PlannerConfig::default()
        };
        assert_eq!(tdmpc.scheduled(5, 0), (1, 0.5));
        let (h, std) = tdmpc.scheduled(5, 12_500);
        assert_eq!(h, 3);
        assert!((std - 0.275).abs() < 1e-12);
        assert_eq!(tdmpc.scheduled(5, 24_999).0, 4);
        assert_eq!(tdmpc.scheduled(5, 25_000), (5, 0.05));
        assert_eq!(tdmpc.scheduled(5, 90_000), (5, 0.05));
        let text = "[tdmpc]\nhorizon = 3\n[planner]\nhorizon_start = 4\n";
        let err = RunConfig::parse(text, "bad.toml").unwrap_err().to_string();
        assert!(err.contains("planner.horizon_start"), "{err}");
    }

    #[test]
    fn the_planner_plans_over_the_models_horizon_and_old_configs_still_load() {
        let text = "[tdmpc]\nhorizon = 5\n";
        let config = RunConfig::parse(text, "c.toml").unwrap();
        assert!(!config.to_toml().contains("[planner]\nhorizon"));
        // A resolved config from before: planner.horizon, equal to the model's, is read and
        // dropped; a different one is refused by name.
        let old = format!("{text}[planner]\nhorizon = 5\n");
        let loaded = RunConfig::parse(&old, "c.toml").unwrap();
        assert_eq!(loaded, config);
        assert_eq!(config.first_difference(&loaded), None);
        let e = RunConfig::parse(&format!("{text}[planner]\nhorizon = 4\n"), "c.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("c.toml:4:")
                && e.contains("planner.horizon")
                && e.contains("tdmpc.horizon"),
            "{e}"
        );
    }

    #[test]
    fn the_loop_preset_fills_its_section_and_loop_plans_through_arc() {
        let text = "[learner]\nalgorithm = \"loop\"\n[actor]\nmode = \"planner\"\n\
                    [loop]\npreset = \"paper\"\nparticles = 2\n";
        let config = RunConfig::parse(text, "c.toml").unwrap();
        assert_eq!(
            config.loop_sac,
            LoopConfig {
                particles: 2,
                ..LoopConfig::paper()
            }
        );
        // Each section reads its own preset (episodic mode resolved from the task).
        assert_eq!(
            config.tdmpc,
            TdmpcConfig {
                episodic: Some(false),
                ..TdmpcConfig::cpu()
            }
        );
        assert_eq!(RunConfig::default().loop_sac, LoopConfig::cpu());
        let bad = "[loop]\nelites = 9\n";
        let e = RunConfig::parse(bad, "c.toml").unwrap_err().to_string();
        assert!(
            e.contains("loop.elites") && e.contains("ensemble_size"),
            "{e}"
        );
        let sac = "[learner]\nalgorithm = \"sac\"\n[actor]\nmode = \"planner\"\n";
        let e = RunConfig::parse(sac, "c.toml").unwrap_err().to_string();
        assert!(e.contains("actor.mode") && e.contains("loop"), "{e}");
        let cash = "[learner]\nalgorithm = \"loop\"\n[actor]\nmode = \"cash\"\n";
        let e = RunConfig::parse(cash, "c.toml").unwrap_err().to_string();
        assert!(e.contains("actor.mode") && e.contains("tdmpc"), "{e}");
    }

    #[test]
    fn the_tdmpc_preset_fills_the_fields_not_written() {
        let text = "[tdmpc]\npreset = \"paper\"\nmlp_dim = 384\n";
        let config = RunConfig::parse(text, "paper.toml").unwrap();
        assert_eq!(
            config.tdmpc,
            TdmpcConfig {
                mlp_dim: 384,
                episodic: Some(false),
                ..TdmpcConfig::paper()
            }
        );
        assert_eq!(
            RunConfig::parse("", "empty.toml").unwrap().tdmpc,
            TdmpcConfig {
                episodic: Some(false),
                ..TdmpcConfig::cpu()
            }
        );
        // The resolved config reads back to the same values.
        let again = RunConfig::parse(&config.to_toml(), "resolved.toml").unwrap();
        assert_eq!(again, config);
        let err = RunConfig::parse("[tdmpc]\npreset = \"gpu\"\n", "bad.toml")
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("bad.toml:2:") && err.contains("cpu"),
            "{err}"
        );
    }
}
