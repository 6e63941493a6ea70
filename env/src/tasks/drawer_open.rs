//! drawer-open-v3: pull a drawer out of its nightstand by the handle.
//!
//! Also holds what drawer-close shares with it: the scene's constants and
//! ids, and placing the nightstand at reset.

use crate::EnvError;
use crate::reward::{Sigmoid, tolerance};
use crate::sawyer::{
    ACTION_DIM, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, Vec3, dist, lookup,
};
use mujoco_rs::prelude::{MjModel, MjtObjBase};

/// How far the drawer must travel to count as open.
const MAX_PULL: f64 = 0.2;
/// The handle counts as pulled out within this distance of the goal.
const SUCCESS_RADIUS: f64 = 0.03;
/// Handle-to-hand error weights: x and y count more so the hand may rise
/// over the handle and drop down behind it.
const CAGING_SCALE: Vec3 = [3.0, 3.0, 1.0];

/// The drawer handle's offset along y from the drawer body (`drawer_link`).
pub(super) const HANDLE_OFFSET_Y: f64 = -0.16;

/// The config both drawer tasks use. MetaWorld stores their hand start as
/// float32, so the values are rounded that way.
pub(super) fn drawer_config() -> TaskConfig {
    TaskConfig {
        hand_low: [-0.5, 0.40, 0.05],
        hand_high: [0.5, 1.0, 0.5],
        mocap_low: None,
        mocap_high: None,
        hand_init_pos: [0.0, 0.6_f32 as f64, 0.2_f32 as f64],
        random_reset_low: vec![-0.1, 0.9, 0.0],
        random_reset_high: vec![0.1, 0.9, 0.0],
        goal_low: [-0.5, 0.40, 0.05],
        goal_high: [0.5, 1.0, 0.5],
    }
}

/// Ids of the drawer scene's nightstand, drawer and goal.
pub(super) struct DrawerIds {
    /// The nightstand body (`drawer`), moved at reset.
    pub nightstand_body: usize,
    /// The sliding drawer body (`drawer_link`).
    pub drawer_body: usize,
    pub goal_site: usize,
}

impl DrawerIds {
    pub fn new(model: &MjModel) -> Result<Self, EnvError> {
        let id = |kind, name| lookup(model, kind, name);
        Ok(Self {
            nightstand_body: id(MjtObjBase::mjOBJ_BODY, "drawer")?,
            drawer_body: id(MjtObjBase::mjOBJ_BODY, "drawer_link")?,
            goal_site: id(MjtObjBase::mjOBJ_SITE, "goal")?,
        })
    }

    /// Moves the nightstand to `pos`, then resets the hand. Python's second
    /// reset pass runs the hand reset with the nightstand already moved, so
    /// the move comes first.
    pub fn place_nightstand(&self, sim: &mut Sim, pos: Vec3) {
        sim.model_mut().body_pos_mut()[self.nightstand_body] = pos;
        sim.reset_hand(50);
        sim.obj_init_pos = pos;
    }

    /// The drawer body's position plus `offset`.
    pub fn drawer_pos_plus(&self, sim: &Sim, offset: Vec3) -> Vec3 {
        let p = sim.body_xpos(self.drawer_body);
        [p[0] + offset[0], p[1] + offset[1], p[2] + offset[2]]
    }
}

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(DrawerOpen::new(model)?))
}

pub struct DrawerOpen {
    config: TaskConfig,
    ids: DrawerIds,
}

impl DrawerOpen {
    pub fn new(sim_model: &MjModel) -> Result<Self, EnvError> {
        Ok(Self {
            config: drawer_config(),
            ids: DrawerIds::new(sim_model)?,
        })
    }
}

impl TaskLogic for DrawerOpen {
    fn config(&self) -> &TaskConfig {
        &self.config
    }

    fn reset_model(&mut self, sim: &mut Sim, v: &[f64]) -> Result<(), EnvError> {
        let nightstand = [v[0], v[1], v[2]];
        self.ids.place_nightstand(sim, nightstand);
        let goal_offset = [0.0, HANDLE_OFFSET_Y - MAX_PULL, 0.09];
        sim.target_pos = [0, 1, 2].map(|i| nightstand[i] + goal_offset[i]);
        sim.model_mut().site_pos_mut()[self.ids.goal_site] = sim.target_pos;
        Ok(())
    }

    fn object_pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>) {
        (
            self.ids
                .drawer_pos_plus(sim, [0.0, HANDLE_OFFSET_Y, 0.0])
                .to_vec(),
            sim.body_xquat(self.ids.drawer_body).to_vec(),
        )
    }

    fn evaluate(
        &mut self,
        sim: &Sim,
        obs: &[f64; OBS_DIM],
        _action: &[f64; ACTION_DIM],
    ) -> Evaluation {
        let hand = [obs[0], obs[1], obs[2]];
        let handle = [obs[4], obs[5], obs[6]];
        let target = sim.target_pos;

        let handle_error = dist(handle, target);
        let opening = tolerance(handle_error, (0.0, 0.02), MAX_PULL, Sigmoid::LongTail);

        let handle_closed = [target[0], target[1] + MAX_PULL, target[2]];
        let scaled = |a: Vec3, b: Vec3| [0, 1, 2].map(|i| (a[i] - b[i]) * CAGING_SCALE[i]);
        let origin = [0.0; 3];
        let caging_error = dist(scaled(handle, hand), origin);
        let caging_error_init = dist(scaled(handle_closed, sim.init_tcp), origin);
        let caging = tolerance(
            caging_error,
            (0.0, 0.01),
            caging_error_init,
            Sigmoid::LongTail,
        );

        Evaluation {
            reward: 5.0 * (caging + opening),
            success: handle_error <= SUCCESS_RADIUS,
        }
    }
}
