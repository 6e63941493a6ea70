//! State shared by every request handler.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::Serialize;

use crate::models::ModelInfo;
use crate::service::EmbeddingService;

/// What `GET /info` reports about this process.
#[derive(Debug, Clone, Serialize)]
pub struct ServerInfo {
    pub name: &'static str,
    pub version: &'static str,
    /// The tensor backend and what it can use on this machine.
    pub backend: BackendInfo,
    /// The loaded model (absent when started without `--model`).
    pub model: Option<LoadedModel>,
}

#[derive(Debug, Clone, Serialize)]
pub struct LoadedModel {
    pub name: String,
    #[serde(flatten)]
    pub info: ModelInfo,
}

#[derive(Debug, Clone, Serialize)]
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
}

impl ServerState {
    /// A state without a model, not ready yet: readiness is set once the
    /// server can answer real requests, and cleared when it starts draining.
    pub fn new() -> Self {
        Self::with_service(None)
    }

    /// A state serving `service`'s model.
    pub fn with_service(service: Option<Arc<EmbeddingService>>) -> Self {
        let model = service.as_ref().map(|s| LoadedModel {
            name: s.model_name().to_string(),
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
            }),
        }
    }

    pub fn service(&self) -> Option<&Arc<EmbeddingService>> {
        self.inner.service.as_ref()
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
