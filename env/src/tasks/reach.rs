//! reach-v3: move the tool centre to a goal in the air.

use crate::EnvError;
use crate::reward::{Sigmoid, tolerance};
use crate::sawyer::{ACTION_DIM, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, dist};
use mujoco_rs::prelude::MjModel;

use super::puck::{self, PuckScene};

const TARGET_RADIUS: f64 = 0.05;

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(Reach::new(model)?))
}

pub struct Reach {
    config: TaskConfig,
    scene: PuckScene,
}

impl Reach {
    pub fn new(model: &MjModel) -> Result<Self, EnvError> {
        Ok(Self {
            config: puck::config(puck::AIR_GOAL_Z),
            scene: PuckScene::new(model)?,
        })
    }
}

impl TaskLogic for Reach {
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
