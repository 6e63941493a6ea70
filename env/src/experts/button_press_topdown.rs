//! PLACEHOLDER: replace this whole file with the button-press-topdown-v3 expert.

use super::Expert;
use crate::EnvError;

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Err(EnvError::NotImplemented("button-press-topdown"))
}
