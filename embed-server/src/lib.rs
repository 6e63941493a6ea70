//! embed-server: keeps one vision-language model loaded and turns
//! image+prompt pairs into embeddings from the layer, positions and pooling a
//! caller asks for.
//!
//! Layout follows text-embeddings-inference: `http` (routes, the JSON error
//! envelope), and the shared server state they read.

pub mod http;
pub mod state;

pub use state::ServerState;
