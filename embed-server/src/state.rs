//! State shared by every request handler.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::Serialize;
use utoipa::ToSchema;

use crate::metrics::Metrics;
use crate::models::ModelInfo;
use crate::service::EmbeddingService;

/// Largest request body accepted (images are base64 inside JSON).
pub const MAX_BODY_BYTES: usize = 64 << 20;

/// Most items one request may carry.
pub const MAX_ITEMS_PER_REQUEST: usize = 256;

/// What `GET /info` reports about this process.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ServerInfo {
    pub name: &'static str,
    pub version: &'static str,
    /// The tensor backend and what it can use on this machine.
    pub backend: BackendInfo,
    /// The loaded model (absent when started without `--model`).
    pub model: Option<LoadedModel>,
    /// What one request may ask for (absent without a model); clients size
    /// their batches by these.
    pub limits: Option<ServingLimits>,
}

/// The serving limits, as `GET /info` states them.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ServingLimits {
    /// Items in one request.
    pub max_items_per_request: usize,
    /// Items admitted at once over all requests (`--max-queued-items`); a
    /// request with more can never be served (413).
    pub max_queued_items: usize,
    /// Items per forward on the model (`--max-batch-size`).
    pub max_batch_size: usize,
    /// Estimated working memory one batch may use (`--max-batch-memory`);
    /// an item that alone needs more can never be served (413).
    pub max_batch_memory_bytes: usize,
    /// Largest `max_new_tokens` (`--max-new-tokens-limit`).
    pub max_new_tokens: usize,
    /// Time a request may take before 504 (`--request-timeout-secs`).
    pub request_timeout_secs: f64,
    pub max_body_bytes: usize,
    /// Encoded bytes of one image.
    pub max_image_bytes: usize,
    /// Decoded pixels of one image.
    pub max_image_pixels: u64,
}

impl ServingLimits {
    fn of(service: &EmbeddingService) -> Self {
        let limits = &service.limits;
        Self {
            max_items_per_request: MAX_ITEMS_PER_REQUEST.min(limits.max_queued_items),
            max_queued_items: limits.max_queued_items,
            max_batch_size: limits.batch.max_items,
            max_batch_memory_bytes: limits.batch.max_cost,
            max_new_tokens: limits.max_new_tokens,
            request_timeout_secs: limits.request_timeout.as_secs_f64(),
            max_body_bytes: MAX_BODY_BYTES,
            max_image_bytes: limits.image.max_encoded_bytes,
            max_image_pixels: limits.image.max_pixels,
        }
    }
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct LoadedModel {
    pub name: String,
    /// The hub revision it was resolved from (absent for a local folder).
    pub revision: Option<String>,
    #[serde(flatten)]
    pub info: ModelInfo,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct BackendInfo {
    pub name: &'static str,
    pub cuda_available: bool,
    pub avx: bool,
    pub threads: usize,
}

impl BackendInfo {
    pub fn detect() -> Self {
        Self {
            name: "candle",
            cuda_available: candle_core::utils::cuda_is_available(),
            avx: candle_core::utils::with_avx(),
            threads: candle_core::utils::get_num_threads(),
        }
    }
}

/// Cheap to clone: handlers receive it by value.
#[derive(Clone)]
pub struct ServerState {
    inner: Arc<Inner>,
}

struct Inner {
    info: ServerInfo,
    ready: AtomicBool,
    service: Option<Arc<EmbeddingService>>,
    metrics: Arc<Metrics>,
    api_key: Option<String>,
}

impl ServerState {
    /// A state without a model, not ready yet: readiness is set once the
    /// server can answer real requests, and cleared when it starts draining.
    pub fn new() -> Self {
        Self::with_service(None, Arc::default(), None)
    }

    /// A state serving `service`'s model, recording into `metrics` (the
    /// service's too); with `api_key`, protected routes need it as a Bearer
    /// token.
    pub fn with_service(
        service: Option<Arc<EmbeddingService>>,
        metrics: Arc<Metrics>,
        api_key: Option<String>,
    ) -> Self {
        let model = service.as_ref().map(|s| LoadedModel {
            name: s.model_name().to_string(),
            revision: s.revision().map(str::to_string),
            info: s.info().clone(),
        });
        Self {
            inner: Arc::new(Inner {
                info: ServerInfo {
                    name: env!("CARGO_PKG_NAME"),
                    version: env!("CARGO_PKG_VERSION"),
                    backend: BackendInfo::detect(),
                    model,
                    limits: service.as_deref().map(ServingLimits::of),
                },
                ready: AtomicBool::new(false),
                service,
                metrics,
                api_key: api_key.filter(|k| !k.is_empty()),
            }),
        }
    }

    pub fn service(&self) -> Option<&Arc<EmbeddingService>> {
        self.inner.service.as_ref()
    }

    pub fn metrics(&self) -> &Metrics {
        &self.inner.metrics
    }

    pub fn api_key(&self) -> Option<&str> {
        self.inner.api_key.as_deref()
    }

    pub fn info(&self) -> &ServerInfo {
        &self.inner.info
    }

    pub fn is_ready(&self) -> bool {
        self.inner.ready.load(Ordering::Acquire)
    }

    pub fn set_ready(&self, ready: bool) {
        self.inner.ready.store(ready, Ordering::Release);
    }
}

impl Default for ServerState {
    fn default() -> Self {
        Self::new()
    }
}
