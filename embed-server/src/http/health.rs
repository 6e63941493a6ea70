//! Liveness, readiness and `/info`.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use serde_json::{Value, json};

use super::{ApiError, ErrorKind};
use crate::ServerState;
use crate::state::ServerInfo;

/// 200 while the process runs: restart it when this fails.
pub async fn live() -> Json<Value> {
    Json(json!({ "status": "live" }))
}

/// 200 once requests can be served, 503 before that and while draining:
/// route traffic elsewhere when this fails.
pub async fn ready(
    State(state): State<ServerState>,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    if state.is_ready() {
        Ok((StatusCode::OK, Json(json!({ "status": "ready" }))))
    } else {
        Err(ApiError::new(
            ErrorKind::Unavailable,
            "not ready: starting up or draining; retry shortly",
        ))
    }
}

pub async fn info(State(state): State<ServerState>) -> Json<ServerInfo> {
    Json(state.info().clone())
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
