//! button-press-topdown-v3: press a button in a box straight down until it
//! reaches the hole at the bottom of its travel.

use crate::EnvError;
use crate::reward::{Sigmoid, hamacher_product, tolerance};
use crate::sawyer::{ACTION_DIM, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, dist, lookup};
use mujoco_rs::prelude::{MjModel, MjtObjBase};

/// The observed button position is the button body lifted to its top face.
const BUTTON_TOP_OFFSET: f64 = 0.193;
/// Pressed far enough: the top within this height of the hole.
const SUCCESS_DEPTH: f64 = 0.024;
/// Close enough to the button for pressing to earn reward.
const PRESS_REACH: f64 = 0.03;

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(ButtonPressTopdown::new(model)?))
}

pub struct ButtonPressTopdown {
    config: TaskConfig,
    box_body: usize,
    button_body: usize,
    button_start_site: usize,
    hole_site: usize,
    /// Height between the button's rest position and the hole at reset.
    press_depth_init: f64,
}

impl ButtonPressTopdown {
    pub fn new(sim_model: &MjModel) -> Result<Self, EnvError> {
        let id = |kind, name| lookup(sim_model, kind, name);
        let hand_low = [-0.5, 0.40, 0.05];
        let hand_high = [0.5, 1.0, 0.5];
        Ok(Self {
            config: TaskConfig {
                hand_low,
                hand_high,
                mocap_low: None,
                mocap_high: None,
                // MetaWorld stores this start as float32.
                hand_init_pos: [0.0, 0.4_f32 as f64, 0.2_f32 as f64],
                random_reset_low: vec![-0.1, 0.8, 0.115],
                random_reset_high: vec![0.1, 0.9, 0.115],
                goal_low: hand_low,
                goal_high: hand_high,
            },
            box_body: id(MjtObjBase::mjOBJ_BODY, "box")?,
            button_body: id(MjtObjBase::mjOBJ_BODY, "button")?,
            button_start_site: id(MjtObjBase::mjOBJ_SITE, "buttonStart")?,
            hole_site: id(MjtObjBase::mjOBJ_SITE, "hole")?,
            press_depth_init: 0.0,
        })
    }
}

impl TaskLogic for ButtonPressTopdown {
    fn config(&self) -> &TaskConfig {
        &self.config
    }

    fn reset_model(&mut self, sim: &mut Sim, v: &[f64]) -> Result<(), EnvError> {
        let box_pos = [v[0], v[1], v[2]];
        // Python's final reset pass drives the hand with the box already
        // moved (by its first pass), so move it before the hand reset.
        sim.model_mut().body_pos_mut()[self.box_body] = box_pos;
        sim.reset_hand(50);
        sim.obj_init_pos = box_pos;
        sim.data.forward();
        sim.target_pos = sim.site_xpos(self.hole_site);
        self.press_depth_init =
            (sim.target_pos[2] - sim.site_xpos(self.button_start_site)[2]).abs();
        Ok(())
    }

    fn object_pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>) {
        let mut top = sim.body_xpos(self.button_body);
        top[2] += BUTTON_TOP_OFFSET;
        // MetaWorld reports the body quaternion as MuJoCo stores it (w first).
        (top.to_vec(), sim.body_xquat(self.button_body).to_vec())
    }

    fn evaluate(
        &mut self,
        sim: &Sim,
        obs: &[f64; OBS_DIM],
        _action: &[f64; ACTION_DIM],
    ) -> Evaluation {
        let button = [obs[4], obs[5], obs[6]];
        let tcp = sim.tcp_center();
        let tcp_to_button = dist(button, tcp);
        let tcp_init_to_button = dist(button, sim.init_tcp);
        let button_to_hole = (sim.target_pos[2] - button[2]).abs();

        let gripper_closed = 1.0 - obs[3];
        let near_button = tolerance(
            tcp_to_button,
            (0.0, 0.01),
            tcp_init_to_button,
            Sigmoid::LongTail,
        );
        let pressed = tolerance(
            button_to_hole,
            (0.0, 0.005),
            self.press_depth_init,
            Sigmoid::LongTail,
        );
        let mut reward = 5.0 * hamacher_product(gripper_closed, near_button);
        if tcp_to_button <= PRESS_REACH {
            reward += 5.0 * pressed;
        }
        Evaluation {
            reward,
            success: button_to_hole <= SUCCESS_DEPTH,
        }
    }
}
