//! The promptlam trainer: latent action models, latent behaviour cloning and
//! action decoding on libtorch (tch), plus the device plumbing they share.

pub mod bench;
pub mod config;
pub mod data;
pub mod device;
pub mod doctor;
pub mod encode;
pub mod error;
pub mod io;
pub mod nets;
pub mod optim;
pub mod pipeline;
pub mod progress;
pub mod prompts;
pub mod report;
pub mod run_folder;
pub mod stages;
pub mod sweep;

pub use device::DeviceChoice;
pub use error::TrainerError;
