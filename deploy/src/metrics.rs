//! The supervisor's view of a run's metrics: a thread that sleeps on the metrics event and
//! forwards records, metrics.csv, and the aggregates the progress line and the plot show.

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use cash_proto::services::{self, Ipc, MetricsIn, Sizing};
use cash_proto::{MetricKind, MetricsSample, RunScope};
use iceoryx2::prelude::*;

/// Column names of metrics.csv.
pub const CSV_HEADER: &str = "wall_s,kind,source,env_steps,updates,episode_return,episode_length,q_loss,policy_loss,alpha,entropy,updates_per_s,replay_len,cause";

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
    /// `(env_steps, mean return)` of every evaluation.
    pub evals: Vec<(u64, f64)>,
    /// `(updates, q_loss, policy_loss)` of every learner report.
    pub losses: Vec<(u64, f64, f64)>,
    /// Learner updates so far.
    pub updates: u64,
    /// Env steps the learner had received at its latest report.
    pub learner_env_steps: u64,
    /// Learner updates per second in the latest report.
    pub updates_per_s: f64,
}

impl RunStats {
    /// Stats of a run with `actors` actors.
    pub fn new(actors: usize) -> Self {
        Self {
            actor_steps: vec![0; actors],
            ..Default::default()
        }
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
            MetricKind::Episode | MetricKind::Eval => {
                let Some(slot) = self.actor_steps.get_mut(r.source as usize) else {
                    tracing::warn!(
                        source = r.source,
                        "metrics record from an unknown actor refused"
                    );
                    return None;
                };
                *slot = (*slot).max(r.env_steps);
                let at = self.env_steps();
                let v = f64::from(r.episode_return);
                if kind == MetricKind::Episode {
                    self.episodes.push((at, v));
                } else {
                    self.evals.push((at, v));
                }
            }
            MetricKind::Train => {
                self.updates = r.updates;
                self.learner_env_steps = self.learner_env_steps.max(r.env_steps);
                // NaN means "none": a report at exit with no update since the last one.
                if r.values[0].is_finite() {
                    self.updates_per_s = f64::from(r.values[4]);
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
    /// curves. Rows that do not parse are reported with their line number.
    pub fn from_csv(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let mut stats = RunStats::default();
        for (n, line) in text.lines().enumerate().skip(1) {
            let f: Vec<&str> = line.split(',').collect();
            let bad = || anyhow::anyhow!("{}:{}: not a metrics row: {line}", path.display(), n + 1);
            let num = |i: usize| -> anyhow::Result<f64> {
                f.get(i).and_then(|v| v.parse().ok()).ok_or_else(bad)
            };
            match f.get(1).copied() {
                Some("episode") => stats.episodes.push((num(3)? as u64, num(5)?)),
                Some("eval") => stats.evals.push((num(3)? as u64, num(5)?)),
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
    csv: &mut CsvWriter,
    record: &MetricsSample,
) -> std::io::Result<()> {
    match stats.add(record) {
        Some(kind) => csv.write(kind, record, stats.env_steps()),
        None => Ok(()),
    }
}

/// metrics.csv, appended to as records arrive.
pub struct CsvWriter {
    file: std::io::BufWriter<std::fs::File>,
    started: Instant,
}

impl CsvWriter {
    /// Opens (or continues) `path`, writing the header to a new file.
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        Ok(Self {
            file: cash_proto::process::append_csv(path, CSV_HEADER).map_err(anyhow::Error::msg)?,
            started: Instant::now(),
        })
    }

    /// Appends one accepted record; `env_steps` is the run's total at that moment.
    pub fn write(
        &mut self,
        kind: MetricKind,
        r: &MetricsSample,
        env_steps: u64,
    ) -> std::io::Result<()> {
        let t = self.started.elapsed().as_secs_f64();
        write!(
            self.file,
            "{t:.3},{},{},{env_steps},{},",
            kind.name(),
            r.source,
            r.updates
        )?;
        match kind {
            MetricKind::Episode | MetricKind::Eval => {
                writeln!(
                    self.file,
                    "{},{},,,,,,,",
                    r.episode_return, r.episode_length
                )
            }
            MetricKind::Train => {
                // An empty field where the learner had nothing to report (NaN).
                let v = r.values.map(|x| {
                    if x.is_finite() {
                        x.to_string()
                    } else {
                        String::new()
                    }
                });
                writeln!(
                    self.file,
                    ",,{},{},{},{},{},{},",
                    v[0], v[1], v[2], v[3], v[4], v[5]
                )
            }
        }
    }

    /// Appends a `restart` row: `process` exited with `cause` and is being restarted.
    pub fn write_restart(
        &mut self,
        process: &str,
        cause: &str,
        env_steps: u64,
        updates: u64,
    ) -> std::io::Result<()> {
        let t = self.started.elapsed().as_secs_f64();
        let cause = cause.replace(',', ";");
        writeln!(
            self.file,
            "{t:.3},restart,{process},{env_steps},{updates},,,,,,,,,{cause}"
        )?;
        // A restart is rare and the moment worth keeping: on disk at once.
        self.file.flush()
    }

    /// Pushes buffered rows to the file.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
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
        let mut s = RunStats::new(2);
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
    fn the_learners_exit_report_gives_counts_and_no_losses_and_restarts_are_rows() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("metrics.csv");
        let mut csv = CsvWriter::open(&path).unwrap();
        let mut stats = RunStats::new(1);
        let mut train = record(MetricKind::Train, 0, 900, 0.0);
        train.updates = 500;
        train.values = [0.5, -1.0, 0.1, 0.2, 40.0, 900.0];
        ingest(&mut stats, &mut csv, &train).unwrap();
        csv.write_restart("learner", "signal: 9 (SIGKILL)", 900, 500)
            .unwrap();
        // At exit: every count exact, nothing else to report.
        let mut last = record(MetricKind::Train, 0, 1000, 0.0);
        last.updates = 600;
        last.values = [f32::NAN, f32::NAN, f32::NAN, f32::NAN, f32::NAN, 1000.0];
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
}
