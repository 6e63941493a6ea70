//! window-close-v3: slide a horizontal window, open at the start, shut by
//! pushing its handle 20 cm along -x. Shares the window logic of window-open.

use mujoco_rs::prelude::MjModel;

use super::window_open::{SLIDE_TRAVEL, StartX, Window, WindowMotion};
use crate::EnvError;
use crate::reward::Sigmoid;
use crate::sawyer::TaskLogic;

const CLOSE: WindowMotion = WindowMotion {
    handle_site: "handleCloseStart",
    random_reset_low: [0.0, 0.75, 0.2],
    random_reset_high: [0.0, 0.9, 0.2],
    goal_offset_x: 0.0,
    initial_slide: SLIDE_TRAVEL,
    handle_init_offset_x: SLIDE_TRAVEL,
    in_place_start: StartX::Handle,
    reach_sigmoid: Sigmoid::Gaussian,
};

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(Window::new(model, &CLOSE)?))
}
