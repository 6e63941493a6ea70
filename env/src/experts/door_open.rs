//! PLACEHOLDER: replace this whole file with the door-open-v3 expert.

use super::Expert;
use crate::EnvError;

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Err(EnvError::NotImplemented("door-open"))
}
