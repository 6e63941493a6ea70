//! drawer-close-v3: push an open drawer shut.

use super::drawer_open::{DrawerIds, HANDLE_OFFSET_Y, drawer_config};
use crate::EnvError;
use crate::reward::{Sigmoid, hamacher_product, tolerance};
use crate::sawyer::{
    ACTION_DIM, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, Vec3, dist, lookup,
};
use mujoco_rs::prelude::{MjModel, MjtObjBase};

/// How far out the drawer starts.
const START_OPENING: f64 = 0.15;
/// MetaWorld's env-wide default radius: the task declares 0.04 under another
/// name, but its reward and success read this one.
const TARGET_RADIUS: f64 = 0.05;
/// Extra slack on the target radius for success.
const SUCCESS_SLACK: f64 = 0.015;
/// How close the tool centre must be to the handle to count as reaching it.
const HANDLE_REACH_RADIUS: f64 = 0.005;
/// The observed handle point, relative to the drawer body.
const HANDLE_OFFSET: Vec3 = [0.0, HANDLE_OFFSET_Y, 0.05];

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(DrawerClose::new(model)?))
}

pub struct DrawerClose {
    config: TaskConfig,
    ids: DrawerIds,
    /// qpos address of the drawer's slide joint.
    slide_qpos_adr: usize,
}

impl DrawerClose {
    pub fn new(sim_model: &MjModel) -> Result<Self, EnvError> {
        let slide = lookup(sim_model, MjtObjBase::mjOBJ_JOINT, "goal_slidey")?;
        Ok(Self {
            config: drawer_config(),
            ids: DrawerIds::new(sim_model)?,
            slide_qpos_adr: sim_model.jnt_qposadr()[slide] as usize,
        })
    }
}

impl TaskLogic for DrawerClose {
    fn config(&self) -> &TaskConfig {
        &self.config
    }

    fn reset_model(&mut self, sim: &mut Sim, v: &[f64]) -> Result<(), EnvError> {
        let nightstand = [v[0], v[1], v[2]];
        self.ids.place_nightstand(sim, nightstand);
        let goal_offset = [0.0, HANDLE_OFFSET_Y, 0.09];
        sim.target_pos = [0, 1, 2].map(|i| nightstand[i] + goal_offset[i]);
        // Pull the drawer fully out; MetaWorld leaves the velocities as they are.
        let adr = self.slide_qpos_adr;
        sim.set_joint_qpos(adr, &[-START_OPENING], 0..0);
        sim.obj_init_pos = self.ids.drawer_pos_plus(sim, HANDLE_OFFSET);
        sim.model_mut().site_pos_mut()[self.ids.goal_site] = sim.target_pos;
        Ok(())
    }

    fn object_pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>) {
        (
            self.ids.drawer_pos_plus(sim, HANDLE_OFFSET).to_vec(),
            vec![0.0; 4],
        )
    }

    fn evaluate(
        &mut self,
        sim: &Sim,
        obs: &[f64; OBS_DIM],
        action: &[f64; ACTION_DIM],
    ) -> Evaluation {
        let handle = [obs[4], obs[5], obs[6]];
        let target = sim.target_pos;

        let target_to_handle = dist(handle, target);
        let target_to_handle_init = dist(sim.obj_init_pos, target);
        let in_place = tolerance(
            target_to_handle,
            (0.0, TARGET_RADIUS),
            (target_to_handle_init - TARGET_RADIUS).abs(),
            Sigmoid::LongTail,
        );

        let tcp_to_handle = dist(handle, sim.tcp_center());
        let tcp_to_handle_init = dist(sim.obj_init_pos, sim.init_tcp);
        let reach = tolerance(
            tcp_to_handle,
            (0.0, HANDLE_REACH_RADIUS),
            (tcp_to_handle_init - HANDLE_REACH_RADIUS).abs(),
            Sigmoid::Gaussian,
        );
        let gripper_closed = action[3].clamp(0.0, 1.0);
        let reach = hamacher_product(reach, gripper_closed);

        let success = target_to_handle <= TARGET_RADIUS + SUCCESS_SLACK;
        let reward = if success {
            1.0
        } else {
            hamacher_product(reach, in_place)
        };
        Evaluation {
            reward: 10.0 * reward,
            success,
        }
    }
}
