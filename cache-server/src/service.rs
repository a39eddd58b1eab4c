//! The `cash-cache-server` process: the run's policy store, the online policy (from the params
//! service), queries from the actors over iceoryx2 (`cash/cache`) and from other tools over HTTP
//! (see [`crate::http`]). One thread sleeps on the iceoryx2 events; the HTTP server runs on its
//! own thread; both share the cache behind a mutex (a query holds it for the few milliseconds
//! of its network evaluations).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use cash_proto::messages::{CacheRanked, CacheRefusal};
use cash_proto::process::ProcessArgs;
use cash_proto::services::{self, CacheRequest, CacheServer, Ipc, ParamsIn, Sizing};
use cash_proto::{RunConfig, RunScope};
use iceoryx2::prelude::*;

use cash::cache::Cache;
use cash::policy::online_kind;
use cash::query::{Checked, QueryError};
use cash::store::{store_dir, Store};

use crate::shared::{lock, lock_current, SharedCache};

/// Longest sleep between checks for a stop signal.
const IDLE_WAKE: Duration = Duration::from_millis(500);

/// Entry point of the `cash-cache-server` binary.
pub fn run_process(args: &ProcessArgs) -> anyhow::Result<()> {
    let (config, scope) = args.load().map_err(anyhow::Error::msg)?;
    let dir = store_dir(&config, &args.run_dir);
    let (store, skipped) = Store::open(&dir)?;
    for s in &skipped {
        tracing::warn!(store = %dir.display(), "{s}");
    }
    let cache = Cache::new(store, online_kind(&config)?, config.cache.clone())
        .map_err(anyhow::Error::msg)?;
    tracing::info!(
        store = %dir.display(),
        policies = cache.store.entries().count(),
        skipped = skipped.len(),
        "policy store open"
    );
    let shared: SharedCache = Arc::new(Mutex::new(cache));
    let http = crate::http::spawn(shared.clone(), &config.cache)?;
    tracing::info!(addr = %http.addr, "HTTP API listening");
    serve_ipc(&config, &scope, &shared)
}

/// Answers the actors' queries and takes new online parameters until a stop signal.
pub fn serve_ipc(config: &RunConfig, scope: &RunScope, shared: &SharedCache) -> anyhow::Result<()> {
    let node = services::node(scope, "cache-server")?;
    let sizing = Sizing {
        actors: config.actor.count,
    };
    let server = CacheServer::open(&node, sizing)?;
    let params = ParamsIn::open(&node, sizing)?;
    let waitset = WaitSetBuilder::new()
        .create::<Ipc>()
        .map_err(|e| anyhow::anyhow!("creating the cache-server's wait set: {e:?}"))?;
    let _query_guard = waitset
        .attach_notification(server.ready().port())
        .map_err(|e| anyhow::anyhow!("attaching the cache query listener: {e:?}"))?;
    let _params_guard = waitset
        .attach_notification(params.ready.port())
        .map_err(|e| anyhow::anyhow!("attaching the params listener: {e:?}"))?;
    let (state_dim, act_dim) = {
        let cache = lock(shared);
        (cache.kind.state_dim(), cache.kind.action_dim())
    };
    tracing::info!(state_dim, act_dim, "cache-server ready");
    while services::sleep_until_woken(&waitset, IDLE_WAKE)? {
        server.ready().clear();
        params.ready.clear();
        {
            let mut cache = lock(shared);
            let cache = &mut *cache;
            match params.latest(|h, p| cache.load_online(h, p))? {
                Some(Ok(())) => {}
                Some(Err(e)) => {
                    tracing::error!(error = %e, "parameters refused; ranking with the previous ones")
                }
                None => {}
            }
        }
        let requests = server.receive_all()?;
        if requests.is_empty() {
            continue;
        }
        let mut cache = lock_current(shared);
        for request in requests {
            answer(&server, &mut cache, config, request)?;
        }
        drop(cache);
        server.notify_answered();
    }
    Ok(())
}

fn answer(
    server: &CacheServer,
    cache: &mut Cache,
    config: &RunConfig,
    request: CacheRequest,
) -> anyhow::Result<()> {
    let header = *request.user_header();
    let payload = request.payload();
    let (state_dim, act_dim) = (cache.kind.state_dim(), cache.kind.action_dim());
    if let Err(e) = header.validate(
        state_dim,
        act_dim,
        config.cache.max_candidates,
        payload.len(),
    ) {
        tracing::warn!(error = %e, actor = header.actor, "cache query refused");
        return Ok(server.answer(request, Err(CacheRefusal::BadHeader))?);
    }
    let k = header.candidates as usize;
    let (state, rest) = payload.split_at(state_dim);
    let (candidates, estimates) = rest.split_at(k * act_dim);
    let state: Vec<f32> = state.iter().map(|&x| x as f32).collect();
    let candidates = candidates.iter().map(|&x| x as f32).collect();
    let checked = Checked::new(
        &cache.kind,
        config.cache.max_candidates,
        &state,
        candidates,
        estimates,
    );
    let answered = checked.and_then(|checked| cache.rank(&checked));
    match answered {
        Ok(a) => {
            let ranking: Vec<CacheRanked> = a
                .ranking
                .iter()
                .map(|r| CacheRanked {
                    id: r.id,
                    distance: r.distance,
                    epsilon: r.epsilon,
                })
                .collect();
            let version = cache.params_version;
            Ok(server.answer(request, Ok((a.chosen, a.gap, version, &ranking)))?)
        }
        Err(e) => {
            tracing::warn!(error = %e, actor = header.actor, "cache query refused");
            let refusal = match &e {
                QueryError::Invalid { field: "state", .. } => CacheRefusal::InvalidState,
                QueryError::Invalid {
                    field: "estimates", ..
                } => CacheRefusal::InvalidEstimates,
                QueryError::Invalid { .. } => CacheRefusal::InvalidCandidates,
                QueryError::Evaluation { .. } => CacheRefusal::Evaluation,
            };
            Ok(server.answer(request, Err(refusal))?)
        }
    }
}
