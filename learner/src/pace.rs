//! The update-to-data ratio as arithmetic on step counts, apart from the services so that it can
//! be tested alone. Counts of the actors are env steps; the ratio is per transition (one agent
//! step, `env.action_repeat` env steps), as TD-MPC counts it.

use cash_proto::RunConfig;

/// How fast the learner lets the actors go.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Pace {
    /// Env steps of random actions before the first update.
    seed: u64,
    /// Env steps per transition.
    repeat: u64,
    /// Updates per transition after the seed phase.
    updates_per_transition: f64,
    /// Updates between publications.
    publish_every: u64,
    /// Transitions one update samples.
    batch_size: usize,
}

impl Pace {
    pub(crate) fn new(config: &RunConfig) -> Self {
        Self {
            seed: config.actor.seed_steps,
            repeat: u64::from(config.env.action_repeat),
            updates_per_transition: config.learner.updates_per_transition,
            publish_every: config.learner.publish_every,
            batch_size: config.learner.batch_size,
        }
    }

    /// Whether one more update (after `updates`) keeps the ratio, given the env steps received
    /// and the transitions in the replay.
    pub(crate) fn may_update(&self, updates: u64, received: u64, replay_len: usize) -> bool {
        let after_seed = received.saturating_sub(self.seed) / self.repeat;
        replay_len >= self.batch_size
            && received >= self.seed
            && (updates as f64) < self.updates_per_transition * after_seed as f64
    }

    /// Env steps the actors together may take before the next publication: enough for
    /// `publish_every` more updates, and enough to fill the replay to one batch.
    pub(crate) fn budget(&self, updates: u64, received: u64, replay_len: usize) -> u64 {
        let transitions_for = |u: u64| (u as f64 / self.updates_per_transition).ceil() as u64;
        let per_publication = transitions_for(self.publish_every) * self.repeat;
        let for_updates = self.seed + transitions_for(updates + self.publish_every) * self.repeat;
        let for_replay = received
            + self.batch_size.saturating_sub(replay_len) as u64 * self.repeat
            + per_publication;
        for_updates.max(for_replay).max(self.seed)
    }

    /// Transitions that a jump of an actor's counter by `advanced` env steps stands for.
    pub(crate) fn transitions_in(&self, advanced: u64) -> u64 {
        advanced / self.repeat
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn walker() -> Pace {
        // The walker-walk run's settings: action repeat 2, 0.5 updates per transition.
        Pace {
            seed: 5000,
            repeat: 2,
            updates_per_transition: 0.5,
            publish_every: 50,
            batch_size: 256,
        }
    }

    #[test]
    fn the_ratio_counts_transitions_not_env_steps() {
        let pace = walker();
        let full = 1_000_000;
        assert!(!pace.may_update(0, 4998, full), "still in the seed phase");
        // 2 000 env steps after the seed phase are 1 000 transitions: 500 updates.
        assert!(pace.may_update(499, 7000, full));
        assert!(!pace.may_update(500, 7000, full));
        assert!(!pace.may_update(0, 7000, 255), "replay below one batch");
    }

    #[test]
    fn the_budget_grants_exactly_the_steps_of_the_next_publication() {
        let pace = walker();
        let full = 1_000_000;
        for updates in [0, 50, 1000, 12_345] {
            let received = pace.seed + updates * 4;
            let budget = pace.budget(updates, received, full);
            let next = updates + pace.publish_every;
            assert!(pace.may_update(next - 1, budget, full), "{updates}");
            assert!(
                !pace.may_update(next, budget, full),
                "{updates}: no more than that"
            );
        }
        // Below one batch the budget also covers what the replay lacks, in env steps.
        assert_eq!(
            pace.budget(0, 0, 0),
            5000 + 100 * 2,
            "the seed phase and 50 updates"
        );
        assert_eq!(pace.budget(0, 5000, 0), 5000 + 256 * 2 + 100 * 2);
        assert_eq!(pace.transitions_in(32), 16);
    }
}
