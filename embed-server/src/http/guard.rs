//! Middleware on every route: the API key check and request metrics.

use std::time::Instant;

use axum::extract::{Request, State};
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
        .and_then(bearer_token);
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

/// The token of an `Authorization: Bearer TOKEN` value; the scheme is
/// case-insensitive (RFC 9110 §11.1).
fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.trim().split_once(char::is_whitespace)?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

/// Compares without an early exit, so timing does not leak the key.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The routes metrics are labelled with; anything else is `unmatched`.
pub(crate) const ROUTES: [&str; 8] = [
    "/v1/embed",
    "/v1/embeddings",
    "/v1/models",
    "/health/live",
    "/health/ready",
    "/info",
    "/metrics",
    super::OPENAPI_PATH,
];

fn route_label(path: &str) -> &'static str {
    if path == "/docs" || path.starts_with("/docs/") {
        return "/docs";
    }
    ROUTES
        .into_iter()
        .find(|r| *r == path)
        .unwrap_or("unmatched")
}

/// The status recorded for a request whose client hung up before the
/// answer (nginx's "client closed request").
pub const CLIENT_CLOSED: u16 = 499;

/// One request being counted; dropped unfinished, it counts as
/// [`CLIENT_CLOSED`].
struct Counted {
    state: ServerState,
    route: &'static str,
    started: Instant,
    finished: bool,
}

impl Counted {
    fn finish(mut self, status: axum::http::StatusCode) {
        self.finished = true;
        let metrics = self.state.metrics();
        metrics.record_request(self.route, status.as_u16(), self.started.elapsed());
        if let Some(kind) = ErrorKind::from_status(status) {
            metrics.record_failure(kind.name());
        }
    }
}

impl Drop for Counted {
    fn drop(&mut self) {
        if !self.finished {
            let metrics = self.state.metrics();
            metrics.record_request(self.route, CLIENT_CLOSED, self.started.elapsed());
            metrics.record_failure("client_closed");
        }
    }
}

/// Counts every request by route and status (401s, unknown routes and
/// hung-up clients included), failures by error type, and observes its
/// duration. The outermost layer.
pub async fn record(State(state): State<ServerState>, request: Request, next: Next) -> Response {
    let counted = Counted {
        route: route_label(request.uri().path()),
        state,
        started: Instant::now(),
        finished: false,
    };
    let response = next.run(request).await;
    counted.finish(response.status());
    response
}

/// Longest request target accepted (414 beyond).
pub const MAX_URI_BYTES: usize = 8 << 10;
/// Most header fields, and their total size, accepted (431 beyond).
pub const MAX_HEADERS: usize = 100;
pub const MAX_HEADER_BYTES: usize = 64 << 10;

/// Refuses over-long targets and header sections with the envelope (hyper's
/// own, much higher, limits answer with an empty body).
pub async fn head_limits(request: Request, next: Next) -> Response {
    let uri_len = request
        .uri()
        .path_and_query()
        .map_or(0, |p| p.as_str().len());
    if uri_len > MAX_URI_BYTES {
        return ApiError::new(
            ErrorKind::UriTooLong,
            format!("the request target is {uri_len} bytes; at most {MAX_URI_BYTES}"),
        )
        .into_response();
    }
    let headers = request.headers();
    let bytes: usize = headers
        .iter()
        .map(|(k, v)| k.as_str().len() + v.len() + 4)
        .sum();
    if headers.len() > MAX_HEADERS || bytes > MAX_HEADER_BYTES {
        return ApiError::new(
            ErrorKind::HeadersTooLarge,
            format!(
                "{} header fields, {bytes} bytes; at most {MAX_HEADERS} fields and {MAX_HEADER_BYTES} bytes",
                headers.len()
            ),
        )
        .into_response();
    }
    next.run(request).await
}

/// Gives error responses made without a body (axum's 405, a bare status
/// from a library layer) the JSON envelope.
pub async fn envelope_bare_errors(request: Request, next: Next) -> Response {
    let method = request.method().clone();
    let path = request.uri().path().to_string();
    let response = next.run(request).await;
    let status = response.status();
    let bare = !response.headers().contains_key(header::CONTENT_TYPE);
    if !(status.is_client_error() || status.is_server_error()) || !bare {
        return response;
    }
    let Some(kind) = ErrorKind::from_status(status) else {
        return response;
    };
    let message = match kind {
        ErrorKind::MethodNotAllowed => {
            format!("{method} is not allowed on {path}; see /docs for each route's method")
        }
        _ => status
            .canonical_reason()
            .unwrap_or("request failed")
            .to_string(),
    };
    let mut enveloped = ApiError::new(kind, message).into_response();
    // Keep what the original said (`Allow` for a 405), not its body's length.
    for (name, value) in response.headers() {
        if name != header::CONTENT_LENGTH {
            enveloped.headers_mut().entry(name).or_insert(value.clone());
        }
    }
    enveloped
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

    #[test]
    fn the_bearer_scheme_is_case_insensitive() {
        assert_eq!(bearer_token("Bearer abc"), Some("abc"));
        assert_eq!(bearer_token("bearer abc"), Some("abc"));
        assert_eq!(bearer_token("BEARER   abc "), Some("abc"));
        assert_eq!(bearer_token("Basic abc"), None);
        assert_eq!(bearer_token("Bearer"), None);
    }

    #[test]
    fn routes_are_labelled_and_the_rest_is_unmatched() {
        assert_eq!(route_label("/v1/embed"), "/v1/embed");
        assert_eq!(route_label("/docs/index.html"), "/docs");
        assert_eq!(route_label("/v1/embed/extra"), "unmatched");
    }
}
