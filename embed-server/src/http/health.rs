//! Liveness, readiness, `/info` and `/metrics`.

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use super::{ApiError, ErrorEnvelope, ErrorKind};
use crate::ServerState;
use crate::state::ServerInfo;

#[derive(Debug, Serialize, ToSchema)]
pub struct Status {
    /// `live` or `ready`.
    pub status: &'static str,
}

/// 200 while the process runs: restart it when this fails.
#[utoipa::path(get, path = "/health/live", tag = "health",
    responses((status = 200, description = "The process runs", body = Status)))]
pub async fn live() -> Json<Status> {
    Json(Status { status: "live" })
}

/// 200 once requests can be served, 503 before that and while draining:
/// route traffic elsewhere when this fails.
#[utoipa::path(get, path = "/health/ready", tag = "health", responses(
    (status = 200, description = "Serving", body = Status),
    (status = 503, description = "Starting up or draining", body = ErrorEnvelope)))]
pub async fn ready(
    State(state): State<ServerState>,
) -> Result<(StatusCode, Json<Status>), ApiError> {
    if state.is_ready() {
        Ok((StatusCode::OK, Json(Status { status: "ready" })))
    } else {
        Err(ApiError::new(
            ErrorKind::Unavailable,
            "not ready: starting up or draining; retry shortly",
        ))
    }
}

/// The server, its backend and the loaded model.
#[utoipa::path(get, path = "/info", tag = "health", responses(
    (status = 200, description = "What this server is", body = ServerInfo),
    (status = 401, description = "Missing or wrong API key", body = ErrorEnvelope)),
    security((), ("bearer" = [])))]
pub async fn info(State(state): State<ServerState>) -> Json<ServerInfo> {
    Json(state.info().clone())
}

/// Prometheus metrics (text exposition format).
#[utoipa::path(get, path = "/metrics", tag = "health",
    responses((status = 200, description = "Counters, gauges and histograms", body = String,
        content_type = "text/plain")))]
pub async fn metrics(State(state): State<ServerState>) -> Response {
    let queued = state.service().map_or(0, |s| s.queue_len());
    let mut response = state.metrics().render(queued).into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
    );
    response
}

#[cfg(test)]
mod tests {
    use axum::body::{Body, to_bytes};
    use axum::http::{Request, StatusCode};
    use tower::ServiceExt;

    use crate::{ServerState, http::router};

    async fn get(state: &ServerState, uri: &str) -> (StatusCode, serde_json::Value) {
        let response = router(state.clone())
            .oneshot(Request::get(uri).body(Body::empty()).unwrap())
            .await
            .unwrap();
        let status = response.status();
        let body = to_bytes(response.into_body(), 1 << 20).await.unwrap();
        (status, serde_json::from_slice(&body).unwrap())
    }

    #[tokio::test]
    async fn live_answers_from_an_in_process_router() {
        let (status, body) = get(&ServerState::new(), "/health/live").await;
        assert_eq!(status, StatusCode::OK);
        assert_eq!(body["status"], "live");
    }

    #[tokio::test]
    async fn ready_follows_the_state() {
        let state = ServerState::new();
        let (status, body) = get(&state, "/health/ready").await;
        assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(body["error"]["type"], "unavailable");
        assert_eq!(body["error"]["code"], 503);
        state.set_ready(true);
        assert_eq!(get(&state, "/health/ready").await.0, StatusCode::OK);
    }

    #[tokio::test]
    async fn unknown_routes_get_the_json_envelope() {
        let (status, body) = get(&ServerState::new(), "/v2/nothing").await;
        assert_eq!(status, StatusCode::NOT_FOUND);
        assert!(
            body["error"]["message"]
                .as_str()
                .unwrap()
                .contains("/v2/nothing")
        );
    }
}
