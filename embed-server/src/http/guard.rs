//! Middleware on every route: the API key check and request metrics.

use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::{ApiError, ErrorKind};
use crate::ServerState;

/// Routes anyone may call: probes and scrapers carry no key.
fn is_open(path: &str) -> bool {
    path.starts_with("/health/") || path == "/metrics"
}

/// With `--api-key`, every route but health and metrics needs
/// `Authorization: Bearer KEY`.
pub async fn require_key(
    State(state): State<ServerState>,
    request: Request,
    next: Next,
) -> Response {
    let Some(key) = state.api_key() else {
        return next.run(request).await;
    };
    if is_open(request.uri().path()) {
        return next.run(request).await;
    }
    let given = request
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::trim);
    if given.is_some_and(|g| constant_time_eq(g.as_bytes(), key.as_bytes())) {
        return next.run(request).await;
    }
    let mut response = ApiError::new(
        ErrorKind::Unauthorized,
        "missing or wrong API key: send `Authorization: Bearer <key>`",
    )
    .with_param("Authorization")
    .into_response();
    response.headers_mut().insert(
        header::WWW_AUTHENTICATE,
        axum::http::HeaderValue::from_static("Bearer"),
    );
    response
}

/// Compares without an early exit, so timing does not leak the key.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Counts every request by route and status, failures by error type, and
/// observes its duration.
pub async fn record(State(state): State<ServerState>, request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let started = Instant::now();
    let response = next.run(request).await;
    let status = response.status();
    let metrics = state.metrics();
    metrics.record_request(&route, status.as_u16(), started.elapsed());
    if let Some(kind) = ErrorKind::from_status(status) {
        metrics.record_failure(kind.name());
    }
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_compare_whole() {
        assert!(constant_time_eq(b"secret", b"secret"));
        assert!(!constant_time_eq(b"secret", b"secreT"));
        assert!(!constant_time_eq(b"secret", b"secret2"));
        assert!(is_open("/health/ready") && is_open("/metrics") && !is_open("/v1/embed"));
    }
}
