//! The run's progress as the supervisor shows it: a bar on a terminal, and otherwise a line every
//! 10 s whatever the processes report (a log file, a CI job, `nohup`), both with the same fields:
//! env steps, env steps/s, the learner's updates and rate, the latest returns, and the ETA.

use std::collections::VecDeque;
use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

use crate::metrics::RunStats;

/// Seconds between two progress lines without a terminal.
const LINE_EVERY: Duration = Duration::from_secs(10);
/// The env step rate is measured over this much of the recent run.
const RATE_WINDOW: Duration = Duration::from_secs(120);

/// Env steps per second over the recent run, from the counts seen at successive moments.
#[derive(Debug, Default)]
pub struct StepRate {
    seen: VecDeque<(Instant, u64)>,
}

impl StepRate {
    /// Takes the run's count `steps` at `now`; the rate over the last [`RATE_WINDOW`] (`None`
    /// until some time has passed). A count of 0 is no report yet: a resumed run's first report
    /// is its whole count so far, which a window from 0 would take for one interval's steps.
    pub fn observe(&mut self, now: Instant, steps: u64) -> Option<f64> {
        if steps == 0 {
            return None;
        }
        self.seen.push_back((now, steps));
        // Keep one sample at or beyond the window's start, so the window is always spanned.
        while self
            .seen
            .get(1)
            .is_some_and(|&(t, _)| now.duration_since(t) >= RATE_WINDOW)
        {
            self.seen.pop_front();
        }
        let &(t0, s0) = self.seen.front()?;
        let dt = now.duration_since(t0).as_secs_f64();
        (dt >= 1.0).then(|| steps.saturating_sub(s0) as f64 / dt)
    }
}

/// `h:mm:ss` of `seconds`.
fn clock(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// The fields of a progress line after the step count.
pub fn fields(stats: &RunStats, total: u64, rate: Option<f64>) -> String {
    let recent = stats
        .recent_return(10)
        .map_or("-".into(), |r| format!("{r:.1}"));
    let eval = stats
        .evals
        .last()
        .map_or("-".into(), |e| format!("{:.1}", e.1));
    let left = total.saturating_sub(stats.env_steps());
    let (rate, eta) = match rate {
        Some(r) if r > 0.0 => (format!("{r:.1}"), clock(left as f64 / r)),
        Some(_) if left == 0 => ("0.0".into(), clock(0.0)),
        _ => ("-".into(), "-".into()),
    };
    format!(
        "{rate} env steps/s | return {recent} | eval {eval} | {} updates, {:.0} upd/s | ETA {eta}",
        stats.updates, stats.updates_per_s
    )
}

/// What the supervisor shows while a run goes.
pub struct Progress {
    bar: Option<ProgressBar>,
    total: u64,
    rate: StepRate,
    last_rate: Option<f64>,
    last_line: Instant,
}

impl Progress {
    /// Progress of a run of `total` env steps: a bar if stderr is a terminal.
    pub fn new(total: u64) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::new(total);
            bar.set_style(
                ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:30.cyan/blue}] {human_pos}/{human_len} env steps | {msg}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            bar
        });
        Self {
            bar,
            total,
            rate: StepRate::default(),
            last_rate: None,
            last_line: Instant::now(),
        }
    }

    fn line(&self, stats: &RunStats) -> String {
        format!(
            "{}/{} env steps | {}",
            stats.env_steps(),
            self.total,
            fields(stats, self.total, self.last_rate)
        )
    }

    /// A record arrived: the bar follows at once.
    pub fn update(&mut self, stats: &RunStats) {
        if let Some(bar) = &self.bar {
            bar.set_position(stats.env_steps().min(self.total));
            bar.set_message(fields(stats, self.total, self.last_rate));
        }
    }

    /// The supervisor's clock: the rate is measured, and without a terminal a line is printed
    /// every [`LINE_EVERY`].
    pub fn tick(&mut self, stats: &RunStats) {
        let now = Instant::now();
        if now.duration_since(self.last_line) < LINE_EVERY {
            return;
        }
        self.last_line = now;
        self.last_rate = self.rate.observe(now, stats.env_steps());
        match &self.bar {
            Some(bar) => bar.set_message(fields(stats, self.total, self.last_rate)),
            None => eprintln!("{}", self.line(stats)),
        }
    }

    /// A line of its own (above the bar on a terminal).
    pub fn println(&self, line: String) {
        match &self.bar {
            Some(bar) => bar.println(line),
            None => eprintln!("{line}"),
        }
    }

    /// The run ended (or stopped): the last figures stay on screen.
    pub fn finish(&self, stats: &RunStats) {
        match &self.bar {
            Some(bar) => {
                // `abandon` keeps the position (`finish` would jump to 100 % on a stopped run).
                bar.set_position(stats.env_steps().min(self.total));
                bar.abandon_with_message(fields(stats, self.total, self.last_rate));
            }
            None => eprintln!("{}", self.line(stats)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rate_spans_the_recent_window_and_the_eta_follows_from_it() {
        let t0 = Instant::now();
        let mut rate = StepRate::default();
        assert_eq!(rate.observe(t0, 10), None, "no time has passed");
        let at = |s: u64| t0 + Duration::from_secs(s);
        assert_eq!(rate.observe(at(10), 110), Some(10.0));
        // A slower minute after a fast one: the rate follows the recent window, not the start.
        rate.observe(at(120), 1_200);
        let recent = rate.observe(at(240), 1_800).unwrap();
        assert!((recent - 600.0 / 120.0).abs() < 1e-9, "{recent}");

        let mut stats = RunStats::new(1, cash_proto::config::Algorithm::Sac);
        stats.actor_steps[0] = 1_800;
        stats.evals.push((1_000, 250.0));
        stats.updates = 900;
        stats.updates_per_s = 4.2;
        let line = fields(&stats, 10_800, Some(5.0));
        assert_eq!(
            line,
            "5.0 env steps/s | return - | eval 250.0 | 900 updates, 4 upd/s | ETA 0:30:00"
        );
        assert!(fields(&stats, 10_800, None).ends_with("ETA -"));
    }

    #[test]
    fn a_resumed_run_s_rate_counts_from_its_first_report_not_from_zero() {
        let t0 = Instant::now();
        let at = |s: u64| t0 + Duration::from_secs(s);
        let mut rate = StepRate::default();
        // The actors have not reported yet, then report the 55 000 steps of the earlier starts.
        assert_eq!(rate.observe(t0, 0), None);
        assert_eq!(rate.observe(at(10), 55_000), None, "one report is no rate");
        assert_eq!(rate.observe(at(20), 55_080), Some(8.0));
    }
}
