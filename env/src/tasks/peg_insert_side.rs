//! PLACEHOLDER: replace this whole file with the peg-insert-side-v3 port.

use mujoco_rs::prelude::MjModel;

use crate::EnvError;
use crate::sawyer::TaskLogic;

pub fn logic(_model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Err(EnvError::NotImplemented("peg-insert-side"))
}
