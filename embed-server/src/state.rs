//! State shared by every request handler.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::Serialize;
use utoipa::ToSchema;

use crate::metrics::Metrics;
use crate::models::ModelInfo;
use crate::service::EmbeddingService;

/// What `GET /info` reports about this process.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ServerInfo {
    pub name: &'static str,
    pub version: &'static str,
    /// The tensor backend and what it can use on this machine.
    pub backend: BackendInfo,
    /// The loaded model (absent when started without `--model`).
    pub model: Option<LoadedModel>,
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
