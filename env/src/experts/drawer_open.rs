//! drawer-open-v3 expert: come down onto the handle from above, then pull
//! it hard towards the robot with the gripper open.

use super::{Expert, action, hand_pos, move_towards, obj_pos};
use crate::EnvError;
use crate::sawyer::{ACTION_DIM, OBS_DIM};

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Ok(Box::new(DrawerOpenExpert))
}

pub struct DrawerOpenExpert;

impl Expert for DrawerOpenExpert {
    fn act(&mut self, obs: &[f64; OBS_DIM]) -> [f64; ACTION_DIM] {
        let hand = hand_pos(obs);
        let observed = obj_pos(obs);
        let handle = [observed[0], observed[1], observed[2] - 0.02];
        let xy_dist = ((hand[0] - handle[0]).powi(2) + (hand[1] - handle[1]).powi(2)).sqrt();
        let delta = if xy_dist > 0.06 {
            // Line up above the handle.
            move_towards(hand, [handle[0], handle[1], handle[2] + 0.3], 4.0)
        } else if (hand[2] - handle[2]).abs() > 0.04 {
            // Drop down to it.
            move_towards(hand, handle, 4.0)
        } else {
            // Pull towards a point just in front of it, with a high gain.
            move_towards(hand, [handle[0], handle[1] - 0.06, handle[2]], 50.0)
        };
        action(delta, -1.0)
    }
}
