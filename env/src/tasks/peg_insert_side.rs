//! peg-insert-side-v3: pick up a peg and push its head sideways into the
//! hole of a box.

use crate::EnvError;
use crate::reward::{Sigmoid, hamacher_product, rect_prism_tolerance, tolerance};
use crate::sawyer::{
    ACTION_DIM, Caging, Density, Evaluation, OBS_DIM, Sim, TaskConfig, TaskLogic, Vec3, dist,
    lookup, matrix_to_quat_xyzw, object_goal_xy_distance,
};
use mujoco_rs::prelude::{MjModel, MjtObjBase};

/// Within this (scaled) distance of the hole the peg counts as inserted.
const TARGET_RADIUS: f64 = 0.07;
/// Least x/y distance from the peg's start to the box; closer draws are
/// redrawn.
const MIN_PEG_TO_BOX: f64 = 0.1;
/// The hole, relative to the box body.
const HOLE_OFFSET: Vec3 = [0.03, 0.0, 0.13];
/// Weights of the head-to-hole error: y and z count double, so the peg
/// has to be lifted and lined up before it is pushed in.
const HOLE_ERROR_SCALE: Vec3 = [1.0, 2.0, 2.0];
/// Being this close to the peg, open, with the peg lifted counts as holding it.
const HOLD_RADIUS: f64 = 0.08;

const PEG_CAGING: Caging = Caging {
    obj_radius: 0.0075,
    pad_success_thresh: 0.03,
    object_reach_radius: 0.01,
    xz_thresh: 0.005,
    desired_gripper_effort: 1.0,
    density: Density::High,
};

/// The task logic, boxed for [`crate::Task::make_env`].
pub fn logic(model: &MjModel) -> Result<Box<dyn TaskLogic>, EnvError> {
    Ok(Box::new(PegInsertSide::new(model)?))
}

pub struct PegInsertSide {
    config: TaskConfig,
    box_body: usize,
    goal_site: usize,
    peg_grasp_site: usize,
    peg_head_site: usize,
    /// Corners (bottom right, top left) of the two boxes below the hole the
    /// head must stay out of.
    collision_boxes: [(usize, usize); 2],
    /// Where the peg head was after the hand reset.
    peg_head_init: Vec3,
}

impl PegInsertSide {
    pub fn new(sim_model: &MjModel) -> Result<Self, EnvError> {
        let id = |kind, name| lookup(sim_model, kind, name);
        let site = |name| id(MjtObjBase::mjOBJ_SITE, name);
        let goal_low = [-0.35, 0.4, -0.001];
        let goal_high = [-0.25, 0.7, 0.001];
        let hole = |box_pos: Vec3| std::array::from_fn(|i| box_pos[i] + HOLE_OFFSET[i]);
        Ok(Self {
            config: TaskConfig {
                hand_low: [-0.5, 0.40, 0.05],
                hand_high: [0.5, 1.0, 0.5],
                mocap_low: None,
                mocap_high: None,
                hand_init_pos: [0.0, 0.6, 0.2],
                random_reset_low: [[0.0, 0.5, 0.02], goal_low].concat(),
                random_reset_high: [[0.2, 0.7, 0.02], goal_high].concat(),
                goal_low: hole(goal_low),
                goal_high: hole(goal_high),
            },
            box_body: id(MjtObjBase::mjOBJ_BODY, "box")?,
            goal_site: site("goal")?,
            peg_grasp_site: site("pegGrasp")?,
            peg_head_site: site("pegHead")?,
            collision_boxes: [
                (
                    site("bottom_right_corner_collision_box_1")?,
                    site("top_left_corner_collision_box_1")?,
                ),
                (
                    site("bottom_right_corner_collision_box_2")?,
                    site("top_left_corner_collision_box_2")?,
                ),
            ],
            peg_head_init: [0.0; 3],
        })
    }

    /// Scaled distance from the peg head at `head` to the hole.
    fn head_to_hole(head: Vec3, hole: Vec3) -> f64 {
        (0..3)
            .map(|i| ((head[i] - hole[i]) * HOLE_ERROR_SCALE[i]).powi(2))
            .sum::<f64>()
            .sqrt()
    }
}

impl TaskLogic for PegInsertSide {
    fn config(&self) -> &TaskConfig {
        &self.config
    }

    fn accepts(&self, v: &[f64]) -> bool {
        object_goal_xy_distance(v) >= MIN_PEG_TO_BOX
    }

    fn reset_model(&mut self, sim: &mut Sim, v: &[f64]) -> Result<(), EnvError> {
        let box_pos = [v[3], v[4], v[5]];
        // MetaWorld resets the model twice per episode; in the pass whose
        // state survives, the box already stands at its new place while the
        // hand resets, so it is moved before the hand reset here.
        sim.model_mut().body_pos_mut()[self.box_body] = box_pos;
        sim.reset_hand(50);
        sim.obj_init_pos = [v[0], v[1], v[2]];
        self.peg_head_init = sim.site_xpos(self.peg_head_site);
        sim.set_obj_xyz(sim.obj_init_pos);
        sim.target_pos = std::array::from_fn(|i| box_pos[i] + HOLE_OFFSET[i]);
        sim.place_goal_site(self.goal_site);
        Ok(())
    }

    fn object_pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>) {
        (
            sim.site_xpos(self.peg_grasp_site).to_vec(),
            matrix_to_quat_xyzw(&sim.data.site_xmat()[self.peg_grasp_site]).to_vec(),
        )
    }

    fn evaluate(
        &mut self,
        sim: &Sim,
        obs: &[f64; OBS_DIM],
        action: &[f64; ACTION_DIM],
    ) -> Evaluation {
        let peg: Vec3 = [obs[4], obs[5], obs[6]];
        let gripper_opening = obs[3];
        let head = sim.site_xpos(self.peg_head_site);
        let tcp_to_peg = dist(peg, sim.tcp_center());
        let head_to_hole = Self::head_to_hole(head, sim.target_pos);
        let in_place = tolerance(
            head_to_hole,
            (0.0, TARGET_RADIUS),
            Self::head_to_hole(self.peg_head_init, sim.target_pos),
            Sigmoid::LongTail,
        );
        let [below_1, below_2] = self.collision_boxes.map(|(bottom_right, top_left)| {
            rect_prism_tolerance(head, sim.site_xpos(bottom_right), sim.site_xpos(top_left))
        });
        let in_place = hamacher_product(in_place, hamacher_product(below_2, below_1));

        let holding = tcp_to_peg < HOLD_RADIUS
            && gripper_opening > 0.0
            && peg[2] - 0.01 > sim.obj_init_pos[2];
        let grasped = if holding {
            1.0
        } else {
            sim.gripper_caging_reward(action, peg, &PEG_CAGING)
        };
        let mut reward = hamacher_product(grasped, in_place);
        if holding {
            reward += 1.0 + 5.0 * in_place;
        }
        if head_to_hole <= TARGET_RADIUS {
            reward = 10.0;
        }
        Evaluation {
            reward,
            success: head_to_hole <= TARGET_RADIUS,
        }
    }
}
