//! Distracting MetaWorld on MuJoCo 3.17, in Rust.
//!
//! The MT10 tasks load MetaWorld's own MJCF assets (installed by `make setup`
//! into `.deps/metaworld-assets`), render offscreen through EGL from the
//! paper's "moved back" free camera, and never depend on an ML library.

pub mod assets;
pub mod bench;
pub mod collect;
pub mod dataset;
pub mod distractors;
pub mod error;
pub mod experts;
pub mod grid;
pub mod observed;
pub mod render;
pub mod reward;
pub mod sawyer;
pub mod tasks;

pub use error::EnvError;
pub use render::{FrameRenderer, RenderConfig, RgbFrame};
pub use tasks::Task;
