//! window-open-v3: slide a horizontal window open by pushing its handle
//! 20 cm along +x. Also holds the window logic window-close reuses.

use crate::EnvError;
use crate::reward::{Sigmoid, hamacher_product, tolerance};
use crate::sawyer::{
    ACTION_DIM, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, Vec3, dist, lookup,
};
use mujoco_rs::prelude::{MjModel, MjtObjBase};

/// Success: the handle within this x distance of the goal.
const TARGET_RADIUS: f64 = 0.05;
/// Reaching counts as done within this distance of the handle.
const HANDLE_RADIUS: f64 = 0.02;
/// Full travel of the window's slide joint.
pub(super) const SLIDE_TRAVEL: f64 = 0.2;

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(Window::new(model, &OPEN)?))
}

/// Where the in-place reward measures the handle's initial x from.
#[derive(Debug, Clone, Copy)]
pub(super) enum StartX {
    /// The window body's position (the reset vector).
    WindowBody,
    /// The handle's position recorded at reset.
    Handle,
}

/// What tells opening the window from closing it.
#[derive(Debug, Clone, Copy)]
pub(super) struct WindowMotion {
    /// The site reported as the object and rewarded for reaching the goal.
    pub handle_site: &'static str,
    pub random_reset_low: Vec3,
    pub random_reset_high: Vec3,
    /// Goal x relative to the window body.
    pub goal_offset_x: f64,
    /// The slide joint's position at the start of an episode.
    pub initial_slide: f64,
    /// Added to the handle's x when recording its initial position.
    pub handle_init_offset_x: f64,
    pub in_place_start: StartX,
    pub reach_sigmoid: Sigmoid,
}

const OPEN: WindowMotion = WindowMotion {
    handle_site: "handleOpenStart",
    random_reset_low: [-0.1, 0.7, 0.16],
    random_reset_high: [0.1, 0.9, 0.16],
    goal_offset_x: SLIDE_TRAVEL,
    initial_slide: 0.0,
    handle_init_offset_x: 0.0,
    in_place_start: StartX::WindowBody,
    reach_sigmoid: Sigmoid::LongTail,
};

/// A window task: slide the handle to the goal in x.
pub(super) struct Window {
    config: TaskConfig,
    motion: WindowMotion,
    window_body: usize,
    handle_site: usize,
    goal_site: usize,
    slide_qpos: usize,
    /// Handle position recorded at reset (offset per the motion).
    handle_init: Vec3,
}

impl Window {
    pub(super) fn new(sim_model: &MjModel, motion: &WindowMotion) -> Result<Self, EnvError> {
        let id = |kind, name| lookup(sim_model, kind, name);
        let hand_low = [-0.5, 0.40, 0.05];
        let hand_high = [0.5, 1.0, 0.5];
        let slide_joint = id(MjtObjBase::mjOBJ_JOINT, "window_slide")?;
        Ok(Self {
            config: TaskConfig {
                hand_low,
                hand_high,
                mocap_low: None,
                mocap_high: None,
                // MetaWorld stores this start as float32.
                hand_init_pos: [0.0, 0.4_f32 as f64, 0.2_f32 as f64],
                random_reset_low: motion.random_reset_low.to_vec(),
                random_reset_high: motion.random_reset_high.to_vec(),
                goal_low: hand_low,
                goal_high: hand_high,
            },
            motion: *motion,
            window_body: id(MjtObjBase::mjOBJ_BODY, "window")?,
            handle_site: id(MjtObjBase::mjOBJ_SITE, motion.handle_site)?,
            goal_site: id(MjtObjBase::mjOBJ_SITE, "goal")?,
            slide_qpos: sim_model.jnt_qposadr()[slide_joint] as usize,
            handle_init: [0.0; 3],
        })
    }
}

impl TaskLogic for Window {
    fn config(&self) -> &TaskConfig {
        &self.config
    }

    fn reset_model(&mut self, sim: &mut Sim, v: &[f64]) -> Result<(), EnvError> {
        let window_pos = [v[0], v[1], v[2]];
        // Python's final reset pass drives the hand with the window already
        // moved (by its first pass), so move it before the hand reset.
        sim.model_mut().body_pos_mut()[self.window_body] = window_pos;
        sim.reset_hand(50);
        sim.obj_init_pos = window_pos;
        sim.target_pos = [
            window_pos[0] + self.motion.goal_offset_x,
            window_pos[1],
            window_pos[2],
        ];
        // As in Python, the handle is read from the last hand-reset step's
        // kinematics and the slide is set without a forward pass, so the
        // first observation shows the handle where the hand reset left it.
        self.handle_init = sim.site_xpos(self.handle_site);
        self.handle_init[0] += self.motion.handle_init_offset_x;
        sim.data.qpos_mut()[self.slide_qpos] = self.motion.initial_slide;
        sim.place_goal_site(self.goal_site);
        Ok(())
    }

    fn object_pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>) {
        (sim.site_xpos(self.handle_site).to_vec(), vec![0.0; 4])
    }

    fn evaluate(
        &mut self,
        sim: &Sim,
        _obs: &[f64; OBS_DIM],
        _action: &[f64; ACTION_DIM],
    ) -> Evaluation {
        let handle = sim.site_xpos(self.handle_site);
        let target = sim.target_pos;
        let handle_to_target = (handle[0] - target[0]).abs();
        let start_x = match self.motion.in_place_start {
            StartX::WindowBody => sim.obj_init_pos[0],
            StartX::Handle => self.handle_init[0],
        };
        let start_to_target = (start_x - target[0]).abs();
        let in_place = tolerance(
            handle_to_target,
            (0.0, TARGET_RADIUS),
            (start_to_target - TARGET_RADIUS).abs(),
            Sigmoid::LongTail,
        );

        let tcp_to_handle = dist(handle, sim.tcp_center());
        let tcp_init_to_handle = dist(self.handle_init, sim.init_tcp);
        let reach = tolerance(
            tcp_to_handle,
            (0.0, HANDLE_RADIUS),
            (tcp_init_to_handle - HANDLE_RADIUS).abs(),
            self.motion.reach_sigmoid,
        );
        Evaluation {
            reward: 10.0 * hamacher_product(reach, in_place),
            success: handle_to_target <= TARGET_RADIUS,
        }
    }
}
