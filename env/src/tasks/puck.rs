//! The one-puck scene of reach, push and pick-place (`sawyer_*_v3.xml`): a
//! free body `obj` with geom `objGeom`, a `goal` site, and the same hand
//! bounds, hand start and puck start area.

use mujoco_rs::prelude::{MjModel, MjtObjBase};

use crate::EnvError;
use crate::sawyer::{Sim, TaskConfig, Vec3, lookup, object_goal_xy_distance};

/// Goal heights: in the air (reach, pick-place) or on the table (push).
pub const AIR_GOAL_Z: (f64, f64) = (0.05, 0.3);
pub const TABLE_GOAL_Z: (f64, f64) = (0.01, 0.02);

/// Least x/y distance from the puck's start to the goal; closer draws are
/// redrawn (MetaWorld's resampling loop).
pub const MIN_PUCK_TO_GOAL: f64 = 0.15;

/// Whether a reset vector (puck xyz, goal xyz) is far enough apart.
pub fn accepts(v: &[f64]) -> bool {
    object_goal_xy_distance(v) >= MIN_PUCK_TO_GOAL
}

/// The shared constants, with the goal's height range `goal_z`.
pub fn config(goal_z: (f64, f64)) -> TaskConfig {
    TaskConfig {
        hand_low: [-0.5, 0.40, 0.05],
        hand_high: [0.5, 1.0, 0.5],
        mocap_low: None,
        mocap_high: None,
        hand_init_pos: [0.0, 0.6, 0.2],
        random_reset_low: vec![-0.1, 0.6, 0.02, -0.1, 0.8, goal_z.0],
        random_reset_high: vec![0.1, 0.7, 0.02, 0.1, 0.9, goal_z.1],
        goal_low: [-0.1, 0.8, goal_z.0],
        goal_high: [0.1, 0.9, goal_z.1],
    }
}

/// Ids of the puck and the goal marker.
pub struct PuckScene {
    pub body: usize,
    pub geom: usize,
    pub goal_site: usize,
}

impl PuckScene {
    pub fn new(model: &MjModel) -> Result<Self, EnvError> {
        Ok(Self {
            body: lookup(model, MjtObjBase::mjOBJ_BODY, "obj")?,
            geom: lookup(model, MjtObjBase::mjOBJ_GEOM, "objGeom")?,
            goal_site: lookup(model, MjtObjBase::mjOBJ_SITE, "goal")?,
        })
    }

    /// Puts the puck at rest at `puck` and the goal (and its marker) at `goal`.
    pub fn place(&self, sim: &mut Sim, puck: Vec3, goal: Vec3) {
        sim.target_pos = goal;
        sim.obj_init_pos = puck;
        sim.set_obj_xyz(puck);
        sim.place_goal_site(self.goal_site);
    }

    /// The usual reset: hand to its start, then puck and goal from the reset
    /// vector as drawn.
    pub fn reset(&self, sim: &mut Sim, v: &[f64]) {
        sim.reset_hand(50);
        self.place(sim, [v[0], v[1], v[2]], [v[3], v[4], v[5]]);
    }

    pub fn pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>) {
        sim.body_geom_pose(self.body, self.geom)
    }
}
