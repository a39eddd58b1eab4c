//! The cache query service (actors → cache-server → actors) over the run's request-response
//! transport ([`super::rpc`]). Messages: [`crate::messages::CacheQueryHeader`] and its kin.

use std::time::Duration;

use iceoryx2::prelude::Node;

use super::rpc::{Request, RpcClient, RpcServer, RpcSpec};
use super::{Ipc, ServiceError, Sizing, WakeListener};
use crate::messages::{CacheAnswerHeader, CacheQueryHeader, CacheRanked, CacheRefusal};

/// Service name of the cache query service.
pub const CACHE: &str = "cash/cache";
/// Policies an answer's buffer holds before it grows (in powers of two).
const INITIAL_RANKED: usize = 64;

fn spec(sizing: Sizing) -> RpcSpec {
    RpcSpec {
        name: CACHE,
        what: "cache query",
        // The actors, and two tools (a benchmark, the CLI) beside them.
        clients: Sizing::with_restarts(sizing.actors) + 2,
    }
}

/// A query as the cache-server holds it until it answers.
pub type CacheRequest = Request<f64, CacheQueryHeader, CacheRanked, CacheAnswerHeader>;

/// An answer as the client reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct CacheAnswer {
    /// The chosen policy's id (0: the online policy).
    pub chosen: u64,
    /// Runner-up's distance minus the chosen one's.
    pub gap: f64,
    /// Version of the online parameters that ranked.
    pub params_version: u64,
    /// Every ranked policy, closest first.
    pub ranking: Vec<CacheRanked>,
}

/// Actor side.
pub struct CacheClient {
    rpc: RpcClient<f64, CacheQueryHeader, CacheRanked, CacheAnswerHeader>,
    state_dim: usize,
    act_dim: usize,
    max_candidates: usize,
    actor: u32,
}

impl CacheClient {
    /// Opens actor `actor`'s client for queries of up to `max_candidates` candidates.
    pub fn open(
        node: &Node<Ipc>,
        sizing: Sizing,
        actor: u32,
        (state_dim, act_dim, max_candidates): (usize, usize, usize),
    ) -> Result<Self, ServiceError> {
        let len = state_dim + max_candidates * (act_dim + 1);
        Ok(Self {
            rpc: RpcClient::open(node, sizing, spec(sizing), len)?,
            state_dim,
            act_dim,
            max_candidates,
            actor,
        })
    }

    /// Asks which policy ranks the candidates (`K × act_dim`, row-major) as their `estimates`
    /// do, waiting up to `timeout`.
    pub fn query(
        &self,
        state: &[f32],
        candidates: &[f32],
        estimates: &[f64],
        timeout: Duration,
    ) -> Result<CacheAnswer, ServiceError> {
        let k = estimates.len();
        if state.len() != self.state_dim
            || candidates.len() != k * self.act_dim
            || !(2..=self.max_candidates).contains(&k)
        {
            return Err(self.rpc.error(format!(
                "{} state values, {} candidate values, {k} estimates: this client sends states of \
                 {}, 2 to {} candidates of {} values",
                state.len(),
                candidates.len(),
                self.state_dim,
                self.max_candidates,
                self.act_dim
            )));
        }
        // The slice: the state, the candidates, then the estimates.
        let (s, c) = (state.len(), state.len() + candidates.len());
        let element = |i: usize| match i {
            i if i < s => f64::from(state[i]),
            i if i < c => f64::from(candidates[i - s]),
            i => estimates[i - c],
        };
        let header = CacheQueryHeader {
            layout_version: crate::LAYOUT_VERSION,
            state_dim: self.state_dim as u32,
            act_dim: self.act_dim as u32,
            candidates: k as u32,
            actor: self.actor,
        };
        let len = c + estimates.len();
        self.rpc
            .call(header, (len, element), timeout, |header, ranking| {
                if let Some(refusal) = CacheRefusal::from_status(header.status) {
                    return Err(self
                        .rpc
                        .error(format!("the cache-server refused it: {refusal:?}")));
                }
                Ok(CacheAnswer {
                    chosen: header.chosen,
                    gap: header.gap,
                    params_version: header.params_version,
                    ranking: ranking.to_vec(),
                })
            })
    }
}

/// Cache-server side.
pub struct CacheServer {
    rpc: RpcServer<f64, CacheQueryHeader, CacheRanked, CacheAnswerHeader>,
}

impl CacheServer {
    /// Opens the cache-server's server.
    pub fn open(node: &Node<Ipc>, sizing: Sizing) -> Result<Self, ServiceError> {
        Ok(Self {
            rpc: RpcServer::open(node, sizing, spec(sizing), INITIAL_RANKED)?,
        })
    }

    /// Wakes when a client sent a query.
    pub fn ready(&self) -> &WakeListener {
        &self.rpc.ready
    }

    /// Every query waiting now, in arrival order.
    pub fn receive_all(&self) -> Result<Vec<CacheRequest>, ServiceError> {
        self.rpc.receive_all()
    }

    /// Answers `request` with a ranking (chosen id, gap, online parameters version, the
    /// ranking) or refuses it.
    pub fn answer(
        &self,
        request: CacheRequest,
        answer: Result<(u64, f64, u64, &[CacheRanked]), CacheRefusal>,
    ) -> Result<(), ServiceError> {
        let (chosen, gap, params_version, ranking) = match answer {
            Ok(a) => a,
            Err(_) => (0, 0.0, 0, &[][..]),
        };
        let header = CacheAnswerHeader {
            layout_version: crate::LAYOUT_VERSION,
            status: answer.err().map_or(0, |r| r as u32),
            chosen,
            gap,
            params_version,
        };
        self.rpc.answer(request, header, ranking)
    }

    /// Wakes the clients after a round of answers.
    pub fn notify_answered(&self) {
        self.rpc.notify_answered();
    }
}
