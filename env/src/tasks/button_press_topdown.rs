//! PLACEHOLDER: replace this whole file with the button-press-topdown-v3 port.

use mujoco_rs::prelude::MjModel;

use crate::EnvError;
use crate::sawyer::TaskLogic;

pub fn logic(_model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Err(EnvError::NotImplemented("button-press-topdown"))
}
