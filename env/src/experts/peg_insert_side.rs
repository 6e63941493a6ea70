//! PLACEHOLDER: replace this whole file with the peg-insert-side-v3 expert.

use super::Expert;
use crate::EnvError;

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Err(EnvError::NotImplemented("peg-insert-side"))
}
