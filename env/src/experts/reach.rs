//! reach-v3 expert: fly the hand to the goal with the gripper open.

use super::{Expert, action, goal_pos, hand_pos, move_towards};
use crate::EnvError;
use crate::sawyer::{ACTION_DIM, OBS_DIM};

pub fn expert() -> Result<Box<dyn Expert>, EnvError> {
    Ok(Box::new(ReachExpert))
}

pub struct ReachExpert;

impl Expert for ReachExpert {
    fn act(&mut self, obs: &[f64; OBS_DIM]) -> [f64; ACTION_DIM] {
        action(move_towards(hand_pos(obs), goal_pos(obs), 5.0), 0.0)
    }
}
