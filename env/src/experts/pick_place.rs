//! pick-place-v3 expert: hover over the puck, lower onto it, close the
//! gripper, wait for the fingers to shut, then carry it to the goal.

use super::{Expert, action, goal_pos, gripper_opening, hand_pos, move_towards, obj_pos};
use crate::EnvError;
use crate::sawyer::{ACTION_DIM, OBS_DIM, Vec3, dist};

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Ok(Box::new(PickPlaceExpert))
}

pub struct PickPlaceExpert;

impl PickPlaceExpert {
    fn desired_pos(hand: Vec3, puck: Vec3, goal: Vec3, opening: f64) -> Vec3 {
        let aim = [puck[0] - 0.005, puck[1], puck[2]];
        let xy_error = ((hand[0] - aim[0]).powi(2) + (hand[1] - aim[1]).powi(2)).sqrt();
        if xy_error > 0.02 {
            [aim[0], aim[1], aim[2] + 0.1]
        } else if (hand[2] - aim[2]).abs() > 0.05 && aim[2] < 0.04 {
            [aim[0], aim[1], aim[2] + 0.03]
        } else if opening > 0.73 {
            // The fingers are still closing: hold still.
            hand
        } else {
            goal
        }
    }

    fn grab_effort(hand: Vec3, puck: Vec3) -> f64 {
        if dist(hand, puck) < 0.07 { 1.0 } else { 0.0 }
    }
}

impl Expert for PickPlaceExpert {
    fn act(&mut self, obs: &[f64; OBS_DIM]) -> [f64; ACTION_DIM] {
        let (hand, puck) = (hand_pos(obs), obj_pos(obs));
        let target = Self::desired_pos(hand, puck, goal_pos(obs), gripper_opening(obs));
        action(
            move_towards(hand, target, 10.0),
            Self::grab_effort(hand, puck),
        )
    }
}
