//! The HTTP layer: routes and the JSON error envelope.

mod embed;
mod error;
mod health;

pub use error::{ApiError, ErrorKind};

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post};

use crate::ServerState;

/// Largest request body accepted (images are base64 inside JSON).
pub const MAX_BODY_BYTES: usize = 64 << 20;

/// All routes of the server.
pub fn router(state: ServerState) -> Router {
    Router::new()
        .route("/health/live", get(health::live))
        .route("/health/ready", get(health::ready))
        .route("/info", get(health::info))
        .route("/v1/embed", post(embed::embed))
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .fallback(|uri: axum::http::Uri| async move {
            ApiError::new(
                ErrorKind::NotFound,
                format!("no route for {uri}; see GET /info"),
            )
        })
        .with_state(state)
}
