//! State shared by every request handler.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::Serialize;

/// What `GET /info` reports about this process.
#[derive(Debug, Clone, Serialize)]
pub struct ServerInfo {
    pub name: &'static str,
    pub version: &'static str,
    /// The tensor backend and what it can use on this machine.
    pub backend: BackendInfo,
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
}

impl ServerState {
    /// A state that is not ready yet: readiness is set once the server can
    /// answer real requests, and cleared when it starts draining.
    pub fn new() -> Self {
        Self {
            inner: Arc::new(Inner {
                info: ServerInfo {
                    name: env!("CARGO_PKG_NAME"),
                    version: env!("CARGO_PKG_VERSION"),
                    backend: BackendInfo::detect(),
                },
                ready: AtomicBool::new(false),
            }),
        }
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
