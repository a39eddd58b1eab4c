//! The learner: drains the actors' transitions into a replay, trains SAC or TD-MPC, broadcasts
//! the policy (SAC) or world model (TD-MPC) parameters every `learner.publish_every` updates, and
//! checkpoints so that a restarted learner resumes where the last checkpoint left it, with the
//! replay rebuilt from its write-ahead log (`replay_log`): the same transitions in the same order.
//!
//! It also enforces the update-to-data ratio: each publication grants the actors an env-step
//! budget, and the learner never sleeps without having granted every step it can train on.

mod algorithm;
mod intake;
pub mod loop_sac;
mod pace;
pub mod replay;
pub mod replay_log;
pub mod sac;
pub mod sequences;
pub mod tdmpc;
pub mod terminations;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use cash_model::checkpoint;
use cash_proto::process::{write_atomically, ProcessArgs, LEARNING_FINISHED};
use cash_proto::services::{self, Ipc, MetricsOut, ParamsOut, Sizing, TransitionsIn};
use cash_proto::{
    check_finite, MetricKind, MetricsSample, ParamsHeader, RunConfig, RunScope, TransitionLayout,
    LAYOUT_VERSION, TRAIN_VALUES,
};
use iceoryx2::prelude::*;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use algorithm::Algorithm;
use intake::{StreamPosition, Verdict};
use pace::Pace;
use replay_log::{LogPosition, ReplayLog, SampleHead};
use sequences::Step;

/// File stem of the learner's checkpoints in `<run>/checkpoints/`.
pub const CHECKPOINT_STEM: &str = "learner";
/// Directory of the replay log in the run directory.
pub const REPLAY_DIR: &str = "replay";
/// Longest sleep waiting for transitions before the learner checks for termination again.
const IDLE_WAIT: Duration = Duration::from_millis(500);
/// An idle learner republishes its parameters this often (see the idle branch of `run`).
const REPUBLISH_IDLE: Duration = Duration::from_secs(1);
/// An actor heard from within this time counts as active: the budget that the actors have not
/// used yet is split among the active ones. Actors waiting for budget report every 0.5 s, so
/// only an actor that has finished, died or not yet started (an actors host joining later)
/// falls out.
const ACTIVE_WINDOW: Duration = Duration::from_secs(3);

/// Counters a checkpoint keeps beside the tensors.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Gradient updates made.
    pub updates: u64,
    /// Env steps received from each actor.
    pub actor_env_steps: Vec<u64>,
    /// Parameter publications made.
    pub publications: u64,
    /// Step counts of the optimisers (SAC: policy, Q, temperature; TD-MPC: encoder, model,
    /// policy; LOOP: SAC's three, then the ensemble's).
    pub optimizer_steps: Vec<u64>,
    /// Hash of the published parameter layout.
    pub layout_hash: u64,
    /// Where the replay log stood (durably) when the checkpoint was written.
    #[serde(default)]
    pub replay_log: LogPosition,
    /// LOOP: transitions stored since the ensemble was last retrained (0 for the others).
    #[serde(default)]
    pub retrain_clock: u64,
}

/// What the learner did, returned when it stops.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LearnerSummary {
    /// Updates made (resumed ones included).
    pub updates: u64,
    /// Env steps received from all actors.
    pub env_steps: u64,
    /// Transitions refused (non-finite values) and samples refused (mismatched header).
    pub refused: u64,
    /// Transitions that never arrived: gaps in an actor's stream that no resend filled.
    pub lost: u64,
    /// Transitions taken twice: a restarted actor's sample that began before the learner's count
    /// of that actor.
    pub taken_twice: u64,
    /// Samples dropped because they had been taken already (an actor's resends).
    pub resends_dropped: u64,
    /// Transitions taken (restored from the replay log included) whose action a cached policy
    /// chose (actor mode `cash`).
    pub cached: u64,
    /// Transitions in the replay at the end.
    pub replay_len: usize,
    /// The checkpoint this learner resumed from, if any.
    pub resumed_from: Option<PathBuf>,
}

/// Entry point of the `cash-learner` binary.
pub fn run_process(args: &ProcessArgs) -> anyhow::Result<()> {
    let (config, scope) = args.load().map_err(anyhow::Error::msg)?;
    let summary = run(&config, &scope, &args.run_dir)?;
    tracing::info!(
        updates = summary.updates,
        env_steps = summary.env_steps,
        replay = summary.replay_len,
        refused = summary.refused,
        lost = summary.lost,
        taken_twice = summary.taken_twice,
        resends_dropped = summary.resends_dropped,
        cached = summary.cached,
        "learner finished"
    );
    Ok(())
}

/// Writes [`LEARNING_FINISHED`] into the run's directory: an actor that starts after this learner
/// has finished (a resumed run whose learning was already complete) would otherwise wait for a
/// publication that never comes.
fn record_learning_finished(run_dir: &Path, learner: &Learner) -> anyhow::Result<()> {
    let path = run_dir.join(LEARNING_FINISHED);
    let record = serde_json::json!({
        "env_steps": learner.received(),
        "updates": learner.counters.updates,
        "actor_env_steps": learner.counters.actor_env_steps,
    });
    write_atomically(&path, format!("{record}\n").as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))
}

struct Learner<'a> {
    config: &'a RunConfig,
    algorithm: Algorithm,
    layout: TransitionLayout,
    /// The environment's action bounds, for replay segments of the first format (actions in
    /// the bounds; the actors record [-1, 1] now).
    spec: cash_sim::EnvSpec,
    counters: Counters,
    pace: Pace,
    /// Since when each actor's stream has had a sample waiting past a gap (see `intake`).
    gap_since: Vec<Option<Instant>>,
    /// The replay's write-ahead log, open once the replay has been restored from it.
    log: Option<ReplayLog>,
    refused: u64,
    lost: u64,
    taken_twice: u64,
    resends_dropped: u64,
    /// Transitions taken whose action a cached policy chose.
    cached: u64,
    flat: Vec<f32>,
    /// Budget granted by the last publication.
    granted: u64,
    /// Env steps received as of the last publication (actors wait for it before exiting).
    confirmed: u64,
    last_publish: Instant,
    /// When each actor's last live sample (an empty one included) arrived.
    heard: Vec<Option<Instant>>,
}

/// The generator of update number `updates` of a run seeded `seed`: a pure function of the two,
/// so that a resumed learner draws exactly what an uninterrupted one would (StdRng's state
/// cannot be saved; seeding ChaCha anew costs well under a microsecond against a whole update).
fn update_rng(seed: u64, updates: u64) -> StdRng {
    // SplitMix64's finaliser, so that neighbouring update counts give unrelated seeds.
    let mut z = seed ^ updates.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    StdRng::seed_from_u64(z ^ (z >> 31))
}

/// Runs the learner of a run until SIGTERM/SIGINT, keeping checkpoints in
/// `<run_dir>/checkpoints` and the replay log in `<run_dir>/replay`.
pub fn run(config: &RunConfig, scope: &RunScope, run_dir: &Path) -> anyhow::Result<LearnerSummary> {
    let checkpoint_dir = &run_dir.join("checkpoints");
    std::fs::create_dir_all(checkpoint_dir).map_err(|e| {
        anyhow::anyhow!(
            "{}: cannot create checkpoint directory: {e}",
            checkpoint_dir.display()
        )
    })?;
    let mut learner = Learner::new(config)?;
    let resumed_from = learner.resume(checkpoint_dir)?;
    learner.restore_replay(&run_dir.join(REPLAY_DIR))?;

    let node = services::node(scope, "learner")?;
    let sizing = Sizing {
        actors: config.actor.count,
    };
    let transitions = TransitionsIn::open(&node, sizing, learner.layout)?;
    let params = ParamsOut::open(&node, sizing, learner.algorithm.layout().len())?;
    let metrics = MetricsOut::open(&node, sizing)?;
    let waitset = WaitSetBuilder::new()
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("creating the learner's wait set: {e:?}"))?;
    let _guard = waitset
        .attach_notification(transitions.ready.port())
        .map_err(|e| anyhow::anyhow!("attaching the transitions listener: {e:?}"))?;

    learner.publish(&params)?;
    let mut window = Window::new(learner.counters.updates);
    loop {
        if services::stop_requested() {
            tracing::info!("termination requested");
            break;
        }
        let (mut refused_samples, mut failure) = (0, None);
        transitions.drain(
            |header, records| {
                let head = SampleHead {
                    actor: header.actor,
                    skipped: header.skipped,
                    actor_env_steps: header.actor_env_steps,
                };
                if failure.is_none() {
                    failure = learner.accept(head, records, Some(Instant::now())).err();
                }
            },
            |e| {
                refused_samples += 1;
                tracing::error!(error = %e, "transitions sample refused");
            },
        )?;
        learner.refused += refused_samples;
        if let Some(e) = failure {
            // Not taken, so not confirmed: the actors resend it to the next learner.
            return Err(e.context("taking a transitions sample"));
        }
        tracing::debug!(
            received = learner.received(),
            replay = learner.algorithm.replay_len(),
            updates = learner.counters.updates,
            granted = learner.granted,
            "loop"
        );
        let stats = if learner.can_train() {
            let mut rng = update_rng(config.run.seed, learner.counters.updates);
            learner
                .algorithm
                .update(config.learner.batch_size, &mut rng)?
        } else {
            None
        };
        if let Some(stats) = stats {
            learner.counters.updates += 1;
            window.add(stats);
            let updates = learner.counters.updates;
            if updates.is_multiple_of(config.learner.publish_every) {
                learner.publish(&params)?;
            }
            if updates.is_multiple_of(config.learner.metrics_every) {
                metrics.send(window.report(&learner));
            }
            if updates.is_multiple_of(config.learner.checkpoint_every) {
                learner.checkpoint(checkpoint_dir)?;
            }
        } else if learner.received() >= config.run.total_env_steps {
            // Every env step of the run taken and every update it is due made: the run's
            // learning is over. The last publication confirms the actors' final samples.
            learner.publish(&params)?;
            tracing::info!("all env steps taken and their updates made");
            record_learning_finished(run_dir, &learner)?;
            break;
        } else {
            // Republish when idle for a while too: a reader whose connection to this publisher
            // was not yet established (a learner restarted while actors waited) gets the
            // parameters, and its budget, through the next send.
            if learner.budget() > learner.granted
                || learner.received() > learner.confirmed
                || learner.last_publish.elapsed() >= REPUBLISH_IDLE
            {
                learner.publish(&params)?;
            }
            params.welcome_new_readers();
            if !services::sleep_until_woken(&waitset, IDLE_WAIT)? {
                break;
            }
            transitions.ready.clear();
        }
    }
    learner.checkpoint(checkpoint_dir)?;
    // The exact counts at the end, for the supervisor's last line.
    metrics.send(window.report(&learner));
    Ok(LearnerSummary {
        updates: learner.counters.updates,
        env_steps: learner.received(),
        refused: learner.refused,
        lost: learner.lost,
        taken_twice: learner.taken_twice,
        resends_dropped: learner.resends_dropped,
        cached: learner.cached,
        replay_len: learner.algorithm.replay_len(),
        resumed_from,
    })
}

impl<'a> Learner<'a> {
    /// A learner with fresh networks and an empty replay, its log not opened yet.
    fn new(config: &'a RunConfig) -> anyhow::Result<Self> {
        let spec = cash_sim::make(config.env.id, config.env.action_repeat)
            .map_err(anyhow::Error::msg)?
            .spec()
            .clone();
        let algorithm = Algorithm::new(config, spec.obs_dim, spec.act_dim)?;
        let layout_hash = algorithm.layout().hash();
        Ok(Learner {
            config,
            algorithm,
            layout: TransitionLayout {
                obs_dim: spec.obs_dim,
                act_dim: spec.act_dim,
            },
            spec,
            counters: Counters {
                actor_env_steps: vec![0; config.actor.count],
                layout_hash,
                ..Default::default()
            },
            pace: Pace::new(config),
            gap_since: vec![None; config.actor.count],
            log: None,
            refused: 0,
            lost: 0,
            taken_twice: 0,
            resends_dropped: 0,
            cached: 0,
            flat: Vec::new(),
            granted: 0,
            confirmed: 0,
            last_publish: Instant::now(),
            heard: vec![None; config.actor.count],
        })
    }
}

impl Learner<'_> {
    fn received(&self) -> u64 {
        self.counters.actor_env_steps.iter().sum()
    }

    fn can_train(&self) -> bool {
        self.pace.may_update(
            self.counters.updates,
            self.received(),
            self.algorithm.replay_len(),
        )
    }

    fn budget(&self) -> u64 {
        self.pace.budget(
            self.counters.updates,
            self.received(),
            self.algorithm.replay_len(),
        )
    }

    /// Takes one validated transitions sample into the replay, refusing non-finite records. A
    /// sample arriving live (`now` is its arrival) is judged by `intake` and, when taken, written
    /// to the replay log before anything else; one read back from the log (`now` is `None`) was
    /// judged when it arrived and is taken again as it was.
    fn accept(
        &mut self,
        head: SampleHead,
        records: &[f32],
        now: Option<Instant>,
    ) -> anyhow::Result<()> {
        let actor = head.actor as usize;
        if actor >= self.counters.actor_env_steps.len() {
            self.refused += 1;
            tracing::error!(
                actor,
                actors = self.config.actor.count,
                "transitions from an actor index beyond actor.count refused"
            );
            return Ok(());
        }
        let layout = self.layout;
        let count = (records.len() / layout.stride()) as u64;
        let span = (count + u64::from(head.skipped)) * u64::from(self.config.env.action_repeat);
        let Some(start) = head.actor_env_steps.checked_sub(span) else {
            self.refused += 1;
            tracing::error!(
                actor,
                ?head,
                count,
                "sample spans more env steps than its actor's counter; refused"
            );
            return Ok(());
        };
        if now.is_some() {
            self.heard[actor] = now;
        }
        let before = self.counters.actor_env_steps[actor];
        let mut position = StreamPosition {
            steps: before,
            gap_since: self.gap_since[actor],
        };
        let verdict = intake::judge(&mut position, start, head.actor_env_steps, now);
        self.gap_since[actor] = position.gap_since;
        let (lost, overlap) = match verdict {
            Verdict::Duplicate => {
                self.resends_dropped += u64::from(count > 0);
                return Ok(());
            }
            Verdict::Wait => {
                tracing::debug!(
                    actor,
                    start,
                    at = before,
                    "sample past a gap waits for the resend"
                );
                return Ok(());
            }
            Verdict::Take { lost, overlap } => (lost, overlap),
        };
        if position.steps == before && count == 0 {
            return Ok(());
        }
        if let (Some(log), Some(_)) = (&mut self.log, now) {
            log.append(head, records)?;
        }
        self.counters.actor_env_steps[actor] = position.steps;
        let (lost, overlap) = (
            self.pace.transitions_in(lost),
            self.pace.transitions_in(overlap),
        );
        if lost + overlap > 0 {
            self.lost += lost;
            self.taken_twice += overlap;
            tracing::warn!(
                actor,
                lost,
                overlap,
                lost_total = self.lost,
                "gap or overlap in the transitions stream"
            );
        }
        let (o, a) = (layout.obs_dim, layout.act_dim);
        let mut action = vec![0.0f32; a];
        for record in records.chunks_exact(layout.stride()) {
            if let Err(e) = check_finite("transitions", record) {
                self.refused += 1;
                tracing::warn!(error = %e, actor, "transition refused");
                continue;
            }
            // The actors record the actions they decided, in [-1, 1], the networks' units.
            for (x, &u) in action.iter_mut().zip(&record[layout.action()..]) {
                *x = u.clamp(-1.0, 1.0);
            }
            let tags = layout.tags(record);
            self.cached += u64::from(tags.cached);
            self.algorithm.push(
                (head.actor, tags.env as u32),
                Step {
                    obs: &record[..o],
                    action: &action,
                    reward: record[layout.reward()],
                    next_obs: &record[layout.next_obs()..layout.next_obs() + o],
                    terminated: tags.terminated,
                    truncated: tags.truncated,
                    cached: tags.cached,
                },
            );
        }
        Ok(())
    }

    fn publish(&mut self, params: &ParamsOut) -> anyhow::Result<()> {
        self.flat.clear();
        self.algorithm.export(&mut self.flat)?;
        if let Err(e) = check_finite("parameters", &self.flat) {
            anyhow::bail!("the networks diverged, not publishing them: {e}");
        }
        self.counters.publications += 1;
        let budget = self.budget();
        let mut header = ParamsHeader {
            layout_version: LAYOUT_VERSION,
            layout_hash: self.counters.layout_hash,
            version: self.counters.publications,
            updates: self.counters.updates,
            env_steps_budget: budget,
            active_actors: self.active_actors(),
            ..Default::default()
        };
        for (slot, steps) in header
            .actor_env_steps
            .iter_mut()
            .zip(&self.counters.actor_env_steps)
        {
            *slot = *steps;
        }
        params.send(header, &self.flat)?;
        tracing::debug!(
            version = header.version,
            budget,
            updates = header.updates,
            "published"
        );
        self.granted = budget;
        self.confirmed = self.received();
        self.last_publish = Instant::now();
        Ok(())
    }

    /// The actors heard from within `ACTIVE_WINDOW`, as [`ParamsHeader::active_actors`]'s bits.
    fn active_actors(&self) -> u64 {
        self.heard
            .iter()
            .enumerate()
            .filter(|(_, at)| at.is_some_and(|t| t.elapsed() <= ACTIVE_WINDOW))
            .fold(0, |mask, (i, _)| mask | 1 << i)
    }

    fn checkpoint(&mut self, dir: &Path) -> anyhow::Result<()> {
        // The log first: the checkpoint must never name a position the disk does not hold.
        if let Some(log) = &mut self.log {
            self.counters.replay_log = log.sync()?;
        }
        self.counters.retrain_clock = self.algorithm.retrain_clock();
        self.counters.optimizer_steps = self.algorithm.optimizer_steps();
        let path = checkpoint::path_of(dir, CHECKPOINT_STEM, self.counters.updates);
        checkpoint::save(
            &path,
            &self.algorithm.state_tensors()?,
            &serde_json::to_value(&self.counters)?,
        )?;
        checkpoint::prune(dir, CHECKPOINT_STEM, self.config.learner.keep_checkpoints)?;
        tracing::info!(path = %path.display(), updates = self.counters.updates, "checkpoint written");
        Ok(())
    }

    /// Restores the newest loadable checkpoint; damaged newer ones are reported and skipped.
    fn resume(&mut self, dir: &Path) -> anyhow::Result<Option<PathBuf>> {
        let (found, skipped) = checkpoint::latest_valid(dir, CHECKPOINT_STEM);
        for e in &skipped {
            tracing::error!(error = %e, "checkpoint skipped");
        }
        let Some((path, ckpt)) = found else {
            return Ok(None);
        };
        let counters: Counters = serde_json::from_value(ckpt.counters.clone())
            .map_err(|e| anyhow::anyhow!("{}: counters: {e}", path.display()))?;
        anyhow::ensure!(
            counters.actor_env_steps.len() == self.config.actor.count,
            "{}: written for {} actors, this config has actor.count = {}",
            path.display(),
            counters.actor_env_steps.len(),
            self.config.actor.count
        );
        if counters.layout_hash != self.counters.layout_hash {
            // Name what differs: a model from before a change of shape (TD-MPC's termination
            // head, say) is refused by the tensors it lacks, not misread.
            let ours: std::collections::BTreeSet<String> = self
                .algorithm
                .state_tensors()?
                .into_iter()
                .map(|(n, _)| n)
                .collect();
            let lacks: Vec<&String> = ours
                .iter()
                .filter(|n| !ckpt.tensors.contains_key(*n))
                .take(3)
                .collect();
            let extra: Vec<&String> = ckpt
                .tensors
                .keys()
                .filter(|n| !ours.contains(*n))
                .take(3)
                .collect();
            anyhow::bail!(
                "{}: written for another network layout than this config's (it lacks {lacks:?}, \
                 has {extra:?} beyond it); start a new run id for this config",
                path.display()
            );
        }
        self.algorithm.restore(&ckpt, &counters.optimizer_steps)?;
        tracing::info!(path = %path.display(), updates = counters.updates, "resumed from checkpoint");
        self.counters = counters;
        Ok(Some(path))
    }

    /// Rebuilds the replay from the log in `dir` by taking its samples again in order, then
    /// reconciles the counters with the checkpoint's: the log may hold samples taken after the
    /// checkpoint (they count), and holds fewer only when it was damaged (the difference is lost).
    fn restore_replay(&mut self, dir: &Path) -> anyhow::Result<()> {
        let at_checkpoint = std::mem::replace(
            &mut self.counters.actor_env_steps,
            vec![0; self.config.actor.count],
        );
        let durable = self.counters.replay_log;
        let (mut index, mut after_checkpoint, mut failure) = (0u64, 0u64, None);
        let stride = self.layout.stride();
        let (log, recovery) = ReplayLog::open(dir, self.layout, |mut entry| {
            if index >= durable.entries {
                after_checkpoint += (entry.records.len() / stride) as u64;
            }
            index += 1;
            if entry.env_bounds {
                let actions = self.layout.action()..self.layout.action() + self.layout.act_dim;
                for record in entry.records.chunks_exact_mut(stride) {
                    self.spec.to_unit(&mut record[actions.clone()]);
                }
            }
            if failure.is_none() {
                failure = self.accept(entry.head, &entry.records, None).err();
            }
        })?;
        if let Some(e) = failure {
            return Err(e.context(format!("{}: restoring the replay", dir.display())));
        }
        if let Some(damage) = &recovery.damage {
            tracing::error!(
                damage,
                "replay log damaged: cut at the last valid entry, the rest never loaded"
            );
        }
        if recovery.entries < durable.entries {
            tracing::error!(
                read = recovery.entries,
                checkpointed = durable.entries,
                "the replay log holds fewer samples than the checkpoint made durable"
            );
        }
        for (steps, &checkpointed) in self.counters.actor_env_steps.iter_mut().zip(&at_checkpoint) {
            if checkpointed > *steps {
                self.lost += self.pace.transitions_in(checkpointed - *steps);
                *steps = checkpointed;
            }
        }
        self.algorithm
            .set_retrain_clock(self.counters.retrain_clock + after_checkpoint);
        if recovery.entries > 0 {
            tracing::info!(
                samples = recovery.entries,
                transitions = self.algorithm.replay_len(),
                after_checkpoint,
                env_steps = self.received(),
                "replay restored from its log"
            );
        }
        self.log = Some(log);
        Ok(())
    }
}

/// Means of the reported values and the update rate over the last reporting interval.
struct Window {
    started: Instant,
    start_updates: u64,
    /// Per value: the sum and the number of updates that reported it (finite). A value may be
    /// missing in some updates: SAC with a policy delay steps its policy in some only and
    /// reports the policy loss and entropy of the others as NaN.
    sum: [f64; TRAIN_VALUES],
    reported: [u32; TRAIN_VALUES],
}

impl Window {
    fn new(updates: u64) -> Self {
        Self {
            started: Instant::now(),
            start_updates: updates,
            sum: [0.0; TRAIN_VALUES],
            reported: [0; TRAIN_VALUES],
        }
    }

    fn add(&mut self, values: [f32; TRAIN_VALUES]) {
        for ((sum, n), v) in self.sum.iter_mut().zip(&mut self.reported).zip(values) {
            if v.is_finite() {
                *sum += f64::from(v);
                *n += 1;
            }
        }
    }

    /// The interval's means; a value no update reported (every value, in the report at exit
    /// right after a regular one) is NaN, "none", and so is the rate with no update at all.
    fn report(&mut self, learner: &Learner<'_>) -> MetricsSample {
        let updates = learner.counters.updates - self.start_updates;
        let elapsed = self.started.elapsed().as_secs_f32().max(1e-6);
        let mut values = [f32::NAN; TRAIN_VALUES];
        for ((v, sum), n) in values.iter_mut().zip(self.sum).zip(self.reported) {
            if n > 0 {
                *v = (sum / f64::from(n)) as f32;
            }
        }
        let record = MetricsSample {
            layout_version: LAYOUT_VERSION,
            kind: MetricKind::Train as u32,
            source: 0,
            episode_length: 0,
            env_steps: learner.received(),
            updates: learner.counters.updates,
            replay_len: learner.algorithm.replay_len() as u64,
            episode_return: 0.0,
            updates_per_s: if updates == 0 {
                f32::NAN
            } else {
                updates as f32 / elapsed
            },
            values,
        };
        *self = Window::new(learner.counters.updates);
        record
    }
}

#[cfg(test)]
mod resume_tests;
