//! PLACEHOLDER: replace this whole file with the window-open-v3 expert.

use super::Expert;
use crate::EnvError;

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Err(EnvError::NotImplemented("window-open"))
}
