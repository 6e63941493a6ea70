//! door-open-v3 expert: come down beside the handle, then pull it along the
//! door's swing with the gripper closed.

use super::{Expert, action, hand_pos, move_towards, obj_pos};
use crate::EnvError;
use crate::sawyer::{ACTION_DIM, OBS_DIM, Vec3};

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Ok(Box::new(DoorOpenExpert))
}

pub struct DoorOpenExpert;

/// Where to send the hand: above the handle's front edge until aligned in
/// xy, then down to that edge, then into the handle.
fn desired_pos(hand: Vec3, handle: Vec3) -> Vec3 {
    let aim = [handle[0] - 0.05, handle[1], handle[2]];
    let offset = |d: Vec3| [aim[0] + d[0], aim[1] + d[1], aim[2] + d[2]];
    let xy_dist = ((hand[0] - aim[0]).powi(2) + (hand[1] - aim[1]).powi(2)).sqrt();
    if xy_dist > 0.12 {
        offset([0.06, 0.02, 0.2])
    } else if (hand[2] - aim[2]).abs() > 0.04 {
        offset([0.06, 0.02, 0.0])
    } else {
        aim
    }
}

impl Expert for DoorOpenExpert {
    fn act(&mut self, obs: &[f64; OBS_DIM]) -> [f64; ACTION_DIM] {
        let hand = hand_pos(obs);
        action(
            move_towards(hand, desired_pos(hand, obj_pos(obs)), 25.0),
            1.0,
        )
    }
}
