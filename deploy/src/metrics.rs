//! The supervisor's view of a run's metrics: a thread that sleeps on the metrics event and
//! forwards records, metrics.csv, and the aggregates the progress line and the plot show.

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use cash_proto::config::Algorithm;
use cash_proto::services::{self, Ipc, MetricsIn, Sizing};
use cash_proto::{MetricKind, MetricsSample, RunScope};
use iceoryx2::prelude::*;

use crate::tensorboard::EventWriter;

/// metrics.csv's columns before the algorithm's own.
const LEADING_COLUMNS: &str = "wall_s,kind,source,env_steps,updates,episode_return,episode_length";
/// metrics.csv's columns after the algorithm's own.
const TRAILING_COLUMNS: &str = "updates_per_s,replay_len,cause";

/// The header every run wrote before the columns were named per algorithm: SAC's names, under
/// which TD-MPC wrote its value, policy, consistency and reward losses. A TD-MPC run directory
/// that has it gets its own header when the run continues (see [`MetricsWriter::open`]).
const HEADER_BEFORE_NAMED_COLUMNS: &str = "wall_s,kind,source,env_steps,updates,episode_return,episode_length,q_loss,policy_loss,alpha,entropy,updates_per_s,replay_len,cause";

/// metrics.csv's header for a run of `algorithm`: the run's columns, the algorithm's train
/// values by their names ([`Algorithm::train_columns`]), the learner's rate and replay size,
/// and a restart's cause.
pub fn csv_header(algorithm: Algorithm) -> String {
    let named = algorithm.train_columns().join(",");
    format!("{LEADING_COLUMNS},{named},{TRAILING_COLUMNS}")
}

/// Starts the thread that receives metrics records and sends them to `out` until `stop` is set.
/// iceoryx2 ports are not `Send`, so the node and its ports live and die on that thread.
pub fn spawn_receiver(
    scope: RunScope,
    actors: usize,
    out: tokio::sync::mpsc::UnboundedSender<MetricsSample>,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<anyhow::Result<()>> {
    std::thread::spawn(move || {
        let node = services::node(&scope, "supervisor")?;
        let metrics = MetricsIn::open(&node, Sizing { actors })?;
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| anyhow::anyhow!("metrics wait set: {e:?}"))?;
        let _guard = waitset
            .attach_notification(metrics.ready.port())
            .map_err(|e| anyhow::anyhow!("attaching the metrics listener: {e:?}"))?;
        while !stop.load(Ordering::Relaxed) {
            waitset
                .wait_and_process_once_with_timeout(
                    |_| CallbackProgression::Stop,
                    Duration::from_millis(200),
                )
                .map_err(|e| anyhow::anyhow!("waiting for metrics: {e:?}"))?;
            metrics.ready.clear();
            metrics.drain(|record| {
                let _ = out.send(record);
            })?;
        }
        Ok(())
    })
}

/// Aggregates of a run's metrics so far.
#[derive(Debug, Default, Clone)]
pub struct RunStats {
    /// Latest env-step count reported by each actor.
    pub actor_steps: Vec<u64>,
    /// `(env_steps, return)` of every training episode.
    pub episodes: Vec<(u64, f64)>,
    /// `(env_steps, mean return)` of every evaluation (the online policy's).
    pub evals: Vec<(u64, f64)>,
    /// Actor mode `cash`: `(env_steps, mean return)` of every evaluation of the CASH agent.
    pub cash_evals: Vec<(u64, f64)>,
    /// `(updates, first, second)` train values of every learner report: the Q or value loss
    /// and the policy loss.
    pub losses: Vec<(u64, f64, f64)>,
    /// The names of the algorithm's train values (metrics.csv's), for labels.
    pub train_columns: Vec<String>,
    /// Learner updates so far.
    pub updates: u64,
    /// Env steps the learner had received at its latest report.
    pub learner_env_steps: u64,
    /// Learner updates per second in the latest report.
    pub updates_per_s: f64,
}

impl RunStats {
    /// Stats of a run of `algorithm` with `actors` actors.
    pub fn new(actors: usize, algorithm: Algorithm) -> Self {
        Self {
            actor_steps: vec![0; actors],
            train_columns: algorithm
                .train_columns()
                .iter()
                .map(|&c| c.to_owned())
                .collect(),
            ..Default::default()
        }
    }

    /// The stats of a run that continues `path` (a resumed run's metrics.csv; a new run's does
    /// not exist yet, which gives [`RunStats::new`]): its rows so far, with the actors' and the
    /// learner's counts left to their first reports of this start.
    pub fn continuing(path: &Path, actors: usize, algorithm: Algorithm) -> anyhow::Result<Self> {
        if !path.exists() {
            return Ok(Self::new(actors, algorithm));
        }
        let mut stats = Self::from_csv(path)?;
        stats.actor_steps = vec![0; actors];
        Ok(stats)
    }

    /// Actor 0's env steps at the run's latest evaluation (0 when none): an evaluation is filed
    /// at its actor's count times the actors (see [`RunStats::filed_at`]).
    pub fn evaluated_through(&self) -> u64 {
        let latest = self.evals.iter().map(|e| e.0).max().unwrap_or(0);
        latest / self.actor_steps.len().max(1) as u64
    }

    /// Env steps of all actors together: what they reported with their episodes, or what the
    /// learner had received at its latest report if that is more (an actor reports only at the
    /// end of an episode; the learner's last report is exact).
    pub fn env_steps(&self) -> u64 {
        self.actor_steps
            .iter()
            .sum::<u64>()
            .max(self.learner_env_steps)
    }

    /// The run's env steps that an accepted record is filed under: where the run stands as it
    /// arrives, except for an evaluation, which is filed where it began — its actor's count then
    /// times the actors, who share the run evenly (the other actors train on while actor 0
    /// evaluates, and the learner's count may be ahead of actor 0's when its report arrives).
    pub fn filed_at(&self, kind: MetricKind, r: &MetricsSample) -> u64 {
        match kind {
            MetricKind::Eval | MetricKind::CashEval => r.env_steps * self.actor_steps.len() as u64,
            MetricKind::Episode | MetricKind::Train => self.env_steps(),
        }
    }

    /// Mean return of the last `n` training episodes.
    pub fn recent_return(&self, n: usize) -> Option<f64> {
        let tail = &self.episodes[self.episodes.len().saturating_sub(n)..];
        (!tail.is_empty()).then(|| tail.iter().map(|e| e.1).sum::<f64>() / tail.len() as f64)
    }

    /// Takes one record; returns its kind, or `None` for a record that is refused (logged).
    pub fn add(&mut self, r: &MetricsSample) -> Option<MetricKind> {
        let kind = match r.kind() {
            Ok(k) => k,
            Err(e) => {
                tracing::warn!(error = %e, "metrics record refused");
                return None;
            }
        };
        match kind {
            MetricKind::Episode | MetricKind::Eval | MetricKind::CashEval => {
                let Some(slot) = self.actor_steps.get_mut(r.source as usize) else {
                    tracing::warn!(
                        source = r.source,
                        "metrics record from an unknown actor refused"
                    );
                    return None;
                };
                *slot = (*slot).max(r.env_steps);
                let at = self.filed_at(kind, r);
                let v = f64::from(r.episode_return);
                match kind {
                    MetricKind::Episode => self.episodes.push((at, v)),
                    MetricKind::CashEval => self.cash_evals.push((at, v)),
                    _ => self.evals.push((at, v)),
                }
            }
            MetricKind::Train => {
                self.updates = r.updates;
                self.learner_env_steps = self.learner_env_steps.max(r.env_steps);
                // NaN means "none": a report at exit with no update since the last one.
                if r.values[0].is_finite() {
                    self.updates_per_s = f64::from(r.updates_per_s);
                    self.losses
                        .push((r.updates, f64::from(r.values[0]), f64::from(r.values[1])));
                }
            }
        }
        Some(kind)
    }
}

impl RunStats {
    /// Rebuilds the stats of a finished (or running) run from its `metrics.csv`, for redrawing its
    /// curves; the train values' names come from its header (every header so far has the Q or
    /// value loss and the policy loss at fields 7 and 8). Rows that do not parse are reported
    /// with their line number.
    pub fn from_csv(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let mut stats = RunStats::default();
        let header = text.lines().next().unwrap_or_default();
        stats.train_columns = header
            .split(',')
            .skip(LEADING_COLUMNS.split(',').count())
            .take_while(|&c| c != "updates_per_s")
            .map(str::to_owned)
            .collect();
        for (n, line) in text.lines().enumerate().skip(1) {
            let f: Vec<&str> = line.split(',').collect();
            let bad = || anyhow::anyhow!("{}:{}: not a metrics row: {line}", path.display(), n + 1);
            let num = |i: usize| -> anyhow::Result<f64> {
                f.get(i).and_then(|v| v.parse().ok()).ok_or_else(bad)
            };
            match f.get(1).copied() {
                Some("episode") => stats.episodes.push((num(3)? as u64, num(5)?)),
                Some("eval") => stats.evals.push((num(3)? as u64, num(5)?)),
                Some("eval_cash") => stats.cash_evals.push((num(3)? as u64, num(5)?)),
                Some("restart") => {}
                Some("train") => {
                    stats.updates = num(4)? as u64;
                    if f.get(7).is_some_and(|v| !v.is_empty()) {
                        stats.losses.push((stats.updates, num(7)?, num(8)?));
                    }
                }
                _ => return Err(bad()),
            }
        }
        stats.actor_steps = vec![stats
            .episodes
            .iter()
            .chain(&stats.evals)
            .map(|e| e.0)
            .max()
            .unwrap_or(0)];
        Ok(stats)
    }
}

/// Takes one record into `stats` and, when accepted, appends it to `csv`.
pub fn ingest(
    stats: &mut RunStats,
    csv: &mut MetricsWriter,
    record: &MetricsSample,
) -> std::io::Result<()> {
    match stats.add(record) {
        Some(kind) => csv.write(kind, record, stats.filed_at(kind, record)),
        None => Ok(()),
    }
}

/// metrics.csv and, when the run keeps them, its TensorBoard event file: one row each, appended
/// as records arrive.
pub struct MetricsWriter {
    file: std::io::BufWriter<std::fs::File>,
    /// The same rows as scalars (see [`tensorboard_scalars`]).
    events: Option<EventWriter>,
    /// metrics.csv's columns.
    columns: Vec<String>,
    started: Instant,
    /// The run's wall-clock before this start: the last row's `wall_s` of a continued file, so
    /// that `wall_s` counts the run's seconds across its starts (0 for a new file).
    carried_s: f64,
    /// How many train values the run's algorithm names.
    named: usize,
}

impl MetricsWriter {
    /// Opens (or continues) the metrics.csv of a run of `algorithm`, writing the header to a new
    /// file, and starts an event file in `tensorboard_dir` if one is given. A metrics.csv with
    /// another header is refused by name, except the one every run wrote before the columns
    /// were named per algorithm: a TD-MPC run's is rewritten to TD-MPC's names (atomically,
    /// every row kept, an empty `termination_loss` added), SAC's and LOOP's are theirs already.
    pub fn open(
        path: &Path,
        tensorboard_dir: Option<&Path>,
        algorithm: Algorithm,
    ) -> anyhow::Result<Self> {
        let header = csv_header(algorithm);
        let mut carried_s = 0.0;
        if path.exists() {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", path.display()))?;
            let text = without_unfinished_row(path, &text)?;
            adopt_header(path, text, &header)?;
            carried_s = last_wall_s(path, text)?;
        }
        Ok(Self {
            file: cash_proto::process::append_csv(path, &header).map_err(anyhow::Error::msg)?,
            events: tensorboard_dir.map(EventWriter::create).transpose()?,
            columns: header.split(',').map(str::to_string).collect(),
            started: Instant::now(),
            carried_s,
            named: algorithm.train_columns().len(),
        })
    }

    /// The run's wall-clock seconds: those of its earlier starts and this one's so far.
    pub fn run_seconds(&self) -> f64 {
        self.carried_s + self.started.elapsed().as_secs_f64()
    }

    /// Appends one accepted record; `env_steps` is the run's total at that moment.
    pub fn write(
        &mut self,
        kind: MetricKind,
        r: &MetricsSample,
        env_steps: u64,
    ) -> std::io::Result<()> {
        let fields = self.fields(kind, r, env_steps);
        writeln!(self.file, "{}", fields.join(","))?;
        if let Some(events) = &mut self.events {
            let scalars = tensorboard_scalars(kind, &self.columns, &fields);
            events.scalars(unix_seconds(), env_steps, &scalars)?;
        }
        Ok(())
    }

    /// The fields of a record's row, in the order of the header.
    fn fields(&self, kind: MetricKind, r: &MetricsSample, env_steps: u64) -> Vec<String> {
        let t = self.run_seconds();
        // An empty field where there is nothing to report (NaN from the learner, or a column of
        // another kind of row).
        let field = |x: f32| {
            if x.is_finite() {
                x.to_string()
            } else {
                String::new()
            }
        };
        let mut fields = vec![
            format!("{t:.3}"),
            kind.name().to_string(),
            r.source.to_string(),
            env_steps.to_string(),
            r.updates.to_string(),
        ];
        match kind {
            MetricKind::Episode | MetricKind::Eval | MetricKind::CashEval => {
                fields.push(field(r.episode_return));
                fields.push(r.episode_length.to_string());
                fields.resize(self.columns.len(), String::new());
            }
            MetricKind::Train => {
                fields.extend([String::new(), String::new()]);
                fields.extend(r.values[..self.named].iter().map(|&x| field(x)));
                fields.push(field(r.updates_per_s));
                fields.push(r.replay_len.to_string());
                fields.push(String::new());
            }
        }
        fields
    }

    /// Appends a `restart` row: `process` exited with `cause` and is being restarted.
    pub fn write_restart(
        &mut self,
        process: &str,
        cause: &str,
        env_steps: u64,
        updates: u64,
    ) -> std::io::Result<()> {
        let t = self.run_seconds();
        let cause = cause.replace(',', ";");
        let empty = ",".repeat(self.named + 5);
        writeln!(
            self.file,
            "{t:.3},restart,{process},{env_steps},{updates}{empty}{cause}"
        )?;
        // A restart is rare and the moment worth keeping: on disk at once.
        self.file.flush()
    }

    /// Pushes buffered rows to the files.
    pub fn flush(&mut self) -> std::io::Result<()> {
        if let Some(events) = &mut self.events {
            events.flush()?;
        }
        self.file.flush()
    }
}

/// A metrics.csv row as TensorBoard scalars, each numeric field under `<kind>/<column>`
/// (`eval/episode_return`, `train/value_loss`), stable across runs. The row's time and env
/// steps are the event's own; its source (which actor) and empty fields are no scalar.
pub fn tensorboard_scalars(
    kind: MetricKind,
    columns: &[String],
    fields: &[String],
) -> Vec<(String, f32)> {
    const NOT_SCALARS: [&str; 4] = ["wall_s", "kind", "source", "env_steps"];
    columns
        .iter()
        .zip(fields)
        .filter(|(c, _)| !NOT_SCALARS.contains(&c.as_str()))
        .filter_map(|(c, f)| Some((format!("{}/{c}", kind.name()), f.parse::<f32>().ok()?)))
        .collect()
}

fn unix_seconds() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs_f64()
}

/// `text`, the existing metrics.csv at `path`, up to its last line end: a last row that a kill
/// left without one is cut off the file, since appending would merge the next row into it and
/// its fields are not all there.
fn without_unfinished_row<'a>(path: &Path, text: &'a str) -> anyhow::Result<&'a str> {
    let whole = text.rfind('\n').map_or(0, |i| i + 1);
    if whole < text.len() {
        let file = std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .and_then(|f| f.set_len(whole as u64).map(|()| f))
            .map_err(|e| {
                anyhow::anyhow!("{}: cutting its unfinished last row: {e}", path.display())
            })?;
        file.sync_all()?;
        tracing::warn!(path = %path.display(), row = &text[whole..], "metrics.csv's unfinished last row cut off");
    }
    Ok(&text[..whole])
}

/// The `wall_s` of the last row of `text`, the metrics.csv at `path` (0 if it has no row).
fn last_wall_s(path: &Path, text: &str) -> anyhow::Result<f64> {
    let Some(last) = text.lines().skip(1).last() else {
        return Ok(0.0);
    };
    let first = last.split(',').next().unwrap_or_default();
    first
        .parse::<f64>()
        .ok()
        .filter(|t| t.is_finite() && *t >= 0.0)
        .ok_or_else(|| {
            anyhow::anyhow!(
                "{}: its last row `{last}` does not begin with a wall_s in seconds",
                path.display()
            )
        })
}

/// Makes the existing metrics.csv at `path`, whose text is `text`, carry `header` (see
/// [`MetricsWriter::open`]).
fn adopt_header(path: &Path, text: &str, header: &str) -> anyhow::Result<()> {
    let first = text.lines().next().unwrap_or_default();
    if first == header {
        return Ok(());
    }
    let tdmpc = csv_header(Algorithm::Tdmpc);
    if first == HEADER_BEFORE_NAMED_COLUMNS && header == tdmpc {
        // The old columns held TD-MPC's values in the order of its names; only the termination
        // loss is new, after the fourth (where `updates_per_s` was).
        let old: Vec<&str> = HEADER_BEFORE_NAMED_COLUMNS.split(',').collect();
        let at = old
            .iter()
            .position(|&c| c == "updates_per_s")
            .unwrap_or(old.len());
        let mut out = format!("{tdmpc}\n");
        for line in text.lines().skip(1) {
            let mut fields: Vec<&str> = line.split(',').collect();
            anyhow::ensure!(
                fields.len() == old.len(),
                "{}: row `{line}` has {} fields where its header names {}",
                path.display(),
                fields.len(),
                old.len()
            );
            fields.insert(at, "");
            out.push_str(&fields.join(","));
            out.push('\n');
        }
        cash_proto::process::write_atomically(path, out.as_bytes())
            .map_err(|e| anyhow::anyhow!("{}: rewriting its header: {e}", path.display()))?;
        tracing::info!(path = %path.display(), "metrics.csv's columns renamed to TD-MPC's");
        return Ok(());
    }
    if text.is_empty() {
        // Created and killed before its header reached the disk.
        return std::fs::write(path, format!("{header}\n"))
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()));
    }
    anyhow::bail!(
        "{}: its columns are `{first}` but this run writes `{header}` (a run directory of \
         another algorithm? continue it with its own config, or start a new --run-id)",
        path.display()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use cash_proto::LAYOUT_VERSION;

    fn record(kind: MetricKind, source: u32, env_steps: u64, ret: f32) -> MetricsSample {
        MetricsSample {
            layout_version: LAYOUT_VERSION,
            kind: kind as u32,
            source,
            env_steps,
            episode_return: ret,
            ..Default::default()
        }
    }

    #[test]
    fn totals_sum_actors_and_bad_records_are_refused() {
        let mut s = RunStats::new(2, Algorithm::Sac);
        s.add(&record(MetricKind::Episode, 0, 200, -1000.0));
        s.add(&record(MetricKind::Episode, 1, 400, -800.0));
        assert_eq!(s.env_steps(), 600);
        assert_eq!(s.episodes.last(), Some(&(600, -800.0)));
        assert_eq!(s.recent_return(2), Some(-900.0));
        assert_eq!(s.add(&record(MetricKind::Episode, 7, 1, 0.0)), None);
        let mut bad = record(MetricKind::Eval, 0, 1, 0.0);
        bad.kind = 99;
        assert_eq!(s.add(&bad), None);
        bad.kind = MetricKind::Eval as u32;
        bad.layout_version = 0;
        assert_eq!(s.add(&bad), None);
    }

    #[test]
    fn an_evaluation_is_filed_where_it_began() {
        let mut s = RunStats::new(2, Algorithm::Sac);
        s.add(&record(MetricKind::Episode, 0, 1200, -1.0));
        s.add(&record(MetricKind::Episode, 1, 1100, -1.0));
        // Actor 0 began it at 1 000 of its env steps and reports it at 1 200, the run at 2 300.
        let eval = record(MetricKind::Eval, 0, 1000, -5.0);
        assert_eq!(s.add(&eval), Some(MetricKind::Eval));
        assert_eq!(s.filed_at(MetricKind::Eval, &eval), 2000);
        assert_eq!(s.evals.last(), Some(&(2000, -5.0)));
        assert_eq!(s.env_steps(), 2300, "the run's count stays where it is");
    }

    #[test]
    fn the_cash_agent_s_evaluation_is_kept_apart_from_the_online_one_and_read_back() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("metrics.csv");
        let mut csv = MetricsWriter::open(&path, None, Algorithm::Tdmpc).unwrap();
        let mut stats = RunStats::new(1, Algorithm::Tdmpc);
        ingest(
            &mut stats,
            &mut csv,
            &record(MetricKind::Eval, 0, 1000, 50.0),
        )
        .unwrap();
        ingest(
            &mut stats,
            &mut csv,
            &record(MetricKind::CashEval, 0, 1000, 600.0),
        )
        .unwrap();
        csv.flush().unwrap();
        assert_eq!(
            (stats.evals.clone(), stats.cash_evals.clone()),
            (vec![(1000, 50.0)], vec![(1000, 600.0)])
        );
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains(",eval_cash,0,1000,"), "{text}");
        let again = RunStats::from_csv(&path).unwrap();
        assert_eq!(
            (again.evals, again.cash_evals),
            (vec![(1000, 50.0)], vec![(1000, 600.0)])
        );
    }

    #[test]
    fn a_resumed_run_s_stats_hold_its_rows_so_far_and_where_actor_0_last_evaluated() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("metrics.csv");
        let fresh = RunStats::continuing(&path, 2, Algorithm::Tdmpc).unwrap();
        assert_eq!((fresh.actor_steps.len(), fresh.evaluated_through()), (2, 0));
        let mut csv = MetricsWriter::open(&path, None, Algorithm::Tdmpc).unwrap();
        let mut stats = RunStats::new(2, Algorithm::Tdmpc);
        for r in [
            record(MetricKind::Episode, 1, 4000, 10.0),
            // Actor 0 evaluates at 5 016 of its env steps: filed at the run's 10 032.
            record(MetricKind::Eval, 0, 5016, 50.0),
            record(MetricKind::Episode, 0, 5500, 20.0),
        ] {
            ingest(&mut stats, &mut csv, &r).unwrap();
        }
        csv.flush().unwrap();
        drop(csv);
        let resumed = RunStats::continuing(&path, 2, Algorithm::Tdmpc).unwrap();
        assert_eq!(resumed.evals, vec![(10_032, 50.0)]);
        assert_eq!(resumed.episodes.len(), 2);
        assert_eq!(resumed.evaluated_through(), 5016);
        // The counts come from this start's reports, per actor.
        assert_eq!((resumed.env_steps(), resumed.actor_steps), (0, vec![0, 0]));
    }

    #[test]
    fn the_learners_exit_report_gives_counts_and_no_losses_and_restarts_are_rows() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("metrics.csv");
        let mut csv = MetricsWriter::open(&path, None, Algorithm::Sac).unwrap();
        let mut stats = RunStats::new(1, Algorithm::Sac);
        let mut train = record(MetricKind::Train, 0, 900, 0.0);
        train.updates = 500;
        train.values = [0.5, -1.0, 0.1, 0.2, f32::NAN];
        train.updates_per_s = 40.0;
        train.replay_len = 900;
        ingest(&mut stats, &mut csv, &train).unwrap();
        csv.write_restart("learner", "signal: 9 (SIGKILL)", 900, 500)
            .unwrap();
        // At exit: every count exact, nothing else to report.
        let mut last = record(MetricKind::Train, 0, 1000, 0.0);
        last.updates = 600;
        last.values = [f32::NAN; cash_proto::TRAIN_VALUES];
        last.updates_per_s = f32::NAN;
        last.replay_len = 1000;
        ingest(&mut stats, &mut csv, &last).unwrap();
        csv.flush().unwrap();
        assert_eq!((stats.env_steps(), stats.updates), (1000, 600));
        assert_eq!(
            stats.losses,
            [(500, 0.5, -1.0)],
            "no loss of 0 drawn at the end"
        );
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.lines().all(|l| !l.contains("NaN")), "{text}");
        assert!(
            text.contains(",restart,learner,900,500,,,,,,,,,signal: 9 (SIGKILL)"),
            "{text}"
        );
        let again = RunStats::from_csv(&path).unwrap();
        assert_eq!((again.updates, again.losses), (600, vec![(500, 0.5, -1.0)]));
    }

    fn train(updates: u64, values: [f32; cash_proto::TRAIN_VALUES]) -> MetricsSample {
        MetricsSample {
            updates,
            values,
            updates_per_s: 5.0,
            replay_len: updates,
            ..record(MetricKind::Train, 0, updates, 0.0)
        }
    }

    #[test]
    fn each_algorithm_names_its_own_columns_and_every_row_has_them_all() {
        let tmp = tempfile::tempdir().unwrap();
        for algorithm in [Algorithm::Sac, Algorithm::Tdmpc, Algorithm::Loop] {
            let path = tmp.path().join(format!("{algorithm:?}.csv"));
            let mut csv = MetricsWriter::open(&path, None, algorithm).unwrap();
            let mut stats = RunStats::new(1, algorithm);
            ingest(
                &mut stats,
                &mut csv,
                &record(MetricKind::Episode, 0, 10, 3.0),
            )
            .unwrap();
            ingest(&mut stats, &mut csv, &train(20, [1.0, 2.0, 3.0, 4.0, 5.0])).unwrap();
            csv.write_restart("learner", "exit status: 1", 20, 20)
                .unwrap();
            drop(csv);
            let text = std::fs::read_to_string(&path).unwrap();
            let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
            let named = algorithm.train_columns();
            assert_eq!(&header[7..7 + named.len()], named);
            for line in text.lines() {
                assert_eq!(
                    line.split(',').count(),
                    header.len(),
                    "{algorithm:?}: {line}"
                );
            }
            let train_row: Vec<&str> = text.lines().nth(2).unwrap().split(',').collect();
            let column = |name: &str| train_row[header.iter().position(|&h| h == name).unwrap()];
            assert_eq!((column("policy_loss"), column("replay_len")), ("2", "20"));
            let again = RunStats::from_csv(&path).unwrap();
            assert_eq!(again.train_columns, named);
            assert_eq!(again.losses, [(20, 1.0, 2.0)]);
        }
        let tdmpc = csv_header(Algorithm::Tdmpc);
        assert!(tdmpc
            .contains(",value_loss,policy_loss,consistency_loss,reward_loss,termination_loss,"));
        assert!(
            !tdmpc.contains("alpha") && !tdmpc.contains("entropy"),
            "{tdmpc}"
        );
    }

    #[test]
    fn a_tdmpc_run_written_under_the_old_names_continues_under_its_own() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("metrics.csv");
        let old_rows = [
            "9.5,episode,0,1000,0,302.5,188,,,,,,,",
            "12.0,train,0,1100,50,,,0.36,-2.4,0.001,0.46,4.9,1100,",
            "13.0,restart,planner,1100,50,,,,,,,,,signal: 9 (SIGKILL)",
        ];
        let old = format!("{HEADER_BEFORE_NAMED_COLUMNS}\n{}\n", old_rows.join("\n"));
        std::fs::write(&path, &old).unwrap();
        let mut csv = MetricsWriter::open(&path, None, Algorithm::Tdmpc).unwrap();
        csv.write(
            MetricKind::Train,
            &train(100, [0.3, -2.5, 0.002, 0.4, 0.1]),
            1200,
        )
        .unwrap();
        drop(csv);
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], csv_header(Algorithm::Tdmpc));
        assert_eq!(
            lines[2],
            "12.0,train,0,1100,50,,,0.36,-2.4,0.001,0.46,,4.9,1100,"
        );
        assert_eq!(
            lines[3],
            "13.0,restart,planner,1100,50,,,,,,,,,,signal: 9 (SIGKILL)"
        );
        assert!(
            lines[4].ends_with(",0.3,-2.5,0.002,0.4,0.1,5,100,"),
            "{}",
            lines[4]
        );
        let stats = RunStats::from_csv(&path).unwrap();
        assert_eq!(stats.losses.len(), 2);
        assert_eq!(stats.losses[0], (50, 0.36, -2.4));

        // A SAC run's file (the old header is SAC's) is SAC's; for TD-MPC's config it is a
        // run directory of another algorithm: refused by name, and left as it was.
        let sac = tmp.path().join("sac.csv");
        std::fs::write(&sac, &old).unwrap();
        assert!(MetricsWriter::open(&sac, None, Algorithm::Sac).is_ok());
        assert_eq!(std::fs::read_to_string(&sac).unwrap(), old);
        let e = MetricsWriter::open(&path, None, Algorithm::Sac)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("metrics.csv") && e.contains("value_loss"), "{e}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), text);
    }

    #[test]
    fn a_continued_file_counts_the_run_s_seconds_on_and_its_cut_last_row_is_dropped() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("metrics.csv");
        let fresh = MetricsWriter::open(&path, None, Algorithm::Sac).unwrap();
        assert!(fresh.run_seconds() < 60.0, "a new file starts at 0");
        drop(fresh);
        let header = csv_header(Algorithm::Sac);
        let whole = "8331.040,episode,0,55550,0,302.5,188,,,,,,,";
        // Killed while writing its next row: no line end.
        std::fs::write(&path, format!("{header}\n{whole}\n9000.5,trai")).unwrap();
        let mut csv = MetricsWriter::open(&path, None, Algorithm::Sac).unwrap();
        let t = csv.run_seconds();
        assert!((8331.04..8391.04).contains(&t), "{t}");
        csv.write(
            MetricKind::Episode,
            &record(MetricKind::Episode, 0, 55600, 10.0),
            55600,
        )
        .unwrap();
        drop(csv);
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3, "{text}");
        assert_eq!(lines[1], whole);
        let wall: f64 = lines[2].split(',').next().unwrap().parse().unwrap();
        assert!((8331.04..8391.04).contains(&wall), "{}", lines[2]);
        assert!(lines[2].contains(",episode,0,55600,"), "{}", lines[2]);

        // A last row that holds no time is named, and the file left as it was.
        let bad = format!("{header}\nsoon,episode,0,1,0,1,1,,,,,,,\n");
        std::fs::write(&path, &bad).unwrap();
        let e = MetricsWriter::open(&path, None, Algorithm::Sac)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("metrics.csv") && e.contains("soon,episode"),
            "{e}"
        );
        assert_eq!(std::fs::read_to_string(&path).unwrap(), bad);
    }
}
