//! push-v3: slide a puck across the table to a goal on the table.

use crate::EnvError;
use crate::reward::{Sigmoid, tolerance};
use crate::sawyer::{
    ACTION_DIM, Caging, Density, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, Vec3, dist,
};
use mujoco_rs::prelude::MjModel;

use super::puck::{self, PuckScene};

const TARGET_RADIUS: f64 = 0.05;

const PUCK_CAGING: Caging = Caging {
    obj_radius: 0.015,
    pad_success_thresh: 0.05,
    object_reach_radius: 0.01,
    xz_thresh: 0.005,
    desired_gripper_effort: 1.0,
    density: Density::High,
};

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(Push::new(model)?))
}

pub struct Push {
    config: TaskConfig,
    scene: PuckScene,
}

impl Push {
    pub fn new(model: &MjModel) -> Result<Self, EnvError> {
        Ok(Self {
            config: puck::config(puck::TABLE_GOAL_Z),
            scene: PuckScene::new(model)?,
        })
    }
}

impl TaskLogic for Push {
    fn config(&self) -> &TaskConfig {
        &self.config
    }

    fn accepts(&self, v: &[f64]) -> bool {
        puck::accepts(v)
    }

    fn reset_model(&mut self, sim: &mut Sim, v: &[f64]) -> Result<(), EnvError> {
        sim.reset_hand(50);
        // Both the puck and the goal sit at the height the puck rests at.
        let table_height = sim.body_xpos(self.scene.body)[2];
        self.scene
            .place(sim, [v[0], v[1], table_height], [v[3], v[4], table_height]);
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
        let tcp_to_puck = dist(puck, sim.tcp_center());
        let puck_to_target = dist(puck, sim.target_pos);
        let in_place = tolerance(
            puck_to_target,
            (0.0, TARGET_RADIUS),
            dist(sim.obj_init_pos, sim.target_pos),
            Sigmoid::LongTail,
        );
        let grasped = sim.gripper_caging_reward(action, puck, &PUCK_CAGING);
        let mut reward = 2.0 * grasped;
        if tcp_to_puck < 0.02 && gripper_opening > 0.0 {
            reward += 1.0 + reward + 5.0 * in_place;
        }
        if puck_to_target < TARGET_RADIUS {
            reward = 10.0;
        }
        Evaluation {
            reward,
            success: puck_to_target <= TARGET_RADIUS,
        }
    }
}
