//! The HTTP layer: routes and the JSON error envelope.

mod error;
mod health;

pub use error::{ApiError, ErrorKind};

use axum::Router;
use axum::routing::get;

use crate::ServerState;

/// All routes of the server.
pub fn router(state: ServerState) -> Router {
    Router::new()
        .route("/health/live", get(health::live))
        .route("/health/ready", get(health::ready))
        .route("/info", get(health::info))
        .fallback(|uri: axum::http::Uri| async move {
            ApiError::new(
                ErrorKind::NotFound,
                format!("no route for {uri}; see GET /info"),
            )
        })
        .with_state(state)
}
