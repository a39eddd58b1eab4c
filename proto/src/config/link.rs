//! `[link]`: which part of a run this host plays, and how its services reach the other hosts.
//!
//! A run on one machine has no `[link]` (role `single`). Across machines, one host is the
//! `learner` host and every other an `actors` host; each runs its own supervisor with the same
//! config except this section. The publish-subscribe services named in `services` (and the
//! wake-up events beside them) cross between hosts through the `cash-link` process, which runs
//! iceoryx2's link (its tunnel over a zenoh session) on every host of the run. Plans and cache
//! queries are request-response, which iceoryx2 0.10's link does not carry (its issue #818): an
//! actors host runs its own planner and cache-server.

use serde::{Deserialize, Serialize};

use super::check;
use crate::services::{METRICS, PARAMS, TRANSITIONS};

/// The part of a run a host plays.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HostRole {
    /// The whole run on this host; no link.
    #[default]
    Single,
    /// The learner (and the supervisor's metrics, checkpoints and run directory of record),
    /// plus `actor.count` actors of its own (0 allowed), their planner and cache-server.
    Learner,
    /// `actor.count` actors with their own planner and cache-server; no learner. It trains
    /// nothing and waits on the learner host's parameters.
    Actors,
}

/// This host's part in a multi-host run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkConfig {
    /// This host's role: `single` (default), `learner` or `actors`.
    pub role: HostRole,
    /// zenoh endpoints this host listens on, e.g. `["tcp/10.0.0.1:7447"]`.
    pub listen: Vec<String>,
    /// zenoh endpoints of other hosts this host connects to, e.g. `["tcp/10.0.0.1:7447"]`.
    pub connect: Vec<String>,
    /// Actor indices (of `0..actor.count`, the actors of the whole run) that this host runs.
    /// Ignored for role `single`, which runs them all; a learner host may run none.
    pub actors: Vec<usize>,
    /// Services that cross hosts: any of `cash/transitions`, `cash/params`, `cash/metrics`
    /// (default: all three).
    pub services: Vec<String>,
    /// Find peers by zenoh's multicast scouting as well as by the endpoints (default off: a
    /// link reaches only the endpoints written here).
    pub multicast_scouting: bool,
    /// Prefix of every zenoh key of this run (empty: `cash-rl/<run.name>`), so that two runs on
    /// one network never exchange samples.
    pub namespace: String,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            role: HostRole::Single,
            listen: Vec::new(),
            connect: Vec::new(),
            actors: Vec::new(),
            services: [TRANSITIONS, PARAMS, METRICS].map(String::from).to_vec(),
            multicast_scouting: false,
            namespace: String::new(),
        }
    }
}

/// The publish-subscribe services a link may carry.
pub const LINKABLE: [&str; 3] = [TRANSITIONS, PARAMS, METRICS];

impl LinkConfig {
    /// Whether this host runs a link at all.
    pub fn enabled(&self) -> bool {
        self.role != HostRole::Single
    }

    /// The actor indices this host runs, of `count` in the run.
    pub fn local_actors(&self, count: usize) -> Vec<usize> {
        match self.role {
            HostRole::Single => (0..count).collect(),
            HostRole::Learner | HostRole::Actors => self.actors.clone(),
        }
    }

    /// The zenoh key prefix of `run_name`'s link.
    pub fn namespace_for(&self, run_name: &str) -> String {
        if self.namespace.is_empty() {
            format!("cash-rl/{run_name}")
        } else {
            self.namespace.clone()
        }
    }

    pub(super) fn validate(&self, actor_count: usize) -> Result<(), (String, String)> {
        let mut seen = vec![false; actor_count];
        for &i in &self.actors {
            check(
                i < actor_count,
                "link.actors",
                &format!(
                    "holds {i}; actor indices run from 0 to actor.count - 1 = {}",
                    actor_count.saturating_sub(1)
                ),
            )?;
            check(!seen[i], "link.actors", &format!("holds {i} twice"))?;
            seen[i] = true;
        }
        check(
            self.role != HostRole::Actors || !self.actors.is_empty(),
            "link.actors",
            "is empty: an actors host runs at least one actor",
        )?;
        for s in &self.services {
            check(
                LINKABLE.contains(&s.as_str()),
                "link.services",
                &format!(
                    "holds {s:?}; a link carries only {} (plans and cache queries are \
                     request-response, which iceoryx2 0.10's link does not tunnel)",
                    LINKABLE.join(", ")
                ),
            )?;
        }
        if !self.enabled() {
            check(
                self.listen.is_empty() && self.connect.is_empty(),
                "link.role",
                "is \"single\" but link.listen or link.connect is set; set role = \"learner\" \
                 or \"actors\"",
            )?;
            return Ok(());
        }
        check(
            !self.listen.is_empty() || !self.connect.is_empty() || self.multicast_scouting,
            "link.listen",
            "and link.connect are both empty: a link needs an endpoint to listen on or to connect to",
        )?;
        for e in self.listen.iter().chain(&self.connect) {
            check(
                endpoint_is_well_formed(e),
                if self.listen.contains(e) {
                    "link.listen"
                } else {
                    "link.connect"
                },
                &format!(
                    "holds {e:?}; an endpoint is <protocol>/<host>:<port>, e.g. tcp/10.0.0.1:7447"
                ),
            )?;
        }
        check(
            !self.namespace.contains(['*', '$', '?', '#']) && !self.namespace.ends_with('/'),
            "link.namespace",
            "must be a zenoh key without wildcards, not ending in '/'",
        )?;
        Ok(())
    }
}

/// `<protocol>/<host>:<port>` with a port that is a number (zenoh checks the rest when the
/// session opens, and `cash-link` reports its error with the endpoint).
fn endpoint_is_well_formed(e: &str) -> bool {
    let Some((proto, address)) = e.split_once('/') else {
        return false;
    };
    let Some((host, port)) = address.rsplit_once(':') else {
        return false;
    };
    !proto.is_empty() && !host.is_empty() && port.parse::<u16>().is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn link(role: HostRole, listen: &[&str], connect: &[&str]) -> LinkConfig {
        LinkConfig {
            role,
            listen: listen.iter().map(|s| s.to_string()).collect(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            actors: if role == HostRole::Actors {
                vec![0]
            } else {
                vec![]
            },
            ..LinkConfig::default()
        }
    }

    #[test]
    fn a_host_with_a_role_needs_a_well_formed_endpoint() {
        assert!(link(HostRole::Single, &[], &[]).validate(2).is_ok());
        assert!(link(HostRole::Learner, &["tcp/10.0.0.1:7447"], &[])
            .validate(2)
            .is_ok());
        assert!(link(HostRole::Actors, &[], &["tcp/[::1]:7447"])
            .validate(2)
            .is_ok());
        let (field, _) = link(HostRole::Actors, &[], &[]).validate(2).unwrap_err();
        assert_eq!(field, "link.listen");
        let (field, message) = link(HostRole::Actors, &[], &["10.0.0.1:7447"])
            .validate(2)
            .unwrap_err();
        assert_eq!(field, "link.connect");
        assert!(message.contains("10.0.0.1:7447"), "{message}");
        let (field, _) = link(HostRole::Learner, &["tcp/10.0.0.1:port"], &[])
            .validate(2)
            .unwrap_err();
        assert_eq!(field, "link.listen");
        let (field, _) = link(HostRole::Single, &["tcp/10.0.0.1:7447"], &[])
            .validate(2)
            .unwrap_err();
        assert_eq!(field, "link.role");
    }

    #[test]
    fn actor_indices_are_of_the_run_and_each_on_one_host() {
        let mut c = link(HostRole::Actors, &[], &["tcp/10.0.0.1:7447"]);
        c.actors = vec![1];
        assert!(c.validate(2).is_ok());
        assert_eq!(c.local_actors(2), vec![1]);
        c.actors = vec![2];
        assert_eq!(c.validate(2).unwrap_err().0, "link.actors");
        c.actors = vec![0, 0];
        assert_eq!(c.validate(2).unwrap_err().0, "link.actors");
        c.actors = vec![];
        assert_eq!(c.validate(2).unwrap_err().0, "link.actors");
        assert_eq!(LinkConfig::default().local_actors(3), vec![0, 1, 2]);
    }

    #[test]
    fn only_publish_subscribe_services_may_cross() {
        let mut c = link(HostRole::Learner, &["tcp/10.0.0.1:7447"], &[]);
        c.services = vec!["cash/plan".into()];
        let (field, message) = c.validate(2).unwrap_err();
        assert_eq!(field, "link.services");
        assert!(message.contains("cash/plan"), "{message}");
    }

    #[test]
    fn the_namespace_defaults_to_the_run_name() {
        let c = LinkConfig::default();
        assert_eq!(c.namespace_for("walker"), "cash-rl/walker");
        let c = LinkConfig {
            namespace: "lab/a".into(),
            ..LinkConfig::default()
        };
        assert_eq!(c.namespace_for("walker"), "lab/a");
    }
}
