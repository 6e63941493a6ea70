//! push-v3: slide a puck across the table to a goal on the table.

use crate::EnvError;
use crate::reward::{Sigmoid, tolerance};
use crate::sawyer::{
    ACTION_DIM, Caging, Density, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, Vec3, dist,
    lookup, object_goal_xy_distance,
};
use mujoco_rs::prelude::{MjModel, MjtObjBase};

const TARGET_RADIUS: f64 = 0.05;
/// Least x/y distance from the puck's start to the goal; closer draws are
/// redrawn.
const MIN_PUCK_TO_GOAL: f64 = 0.15;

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
    puck_body: usize,
    puck_geom: usize,
    goal_site: usize,
}

impl Push {
    pub fn new(sim_model: &MjModel) -> Result<Self, EnvError> {
        let id = |kind, name| lookup(sim_model, kind, name);
        Ok(Self {
            config: TaskConfig {
                hand_low: [-0.5, 0.40, 0.05],
                hand_high: [0.5, 1.0, 0.5],
                mocap_low: None,
                mocap_high: None,
                hand_init_pos: [0.0, 0.6, 0.2],
                random_reset_low: vec![-0.1, 0.6, 0.02, -0.1, 0.8, 0.01],
                random_reset_high: vec![0.1, 0.7, 0.02, 0.1, 0.9, 0.02],
                goal_low: [-0.1, 0.8, 0.01],
                goal_high: [0.1, 0.9, 0.02],
            },
            puck_body: id(MjtObjBase::mjOBJ_BODY, "obj")?,
            puck_geom: id(MjtObjBase::mjOBJ_GEOM, "objGeom")?,
            goal_site: id(MjtObjBase::mjOBJ_SITE, "goal")?,
        })
    }
}

impl TaskLogic for Push {
    fn config(&self) -> &TaskConfig {
        &self.config
    }

    fn accepts(&self, v: &[f64]) -> bool {
        object_goal_xy_distance(v) >= MIN_PUCK_TO_GOAL
    }

    fn reset_model(&mut self, sim: &mut Sim, v: &[f64]) -> Result<(), EnvError> {
        sim.reset_hand(50);
        // Both the puck and the goal sit at the height the puck rests at.
        let table_height = sim.body_xpos(self.puck_body)[2];
        sim.target_pos = [v[3], v[4], table_height];
        sim.obj_init_pos = [v[0], v[1], table_height];
        sim.set_obj_xyz(sim.obj_init_pos);
        sim.place_goal_site(self.goal_site);
        Ok(())
    }

    fn object_pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>) {
        sim.body_geom_pose(self.puck_body, self.puck_geom)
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
