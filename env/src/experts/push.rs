//! push-v3 expert: hover over the puck, lower onto it while closing the
//! gripper a little, then shove it to the goal.

use super::{Expert, action, goal_pos, hand_pos, move_towards, obj_pos};
use crate::EnvError;
use crate::sawyer::{ACTION_DIM, OBS_DIM, Vec3};

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Ok(Box::new(PushExpert))
}

pub struct PushExpert;

fn xy_dist(a: Vec3, b: Vec3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl PushExpert {
    fn desired_pos(hand: Vec3, puck: Vec3, goal: Vec3) -> Vec3 {
        let aim = [puck[0] - 0.005, puck[1], puck[2]];
        if xy_dist(hand, aim) > 0.02 {
            [aim[0], aim[1], aim[2] + 0.2]
        } else if (hand[2] - aim[2]).abs() > 0.04 {
            [aim[0], aim[1], aim[2] + 0.03]
        } else {
            goal
        }
    }

    fn grab_effort(hand: Vec3, puck: Vec3) -> f64 {
        if xy_dist(hand, puck) > 0.02 || (hand[2] - puck[2]).abs() > 0.10 {
            0.0
        } else {
            0.6
        }
    }
}

impl Expert for PushExpert {
    fn act(&mut self, obs: &[f64; OBS_DIM]) -> [f64; ACTION_DIM] {
        let (hand, puck) = (hand_pos(obs), obj_pos(obs));
        let target = Self::desired_pos(hand, puck, goal_pos(obs));
        action(
            move_towards(hand, target, 10.0),
            Self::grab_effort(hand, puck),
        )
    }
}
