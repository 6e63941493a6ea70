//! button-press-topdown-v3 expert: hover above the button, then push straight
//! down onto it with the gripper closed.

use super::{Expert, action, hand_pos, move_towards, obj_pos};
use crate::EnvError;
use crate::sawyer::{ACTION_DIM, OBS_DIM};

/// Horizontal distance within which the hand stops hovering and descends.
const ALIGNED: f64 = 0.04;
/// How high above the button the hand hovers while aligning.
const HOVER_HEIGHT: f64 = 0.1;

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Ok(Box::new(ButtonPressTopdownExpert))
}

pub struct ButtonPressTopdownExpert;

impl Expert for ButtonPressTopdownExpert {
    fn act(&mut self, obs: &[f64; OBS_DIM]) -> [f64; ACTION_DIM] {
        let hand = hand_pos(obs);
        let button = obj_pos(obs);
        let horizontal = ((hand[0] - button[0]).powi(2) + (hand[1] - button[1]).powi(2)).sqrt();
        let target = if horizontal > ALIGNED {
            [button[0], button[1], button[2] + HOVER_HEIGHT]
        } else {
            button
        };
        action(move_towards(hand, target, 25.0), 1.0)
    }
}
