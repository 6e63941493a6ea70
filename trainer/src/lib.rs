//! The promptlam trainer: latent action models, latent behaviour cloning and
//! action decoding on libtorch (tch), plus the device plumbing they share.

pub mod device;
pub mod doctor;
pub mod error;

pub use device::DeviceChoice;
pub use error::TrainerError;
