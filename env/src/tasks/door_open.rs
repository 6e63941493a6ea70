//! door-open-v3: swing a hinged door open by pulling its handle sideways.

use std::f64::consts::PI;

use crate::EnvError;
use crate::reward::{Sigmoid, hamacher_product, tolerance};
use crate::sawyer::{ACTION_DIM, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, Vec3, lookup};
use mujoco_rs::prelude::{MjModel, MjtObjBase};

/// Goal offset from the door body's position.
const GOAL_OFFSET: Vec3 = [-0.3, -0.45, 0.0];
/// The handle counts as pulled when its x is this close to the goal's.
const SUCCESS_X_TOLERANCE: f64 = 0.08;
/// Radius of the funnel around the handle that the hand approaches through.
const FUNNEL_RADIUS: f64 = 0.12;
/// Where the hand should sit, relative to the handle point it aims at.
const GRIP_OFFSET: Vec3 = [0.05, 0.03, -0.01];
/// Shift from the handle to the point the hand aims at.
const HANDLE_AIM_SHIFT_X: f64 = -0.05;
/// Weights of merely starting to open and of opening fully.
const TRY_WEIGHT: f64 = 0.2;
const OPEN_WEIGHT: f64 = 0.8;

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(DoorOpen::new(model)?))
}

pub struct DoorOpen {
    config: TaskConfig,
    door_body: usize,
    handle_geom: usize,
    goal_site: usize,
    door_qpos_adr: usize,
    door_dof_adr: usize,
}

impl DoorOpen {
    pub fn new(sim_model: &MjModel) -> Result<Self, EnvError> {
        let id = |kind, name| lookup(sim_model, kind, name);
        let door_joint = id(MjtObjBase::mjOBJ_JOINT, "doorjoint")?;
        Ok(Self {
            config: TaskConfig {
                hand_low: [-0.5, 0.40, 0.05],
                hand_high: [0.5, 1.0, 0.5],
                mocap_low: None,
                mocap_high: None,
                hand_init_pos: [0.0, 0.6, 0.2],
                random_reset_low: vec![0.0, 0.85, 0.15],
                random_reset_high: vec![0.1, 0.95, 0.15],
                goal_low: [-0.3, 0.4, 0.1499],
                goal_high: [-0.2, 0.5, 0.1501],
            },
            door_body: id(MjtObjBase::mjOBJ_BODY, "door")?,
            handle_geom: id(MjtObjBase::mjOBJ_GEOM, "handle")?,
            goal_site: id(MjtObjBase::mjOBJ_SITE, "goal")?,
            door_qpos_adr: sim_model.jnt_qposadr()[door_joint] as usize,
            door_dof_adr: sim_model.jnt_dofadr()[door_joint] as usize,
        })
    }
}

/// Reward for being poised to pull the handle, and for how far the door
/// has swung open (`theta` is the hinge angle, negative when opening).
fn approach_and_opening(obs: &[f64; OBS_DIM], theta: f64) -> (f64, f64) {
    let hand = [obs[0], obs[1], obs[2]];
    let aim = [obs[4] + HANDLE_AIM_SHIFT_X, obs[5], obs[6]];

    // A funnel around the handle keeps the hand above it until it is close.
    let radius = ((hand[0] - aim[0]).powi(2) + (hand[1] - aim[1]).powi(2)).sqrt();
    let floor = if radius <= FUNNEL_RADIUS {
        0.0
    } else {
        0.04 * (radius - FUNNEL_RADIUS).ln() + 0.4
    };
    let above_floor = if hand[2] >= floor {
        1.0
    } else {
        tolerance(floor - hand[2], (0.0, 0.01), floor / 2.0, Sigmoid::LongTail)
    };
    let hand_to_grip = (0..3)
        .map(|i| (hand[i] - aim[i] - GRIP_OFFSET[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    let in_place = tolerance(
        hand_to_grip,
        (0.0, FUNNEL_RADIUS / 2.0),
        0.5,
        Sigmoid::LongTail,
    );
    let ready = hamacher_product(above_floor, in_place);

    let door_angle = -theta;
    let started = if theta < -PI / 90.0 { 1.0 } else { 0.0 };
    let opened = TRY_WEIGHT * started
        + OPEN_WEIGHT
            * tolerance(
                PI / 2.0 + PI / 6.0 - door_angle,
                (0.0, 0.5),
                PI / 3.0,
                Sigmoid::LongTail,
            );
    (ready, opened)
}

impl TaskLogic for DoorOpen {
    fn config(&self) -> &TaskConfig {
        &self.config
    }

    fn reset_model(&mut self, sim: &mut Sim, v: &[f64]) -> Result<(), EnvError> {
        let door_pos = [v[0], v[1], v[2]];
        // Python's second reset pass runs the hand reset with the door
        // already moved there, so move it first.
        sim.model_mut().body_pos_mut()[self.door_body] = door_pos;
        sim.reset_hand(50);
        sim.obj_init_pos = door_pos;
        sim.target_pos = [0, 1, 2].map(|i| door_pos[i] + GOAL_OFFSET[i]);
        sim.place_goal_site(self.goal_site);
        let dof = self.door_dof_adr;
        sim.set_joint_qpos(self.door_qpos_adr, &[0.0], dof..dof + 1);
        Ok(())
    }

    fn object_pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>) {
        (
            sim.data.geom_xpos()[self.handle_geom].to_vec(),
            sim.geom_quat_xyzw(self.handle_geom).to_vec(),
        )
    }

    fn evaluate(
        &mut self,
        sim: &Sim,
        obs: &[f64; OBS_DIM],
        action: &[f64; ACTION_DIM],
    ) -> Evaluation {
        let theta = sim.data.qpos()[self.door_qpos_adr];
        let grab_effort = (action[3].clamp(-1.0, 1.0) + 1.0) / 2.0;
        let (ready, opened) = approach_and_opening(obs, theta);
        let success = (obs[4] - sim.target_pos[0]).abs() <= SUCCESS_X_TOLERANCE;
        let reward = if success {
            10.0
        } else {
            2.0 * hamacher_product(ready, grab_effort) + 8.0 * opened
        };
        Evaluation { reward, success }
    }
}
