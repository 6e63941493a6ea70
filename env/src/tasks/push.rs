//! PLACEHOLDER: replace this whole file with the push-v3 port.

use mujoco_rs::prelude::MjModel;

use crate::EnvError;
use crate::sawyer::TaskLogic;

pub fn logic(_model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Err(EnvError::NotImplemented("push"))
}
