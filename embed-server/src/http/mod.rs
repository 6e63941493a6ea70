//! The HTTP layer: routes, middleware, the JSON error envelope and the
//! OpenAPI document generated from the handlers.

mod embed;
mod error;
mod guard;
mod health;
mod openai;
mod options;
mod output;

pub use embed::{EmbedData, EmbedResponse};
pub use error::{ApiError, EmbeddingErrors, ErrorEnvelope, ErrorKind};
pub use guard::{CLIENT_CLOSED, MAX_HEADER_BYTES, MAX_HEADERS, MAX_URI_BYTES};
pub use options::{DEFAULT_LAYER, PoolingOptions, WithOptions};
pub use output::BodyTimedOut;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::middleware::{from_fn, from_fn_with_state};
use axum::routing::{get, post};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};
use utoipa_swagger_ui::SwaggerUi;

use crate::ServerState;
use crate::state::MAX_BODY_BYTES;

/// Where the OpenAPI document is served (and what `/docs` reads).
pub const OPENAPI_PATH: &str = "/api-doc/openapi.json";

#[derive(OpenApi)]
#[openapi(
    info(
        title = "embed-server",
        description = "Batched promptable embeddings: hidden states of the requested layer, positions and pooling for image+prompt pairs."
    ),
    paths(
        embed::embed,
        openai::embeddings,
        openai::models,
        health::live,
        health::ready,
        health::info,
        health::metrics
    ),
    modifiers(&BearerAuth),
    tags(
        (name = "embeddings", description = "The native API"),
        (name = "openai", description = "OpenAI/vLLM-compatible API"),
        (name = "health", description = "Probes, server information and metrics")
    )
)]
pub struct ApiDoc;

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// The OpenAPI document as committed at `openapi/openapi.json`.
pub fn openapi_json() -> String {
    let mut json = ApiDoc::openapi()
        .to_pretty_json()
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    json.push('\n');
    json
}

/// All routes of the server.
pub fn router(state: ServerState) -> Router {
    Router::new()
        .route("/v1/embed", post(embed::embed))
        .route("/v1/embeddings", post(openai::embeddings))
        .route("/v1/models", get(openai::models))
        .route("/health/live", get(health::live))
        .route("/health/ready", get(health::ready))
        .route("/info", get(health::info))
        .route("/metrics", get(health::metrics))
        .merge(SwaggerUi::new("/docs").url(OPENAPI_PATH, ApiDoc::openapi()))
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .fallback(|uri: axum::http::Uri| async move {
            ApiError::new(
                ErrorKind::NotFound,
                format!("no route for {uri}; see GET /info and /docs"),
            )
        })
        .layer(from_fn_with_state(state.clone(), guard::require_key))
        .layer(from_fn(guard::envelope_bare_errors))
        .layer(from_fn(guard::head_limits))
        .layer(from_fn_with_state(state.clone(), guard::record))
        .with_state(state)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The committed document is what the code generates; regenerate with
    /// `cargo run -p embed-server -- --openapi > openapi/openapi.json`.
    #[test]
    fn committed_openapi_matches_the_code() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../openapi/openapi.json");
        let committed = std::fs::read_to_string(path).unwrap_or_default();
        assert!(
            committed == openapi_json(),
            "openapi/openapi.json is stale: run `cargo run -p embed-server -- --openapi > openapi/openapi.json`"
        );
    }

    #[test]
    fn every_route_is_documented() {
        let doc = ApiDoc::openapi();
        // Every route metrics are labelled with, but the document itself.
        for path in guard::ROUTES.into_iter().filter(|r| *r != OPENAPI_PATH) {
            assert!(doc.paths.paths.contains_key(path), "{path} is undocumented");
        }
    }
}
