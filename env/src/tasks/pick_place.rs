//! pick-place-v3: grasp a puck from the table and carry it to a goal in
//! the air.

use crate::EnvError;
use crate::reward::{Sigmoid, hamacher_product, tolerance};
use crate::sawyer::{ACTION_DIM, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, Vec3, dist};
use mujoco_rs::prelude::MjModel;

use super::puck::{self, PuckScene};

/// Within this of the goal the reward saturates.
const TARGET_RADIUS: f64 = 0.05;
/// Within this of the goal the episode counts as solved.
const SUCCESS_RADIUS: f64 = 0.07;
/// Caging: the pads should be this far (or less) from the puck centre in y...
const PAD_SUCCESS_MARGIN: f64 = 0.05;
/// ...but no closer than the puck's radius...
const PUCK_RADIUS: f64 = 0.015;
/// ...and the tool centre this close to it in x/z.
const XZ_SUCCESS_MARGIN: f64 = 0.005;

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(PickPlace::new(model)?))
}

pub struct PickPlace {
    config: TaskConfig,
    scene: PuckScene,
}

impl PickPlace {
    pub fn new(model: &MjModel) -> Result<Self, EnvError> {
        Ok(Self {
            config: puck::config(puck::AIR_GOAL_Z),
            scene: PuckScene::new(model)?,
        })
    }

    /// Pick-place's own caging reward (it replaces the shared one): each pad
    /// is scored by its signed y offset from the puck. MetaWorld means the
    /// margin to come from the pad's reset position, but the "initial" pad
    /// positions it stores are live views of the current ones, so the margin
    /// follows the pad. High density; full effort at action 1.
    fn caging_reward(sim: &Sim, action: &[f64; ACTION_DIM], puck: Vec3) -> f64 {
        let (left, right) = (sim.left_pad(), sim.right_pad());
        let pad_caging = |offset: f64, pad_y: f64| {
            let margin = ((puck[1] - pad_y).abs() - PAD_SUCCESS_MARGIN).abs();
            tolerance(
                offset,
                (PUCK_RADIUS, PAD_SUCCESS_MARGIN),
                margin,
                Sigmoid::LongTail,
            )
        };
        let caging_y = hamacher_product(
            pad_caging(left[1] - puck[1], left[1]),
            pad_caging(puck[1] - right[1], right[1]),
        );

        let xz_dist = |a: Vec3, b: Vec3| ((a[0] - b[0]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
        let caging_xz = tolerance(
            xz_dist(sim.tcp_center(), puck),
            (0.0, XZ_SUCCESS_MARGIN),
            xz_dist(sim.obj_init_pos, sim.init_tcp) - XZ_SUCCESS_MARGIN,
            Sigmoid::LongTail,
        );

        let gripper_closed = action[3].clamp(0.0, 1.0);
        let caging = hamacher_product(caging_y, caging_xz);
        let gripping = if caging > 0.97 { gripper_closed } else { 0.0 };
        (hamacher_product(caging, gripping) + caging) / 2.0
    }
}

impl TaskLogic for PickPlace {
    fn config(&self) -> &TaskConfig {
        &self.config
    }

    fn accepts(&self, v: &[f64]) -> bool {
        puck::accepts(v)
    }

    fn reset_model(&mut self, sim: &mut Sim, v: &[f64]) -> Result<(), EnvError> {
        self.scene.reset(sim, v);
        Ok(())
    }

    fn object_pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>) {
        self.scene.pose(sim)
    }

    fn evaluate(
        &mut self,
        sim: &Sim,
        obs: &[f64; OBS_DIM],
        action: &[f64; ACTION_DIM],
    ) -> Evaluation {
        let puck: Vec3 = [obs[4], obs[5], obs[6]];
        let gripper_opening = obs[3];
        let puck_to_target = dist(puck, sim.target_pos);
        let tcp_to_puck = dist(puck, sim.tcp_center());
        let in_place = tolerance(
            puck_to_target,
            (0.0, TARGET_RADIUS),
            dist(sim.obj_init_pos, sim.target_pos),
            Sigmoid::LongTail,
        );
        let grasped = Self::caging_reward(sim, action, puck);
        let mut reward = hamacher_product(grasped, in_place);
        let lifted = puck[2] - 0.01 > sim.obj_init_pos[2];
        if tcp_to_puck < 0.02 && gripper_opening > 0.0 && lifted {
            reward += 1.0 + 5.0 * in_place;
        }
        if puck_to_target < TARGET_RADIUS {
            reward = 10.0;
        }
        Evaluation {
            reward,
            success: puck_to_target <= SUCCESS_RADIUS,
        }
    }
}
