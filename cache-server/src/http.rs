//! The HTTP JSON API for tools outside the run (loopback only unless `cache.http_allow_remote`):
//!
//! - `GET /v1/health` → `{"policies": N, "params_version": V}`
//! - `GET /v1/policies` → every stored entry's metadata
//! - `GET /v1/policies/{id}` → one entry, 404 when unknown
//! - `POST /v1/query` with a [`Query`] → its [`cash::query::Answer`]
//!
//! Every error is JSON `{"error": "..."}` naming what is wrong: 400 for a malformed or invalid
//! query, 404 for an unknown id, 413 for a body over `cache.http_max_body`.

use std::net::SocketAddr;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::json;

use crate::shared::{lock_current, SharedCache};
use crate::CacheConfig;
use cash::query::{Query, QueryError};

/// The running HTTP server.
#[derive(Debug)]
pub struct HttpHandle {
    /// The address it listens on (the port resolved when the config gave 0).
    pub addr: SocketAddr,
}

/// Binds `config.http_addr` now (so that a taken port is an error at start) and serves on a
/// thread of its own.
pub fn spawn(shared: SharedCache, config: &CacheConfig) -> anyhow::Result<HttpHandle> {
    let listener = std::net::TcpListener::bind(&config.http_addr).map_err(|e| {
        anyhow::anyhow!("cache.http_addr = {}: cannot listen: {e}", config.http_addr)
    })?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let app = router(shared, config.http_max_body);
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    std::thread::Builder::new()
        .name("cache-http".into())
        .spawn(move || {
            runtime.block_on(async move {
                match tokio::net::TcpListener::from_std(listener) {
                    Ok(listener) => {
                        if let Err(e) = axum::serve(listener, app).await {
                            tracing::error!(error = %e, "HTTP server stopped");
                        }
                    }
                    Err(e) => tracing::error!(error = %e, "HTTP listener unusable"),
                }
            })
        })?;
    Ok(HttpHandle { addr })
}

/// The API's routes over `shared`, bodies limited to `max_body` bytes.
pub fn router(shared: SharedCache, max_body: usize) -> Router {
    Router::new()
        .route("/v1/health", get(health))
        .route("/v1/policies", get(list))
        .route("/v1/policies/{id}", get(show))
        .route("/v1/query", post(query))
        .layer(DefaultBodyLimit::max(max_body))
        .with_state(shared)
}

fn error(status: StatusCode, message: impl Into<String>) -> Response {
    (status, Json(json!({ "error": message.into() }))).into_response()
}

async fn health(State(shared): State<SharedCache>) -> Response {
    let cache = lock_current(&shared);
    Json(json!({
        "policies": cache.store.entries().count(),
        "params_version": cache.params_version,
    }))
    .into_response()
}

async fn list(State(shared): State<SharedCache>) -> Response {
    let cache = lock_current(&shared);
    let entries: Vec<_> = cache.store.entries().cloned().collect();
    Json(entries).into_response()
}

async fn show(State(shared): State<SharedCache>, Path(id): Path<String>) -> Response {
    let Ok(id) = id.parse::<u64>() else {
        return error(
            StatusCode::BAD_REQUEST,
            format!("policy id {id:?} is not a number"),
        );
    };
    let cache = lock_current(&shared);
    match cache.store.get(id) {
        Ok((entry, _)) => Json(entry.clone()).into_response(),
        Err(e) => error(StatusCode::NOT_FOUND, e.to_string()),
    }
}

async fn query(State(shared): State<SharedCache>, body: Result<Bytes, BytesRejection>) -> Response {
    let body = match body {
        Ok(b) => b,
        Err(rejection) => {
            let status = rejection.status();
            return error(status, format!("request body: {}", rejection.body_text()));
        }
    };
    let query: Query = match serde_json::from_slice(&body) {
        Ok(q) => q,
        Err(e) => return error(StatusCode::BAD_REQUEST, format!("query: {e}")),
    };
    // Evaluating the networks is CPU work: off the reactor thread.
    let answered = tokio::task::spawn_blocking(move || {
        let mut cache = lock_current(&shared);
        cache.query(&query)
    })
    .await;
    match answered {
        Ok(Ok(answer)) => Json(answer).into_response(),
        Ok(Err(e @ QueryError::Invalid { .. })) => error(StatusCode::BAD_REQUEST, e.to_string()),
        Ok(Err(e)) => error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
        Err(e) => error(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("query failed: {e}"),
        ),
    }
}
