//! embed-server: keeps one vision-language model loaded and turns
//! image+prompt pairs into embeddings from the layer, positions and pooling a
//! caller asks for.
//!
//! Layout follows text-embeddings-inference: `http` (routes, the JSON error
//! envelope), `queue` (admission, batching, the inference thread), `models`
//! (one file per family) with `preprocess` (the HF image processors), and
//! `registry` (which `config.json` loads which family),
//! `pooling` (layer selection and reduction, shared by all families),
//! `memory` (items' working-memory estimates and the batch budget),
//! `service` (validation, the preprocessing pool, one model behind the queue),
//! `serve` (connections: read timeouts, draining) and `metrics` (Prometheus
//! series).

pub mod http;
pub mod hub;
pub mod images;
pub mod memory;
pub mod metrics;
pub mod models;
pub mod pooling;
pub mod preprocess;
pub mod queue;
pub mod registry;
pub mod serve;
pub mod service;
pub mod state;

pub use state::ServerState;
