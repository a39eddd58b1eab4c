//! The cache query: at a state, K candidate actions and their rollout estimates Q̂(s, a_k) → every
//! cached policy (the online one included) ranked by the Kendall tau distance between its
//! Q_c(s, ·) and Q̂ over the candidates.
//!
//! Ranking: ascending distance; on equal distances the online policy comes first (a cache that
//! adds nothing never displaces it), then the lower ε, then the lower id. ε_c is the mean
//! |Q̂ − Q_c| over the candidates (DESIGN.md's error of the corrected Lemma 3); the gap is the
//! runner-up's distance minus the chosen one's.

use serde::{Deserialize, Serialize};

use crate::kendall::{self, MergeScratch};
use crate::policy::{CachedPolicy, NetworkKind};

/// Id of the online policy in every answer.
pub const ONLINE_ID: u64 = 0;

/// A query, as the HTTP API and the CLI take it (the iceoryx2 service carries the same fields
/// in a fixed-size message).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Query {
    /// The state (an observation; for a tabular policy, one value: the state index).
    pub state: Vec<f32>,
    /// The K candidate actions, each of the action length (tabular: one action index).
    pub candidates: Vec<Vec<f32>>,
    /// Q̂(s, a_k) for each candidate, from the rollouts.
    pub estimates: Vec<f64>,
}

/// One policy's place in the ranking.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ranked {
    /// Its store id (0: the online policy).
    pub id: u64,
    /// Its name.
    pub name: String,
    /// Kendall tau distance to the estimates (discordant pairs, ties weighted).
    pub distance: f64,
    /// Mean |Q̂ − Q_c| over the candidates.
    pub epsilon: f64,
}

/// The answer to a query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Answer {
    /// Every policy, closest first.
    pub ranking: Vec<Ranked>,
    /// The closest policy's id.
    pub chosen: u64,
    /// Runner-up's distance minus the chosen one's (0 when only one policy ranks).
    pub gap: f64,
    /// Whether the online policy ranked: false until its first parameters arrived (its Q would
    /// be an untrained network's); `chosen` is then the best stored policy, or the online one
    /// when nothing ranked.
    pub online_ranked: bool,
}

/// What is wrong with a query; every message names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QueryError {
    /// A field has the wrong shape, value or size.
    #[error("{field}: {message}")]
    Invalid {
        /// The offending field.
        field: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// A network failed to evaluate (a bug or corrupt parameters; logged by the server).
    #[error("policy {id}: evaluation failed: {message}")]
    Evaluation {
        /// The policy.
        id: u64,
        /// The error.
        message: String,
    },
}

fn invalid(field: &'static str, message: impl Into<String>) -> QueryError {
    QueryError::Invalid {
        field,
        message: message.into(),
    }
}

/// A query checked against the policies' shapes: state, flat candidates `[k, action_dim]`.
#[derive(Debug)]
pub struct Checked<'a> {
    state: &'a [f32],
    candidates: Vec<f32>,
    k: usize,
    estimates: &'a [f64],
}

impl Query {
    /// Checks the query against the network kind every ranked policy shares and the limit on
    /// candidates: lengths, finiteness, and for tables, indices in range.
    pub fn check(
        &self,
        kind: &NetworkKind,
        max_candidates: usize,
    ) -> Result<Checked<'_>, QueryError> {
        let action_dim = kind.action_dim();
        let mut candidates = Vec::with_capacity(self.candidates.len() * action_dim);
        for (i, c) in self.candidates.iter().enumerate() {
            if c.len() != action_dim {
                return Err(invalid(
                    "candidates",
                    format!(
                        "candidate {i} has {} values, actions have {action_dim}",
                        c.len()
                    ),
                ));
            }
            candidates.extend_from_slice(c);
        }
        Checked::new(
            kind,
            max_candidates,
            &self.state,
            candidates,
            &self.estimates,
        )
    }
}

impl<'a> Checked<'a> {
    /// Checks a query given flat — `candidates` row-major `[K, action_dim]`, as the iceoryx2
    /// service carries it — against the network kind and the limit on candidates.
    pub fn new(
        kind: &NetworkKind,
        max_candidates: usize,
        state: &'a [f32],
        candidates: Vec<f32>,
        estimates: &'a [f64],
    ) -> Result<Self, QueryError> {
        let (state_dim, action_dim) = (kind.state_dim(), kind.action_dim());
        let k = candidates.len() / action_dim;
        if k < 2 {
            return Err(invalid(
                "candidates",
                format!("{k} given; ranking needs at least 2"),
            ));
        }
        if k > max_candidates {
            return Err(invalid(
                "candidates",
                format!("{k} given; at most {max_candidates} (cache.max_candidates)"),
            ));
        }
        if estimates.len() != k {
            return Err(invalid(
                "estimates",
                format!("{} given for {k} candidates", estimates.len()),
            ));
        }
        finite("estimates", "", estimates.iter().copied())?;
        if state.len() != state_dim {
            return Err(invalid(
                "state",
                format!("{} values, the policies take {state_dim}", state.len()),
            ));
        }
        finite("state", "", state.iter().map(|&x| f64::from(x)))?;
        for (i, c) in candidates.chunks_exact(action_dim).enumerate() {
            let at = format!("candidate {i}: ");
            finite("candidates", &at, c.iter().map(|&x| f64::from(x)))?;
        }
        match kind {
            NetworkKind::Tabular { states, actions } => {
                index_in("state", state[0], *states)?;
                for &a in &candidates {
                    index_in("candidates", a, *actions)?;
                }
            }
            NetworkKind::Tdmpc { .. } => {
                within("state", "", state, STATE_BOUND)?;
                for (i, c) in candidates.chunks_exact(action_dim).enumerate() {
                    within("candidates", &format!("candidate {i}: "), c, ACTION_BOUND)?;
                }
            }
        }
        Ok(Self {
            state,
            candidates,
            k,
            estimates,
        })
    }
}

/// Candidate actions of a TD-MPC policy are in the networks' units: π and the planner emit
/// [-1, 1], and a Q outside that box was never trained (its ε would mean nothing).
pub const ACTION_BOUND: f32 = 1.0;
/// States beyond this magnitude are refused: no task we ship comes near it (MuJoCo resets a
/// simulation past 1e10), and a Q of such a state is noise.
pub const STATE_BOUND: f32 = 1e6;

fn within(field: &'static str, prefix: &str, values: &[f32], bound: f32) -> Result<(), QueryError> {
    match values.iter().position(|x| x.abs() > bound) {
        Some(i) => Err(invalid(
            field,
            format!(
                "{prefix}value {} at {i} lies outside [-{bound}, {bound}]",
                values[i]
            ),
        )),
        None => Ok(()),
    }
}

fn finite(
    field: &'static str,
    prefix: &str,
    values: impl Iterator<Item = f64>,
) -> Result<(), QueryError> {
    for (i, x) in values.enumerate() {
        if !x.is_finite() {
            return Err(invalid(
                field,
                format!("{prefix}value {x} at {i} is not finite"),
            ));
        }
    }
    Ok(())
}

fn index_in(field: &'static str, x: f32, n: usize) -> Result<(), QueryError> {
    if x.fract() != 0.0 || x < 0.0 || x >= n as f32 {
        return Err(invalid(field, format!("{x} is not an index below {n}")));
    }
    Ok(())
}

/// How a query ranks: `cache.tie_penalty` and `cache.q_pessimism`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RankSettings {
    /// Penalty of a pair tied in exactly one ranking.
    pub tie_penalty: f64,
    /// β: each policy's Q is its ensemble's mean less β standard deviations of its members.
    pub q_pessimism: f64,
}

impl RankSettings {
    /// The settings of a cache config.
    pub fn of(config: &cash_proto::config::CacheConfig) -> Self {
        Self {
            tie_penalty: config.tie_penalty,
            q_pessimism: config.q_pessimism,
        }
    }
}

/// Ranks `policies` (id, name, network; the online one with [`ONLINE_ID`]) for a checked query.
pub fn rank<'p>(
    policies: impl IntoIterator<Item = (u64, &'p str, &'p CachedPolicy)>,
    query: &Checked<'_>,
    settings: RankSettings,
    scratch: &mut MergeScratch,
) -> Result<Answer, QueryError> {
    let mut ranking = Vec::new();
    let mut values = Vec::with_capacity(query.k);
    for (id, name, policy) in policies {
        values.clear();
        policy
            .q_values(
                query.state,
                &query.candidates,
                query.k,
                settings.q_pessimism,
                &mut values,
            )
            .map_err(|e| QueryError::Evaluation {
                id,
                message: e.to_string(),
            })?;
        let pairs = kendall::pairs(&values, query.estimates, scratch);
        let epsilon = values
            .iter()
            .zip(query.estimates)
            .map(|(q, e)| (q - e).abs())
            .sum::<f64>()
            / query.k as f64;
        ranking.push(Ranked {
            id,
            name: name.to_owned(),
            distance: pairs.distance(settings.tie_penalty),
            epsilon,
        });
    }
    ranking.sort_by(|a, b| {
        a.distance
            .total_cmp(&b.distance)
            .then((b.id == ONLINE_ID).cmp(&(a.id == ONLINE_ID)))
            .then(a.epsilon.total_cmp(&b.epsilon))
            .then(a.id.cmp(&b.id))
    });
    let chosen = ranking.first().map_or(ONLINE_ID, |r| r.id);
    let gap = match ranking.as_slice() {
        [first, second, ..] => second.distance - first.distance,
        _ => 0.0,
    };
    let online_ranked = ranking.iter().any(|r| r.id == ONLINE_ID);
    Ok(Answer {
        ranking,
        chosen,
        gap,
        online_ranked,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tdmpc_queries_out_of_bounds_are_refused_by_field() {
        let kind = NetworkKind::Tdmpc {
            obs_dim: 2,
            act_dim: 1,
            config: Box::default(),
        };
        let check = |state: &[f32], candidates: Vec<f32>| match Checked::new(
            &kind,
            8,
            state,
            candidates,
            &[1.0, 2.0, 3.0],
        ) {
            Ok(_) => "ok".to_owned(),
            Err(QueryError::Invalid { field, message }) => format!("{field}: {message}"),
            Err(e) => panic!("{e:?}"),
        };
        assert_eq!(check(&[0.5, -3.0], vec![-1.0, 0.0, 1.0]), "ok");
        for bad in [5.0, -7.0, 2e38] {
            let got = check(&[0.5, -3.0], vec![0.0, bad, 0.5]);
            assert!(
                got.starts_with("candidates: candidate 1: value")
                    && got.contains("outside [-1, 1]"),
                "{got}"
            );
        }
        let got = check(&[0.5, 3e7], vec![0.0, 0.1, 0.5]);
        assert!(
            got.starts_with("state: value 30000000 at 1 lies outside"),
            "{got}"
        );
    }
}
