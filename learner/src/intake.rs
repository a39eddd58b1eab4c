//! Which transitions samples the learner takes, apart from the services so that the rules can be
//! tested alone.
//!
//! Every sample says where the actor's env-step counter stands after it and how many agent steps
//! it spans (its records plus the steps that carry none), so the learner knows where it starts.
//! A sample is taken only if it starts where the learner's count of that actor stands: then no
//! transition is taken twice (an actor resends what the learner has not confirmed, see
//! `TransitionsOut`) and none is skipped over (a sample lost in transport, or in the buffer of a
//! learner that was killed, is resent before the later ones are taken). A gap that no resend
//! fills within [`GAP_PATIENCE`] (the actor itself was restarted, or the replay log was damaged)
//! is taken as lost, counted and logged, so that the run goes on.

use std::time::{Duration, Instant};

/// How long a gap in an actor's stream may wait for the resend that fills it.
pub(crate) const GAP_PATIENCE: Duration = Duration::from_secs(10);

/// The learner's view of one actor's stream.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct StreamPosition {
    /// Env steps of this actor taken so far.
    pub(crate) steps: u64,
    /// Since when a sample past a gap has been waiting, if one is.
    pub(crate) gap_since: Option<Instant>,
}

/// What to do with one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Verdict {
    /// Take it: `lost` env steps before it never arrived (a gap given up on), `overlap` env
    /// steps of it had already been taken from an earlier sender (a restarted actor that
    /// started from an older count).
    Take { lost: u64, overlap: u64 },
    /// Already taken (a resend, or a position report with nothing new): drop it.
    Duplicate,
    /// It starts past a gap: drop it for now, the actor resends it after what is missing.
    Wait,
}

/// Judges a sample spanning env steps `start..end` of an actor at `position`, arriving at `now`;
/// `None` for a sample read back from the replay log, which was taken once and is taken again
/// whatever its gap.
pub(crate) fn judge(
    position: &mut StreamPosition,
    start: u64,
    end: u64,
    now: Option<Instant>,
) -> Verdict {
    let at = position.steps;
    if end < at || (end == at && start < end) {
        return Verdict::Duplicate;
    }
    if let (Some(now), true) = (now, start > at) {
        let since = *position.gap_since.get_or_insert(now);
        if now.duration_since(since) < GAP_PATIENCE {
            return Verdict::Wait;
        }
    }
    position.gap_since = None;
    position.steps = end.max(at);
    Verdict::Take {
        lost: start.saturating_sub(at),
        overlap: at.saturating_sub(start).min(end - start),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stream_is_taken_in_order_and_resends_are_dropped() {
        let now = Some(Instant::now());
        let mut p = StreamPosition::default();
        let take = Verdict::Take {
            lost: 0,
            overlap: 0,
        };
        assert_eq!(judge(&mut p, 0, 64, now), take);
        assert_eq!(judge(&mut p, 64, 128, now), take);
        assert_eq!(judge(&mut p, 0, 64, now), Verdict::Duplicate);
        assert_eq!(judge(&mut p, 64, 128, now), Verdict::Duplicate);
        // A position report (no records) at the learner's count changes nothing.
        assert_eq!(judge(&mut p, 128, 128, now), take);
        assert_eq!(p.steps, 128);
    }

    #[test]
    fn a_sample_past_a_gap_waits_for_the_resend_then_gives_up() {
        let now = Some(Instant::now());
        let mut p = StreamPosition {
            steps: 100,
            gap_since: None,
        };
        assert_eq!(judge(&mut p, 164, 228, now), Verdict::Wait);
        // A position report past the gap waits too: its samples are still to come.
        assert_eq!(judge(&mut p, 228, 228, now), Verdict::Wait);
        assert_eq!(p.steps, 100);
        // The resend arrives in order.
        assert!(matches!(
            judge(&mut p, 100, 164, now),
            Verdict::Take { lost: 0, .. }
        ));
        assert!(matches!(
            judge(&mut p, 164, 228, now),
            Verdict::Take { lost: 0, .. }
        ));
        // A gap nobody fills is taken as lost after the patience.
        let later = now.map(|t| t + GAP_PATIENCE);
        assert_eq!(judge(&mut p, 300, 364, now), Verdict::Wait);
        assert_eq!(
            judge(&mut p, 300, 364, later),
            Verdict::Take {
                lost: 72,
                overlap: 0
            }
        );
        assert_eq!((p.steps, p.gap_since), (364, None));
        // Read back from the log, the same sample is taken at once, with the same loss.
        let mut replayed = StreamPosition {
            steps: 228,
            gap_since: None,
        };
        assert_eq!(
            judge(&mut replayed, 300, 364, None),
            Verdict::Take {
                lost: 72,
                overlap: 0
            }
        );
    }

    #[test]
    fn a_sample_straddling_the_count_is_taken_with_its_overlap_counted() {
        let now = Some(Instant::now());
        let mut p = StreamPosition {
            steps: 100,
            gap_since: None,
        };
        assert_eq!(
            judge(&mut p, 80, 144, now),
            Verdict::Take {
                lost: 0,
                overlap: 20
            }
        );
        assert_eq!(p.steps, 144);
    }
}
