//! window-close-v3 expert: come down beside the handle, then push it along -x
//! (the window-open expert mirrored).

use super::Expert;
use super::window_open::WindowExpert;
use crate::EnvError;

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Ok(Box::new(WindowExpert {
        contact_offset_x: 0.03,
        hover_height: 0.25,
        push_x: -0.1,
    }))
}
