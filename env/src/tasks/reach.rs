//! reach-v3: move the tool centre to a goal in the air.

use crate::EnvError;
use crate::reward::{Sigmoid, tolerance};
use crate::sawyer::{
    ACTION_DIM, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, dist, lookup,
    object_goal_xy_distance,
};
use mujoco_rs::prelude::{MjModel, MjtObjBase};

const TARGET_RADIUS: f64 = 0.05;

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(Reach::new(model)?))
}

pub struct Reach {
    config: TaskConfig,
    obj_body: usize,
    obj_geom: usize,
    goal_site: usize,
}

impl Reach {
    pub fn new(sim_model: &MjModel) -> Result<Self, EnvError> {
        let id = |kind, name| lookup(sim_model, kind, name);
        Ok(Self {
            config: TaskConfig {
                hand_low: [-0.5, 0.40, 0.05],
                hand_high: [0.5, 1.0, 0.5],
                mocap_low: None,
                mocap_high: None,
                hand_init_pos: [0.0, 0.6, 0.2],
                random_reset_low: vec![-0.1, 0.6, 0.02, -0.1, 0.8, 0.05],
                random_reset_high: vec![0.1, 0.7, 0.02, 0.1, 0.9, 0.3],
                goal_low: [-0.1, 0.8, 0.05],
                goal_high: [0.1, 0.9, 0.3],
            },
            obj_body: id(MjtObjBase::mjOBJ_BODY, "obj")?,
            obj_geom: id(MjtObjBase::mjOBJ_GEOM, "objGeom")?,
            goal_site: id(MjtObjBase::mjOBJ_SITE, "goal")?,
        })
    }
}

impl TaskLogic for Reach {
    fn config(&self) -> &TaskConfig {
        &self.config
    }

    fn accepts(&self, v: &[f64]) -> bool {
        object_goal_xy_distance(v) >= 0.15
    }

    fn reset_model(&mut self, sim: &mut Sim, v: &[f64]) -> Result<(), EnvError> {
        sim.reset_hand(50);
        sim.target_pos = [v[3], v[4], v[5]];
        sim.obj_init_pos = [v[0], v[1], v[2]];
        sim.set_obj_xyz(sim.obj_init_pos);
        sim.place_goal_site(self.goal_site);
        Ok(())
    }

    fn object_pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>) {
        sim.body_geom_pose(self.obj_body, self.obj_geom)
    }

    fn evaluate(
        &mut self,
        sim: &Sim,
        _obs: &[f64; OBS_DIM],
        _action: &[f64; ACTION_DIM],
    ) -> Evaluation {
        let tcp_to_target = dist(sim.tcp_center(), sim.target_pos);
        let margin = dist(sim.hand_init_pos, sim.target_pos);
        let in_place = tolerance(
            tcp_to_target,
            (0.0, TARGET_RADIUS),
            margin,
            Sigmoid::LongTail,
        );
        Evaluation {
            reward: 10.0 * in_place,
            success: tcp_to_target <= TARGET_RADIUS,
        }
    }
}
