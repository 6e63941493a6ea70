//! drawer-close-v3 expert: rise over the open drawer, come down in front of
//! its handle, then push it shut.

use super::{Expert, action, hand_pos, move_towards, obj_pos};
use crate::EnvError;
use crate::sawyer::{ACTION_DIM, OBS_DIM, Vec3};

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Ok(Box::new(DrawerCloseExpert))
}

pub struct DrawerCloseExpert;

/// Where to send the hand: while it is beyond the handle, up high and then
/// over to the handle's front edge; then down to that edge; then into the
/// handle.
fn desired_pos(hand: Vec3, handle: Vec3) -> Vec3 {
    if hand[1] > handle[1] {
        if hand[2] < handle[2] + 0.23 {
            [hand[0], hand[1], handle[2] + 0.5]
        } else {
            [handle[0], handle[1] - 0.075, handle[2] + 0.23]
        }
    } else if (hand[2] - handle[2]).abs() > 0.04 {
        [handle[0], handle[1] - 0.075, handle[2]]
    } else {
        handle
    }
}

impl Expert for DrawerCloseExpert {
    fn act(&mut self, obs: &[f64; OBS_DIM]) -> [f64; ACTION_DIM] {
        let hand = hand_pos(obs);
        let observed = obj_pos(obs);
        let handle = [observed[0], observed[1], observed[2] - 0.02];
        action(move_towards(hand, desired_pos(hand, handle), 25.0), 1.0)
    }
}
