//! The Sawyer arm under mocap control: what every MT10 task shares.
//!
//! Semantics follow metaworld 3.1.1's `SawyerXYZEnv` (the reference; the
//! project's design brief, §3, lists what was checked): the 4-d action moves the mocap by 1/100 per unit
//! and drives the gripper with `ctrl = [a, -a]`; each step runs 5 physics
//! steps; the 39-d observation is hand xyz, normalised gripper opening, 14
//! padded object pos/quat values, the previous step's 18, and the goal.
//! Python runs `reset_model` twice per reset (once before and once after
//! `mj_resetData`); since `mj_resetData` clears all dynamic state and the
//! model edits are idempotent, one call after the reset gives the same state.

use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};

use crate::EnvError;
use crate::reward::{Sigmoid, hamacher_product, tolerance};

/// Physics steps per env step.
pub const FRAME_SKIP: usize = 5;
/// Task horizon: `step` reports truncation at this many steps.
pub const MAX_PATH_LENGTH: usize = 500;
/// Observation length.
pub const OBS_DIM: usize = 39;
/// Action length: xyz mocap deltas and gripper effort.
pub const ACTION_DIM: usize = 4;
/// Length of one frame of the observation (hand, gripper, objects).
pub const FRAME_DIM: usize = 18;
const OBJ_OBS_LEN: usize = 14;
const ACTION_SCALE: f64 = 1.0 / 100.0;
/// `_HAND_SPACE`: bounds the hand entries of the observation.
const HAND_SPACE: ([f64; 3], [f64; 3]) = ([-0.525, 0.348, -0.0525], [0.525, 1.025, 0.7]);
/// The mocap quaternion MetaWorld holds the hand at (w, x, y, z).
const HAND_QUAT: [f64; 4] = [1.0, 0.0, 1.0, 0.0];
/// MuJoCo 3.17's weld `eq_data` rows are 12 wide; MetaWorld writes these 11.
const WELD_RESET: [f64; 11] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0];

pub type Vec3 = [f64; 3];

/// Per-task constants (the Python env's `__init__`).
#[derive(Debug, Clone)]
pub struct TaskConfig {
    pub hand_low: Vec3,
    pub hand_high: Vec3,
    /// Bounds of the mocap target; the hand bounds when `None`.
    pub mocap_low: Option<Vec3>,
    pub mocap_high: Option<Vec3>,
    pub hand_init_pos: Vec3,
    /// The space reset vectors are drawn from (objects, then goal).
    pub random_reset_low: Vec<f64>,
    pub random_reset_high: Vec<f64>,
    /// Bounds the goal entries of a fully observable observation.
    pub goal_low: Vec3,
    pub goal_high: Vec3,
}

/// What `evaluate` says about a state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evaluation {
    pub reward: f64,
    pub success: bool,
}

/// Task-specific behaviour over the shared [`Sim`].
pub trait TaskLogic: Send {
    fn config(&self) -> &TaskConfig;

    /// Places objects and goal from `rand_vec` (already drawn), after the
    /// physics state has been reset; usually starts with `sim.reset_hand()`.
    fn reset_model(&mut self, sim: &mut Sim, rand_vec: &[f64]) -> Result<(), EnvError>;

    /// Whether a freshly drawn reset vector is usable (MetaWorld resamples
    /// some, e.g. reach needs the goal 15 cm from the object).
    fn accepts(&self, _rand_vec: &[f64]) -> bool {
        true
    }

    /// Object positions and quaternions (x, y, z, w), concatenated per object.
    fn object_pose(&self, sim: &Sim) -> (Vec<f64>, Vec<f64>);

    /// Reward and success of the current state (`obs` is the clipped
    /// observation, `action` the raw action given to `step`).
    fn evaluate(
        &mut self,
        sim: &Sim,
        obs: &[f64; OBS_DIM],
        action: &[f64; ACTION_DIM],
    ) -> Evaluation;
}

/// Ids of the arm's bodies and sites that every task reads.
#[derive(Debug, Clone, Copy)]
struct ArmIds {
    hand: usize,
    right_claw: usize,
    left_claw: usize,
    left_pad: usize,
    right_pad: usize,
    left_pad_geom: usize,
    right_pad_geom: usize,
    right_end_effector: usize,
    left_end_effector: usize,
    mocap: usize,
}

/// The physics state plus the reset-time quantities rewards refer to.
pub struct Sim {
    pub data: MjData<Box<MjModel>>,
    ids: ArmIds,
    mocap_low: Vec3,
    mocap_high: Vec3,
    pub hand_init_pos: Vec3,
    /// Tool centre after the hand reset.
    pub init_tcp: Vec3,
    pub obj_init_pos: Vec3,
    pub target_pos: Vec3,
    pub init_left_pad: Vec3,
    pub init_right_pad: Vec3,
}

impl Sim {
    fn new(mut model: Box<MjModel>, config: &TaskConfig) -> Result<Self, EnvError> {
        reset_mocap_welds(&mut model);
        let lookup = |kind, name| lookup(&model, kind, name);
        let mocap_body = lookup(MjtObjBase::mjOBJ_BODY, "mocap")?;
        let mocap =
            usize::try_from(model.body_mocapid()[mocap_body]).map_err(|_| EnvError::ModelLoad {
                path: "(compiled model)".into(),
                message: "body `mocap` is not a mocap body".into(),
            })?;
        let ids = ArmIds {
            hand: lookup(MjtObjBase::mjOBJ_BODY, "hand")?,
            right_claw: lookup(MjtObjBase::mjOBJ_BODY, "rightclaw")?,
            left_claw: lookup(MjtObjBase::mjOBJ_BODY, "leftclaw")?,
            left_pad: lookup(MjtObjBase::mjOBJ_BODY, "leftpad")?,
            right_pad: lookup(MjtObjBase::mjOBJ_BODY, "rightpad")?,
            left_pad_geom: lookup(MjtObjBase::mjOBJ_GEOM, "leftpad_geom")?,
            right_pad_geom: lookup(MjtObjBase::mjOBJ_GEOM, "rightpad_geom")?,
            right_end_effector: lookup(MjtObjBase::mjOBJ_SITE, "rightEndEffector")?,
            left_end_effector: lookup(MjtObjBase::mjOBJ_SITE, "leftEndEffector")?,
            mocap,
        };
        let mut data = MjData::new(model);
        data.forward();
        let mut sim = Sim {
            data,
            ids,
            mocap_low: config.mocap_low.unwrap_or(config.hand_low),
            mocap_high: config.mocap_high.unwrap_or(config.hand_high),
            hand_init_pos: config.hand_init_pos,
            init_tcp: [0.0; 3],
            obj_init_pos: [0.0; 3],
            target_pos: [0.0; 3],
            init_left_pad: [0.0; 3],
            init_right_pad: [0.0; 3],
        };
        sim.init_left_pad = sim.body_xpos(ids.left_pad);
        sim.init_right_pad = sim.body_xpos(ids.right_pad);
        sim.init_tcp = sim.tcp_center();
        Ok(sim)
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// Parameter edits of the model (positions of bodies and sites), as
    /// MetaWorld's `reset_model` does. Never changes sizes.
    pub fn model_mut(&mut self) -> &mut MjModel {
        // SAFETY: callers only write parameter arrays (body_pos, site_pos);
        // no size changes, so MjData stays consistent with the model.
        unsafe { self.data.model_mut() }
    }

    /// Id of a named object, or a model error naming it.
    pub fn id(&self, kind: MjtObjBase, name: &str) -> Result<usize, EnvError> {
        lookup(self.model(), kind, name)
    }

    /// First qpos address of a named joint.
    pub fn joint_qpos_adr(&self, name: &str) -> Result<usize, EnvError> {
        let id = self.id(MjtObjBase::mjOBJ_JOINT, name)?;
        Ok(self.model().jnt_qposadr()[id] as usize)
    }

    /// `data.body(name).xpos` (what Python's `get_body_com` returns).
    pub fn body_xpos(&self, body: usize) -> Vec3 {
        self.data.xpos()[body]
    }

    /// Body orientation (w, x, y, z), as MuJoCo stores it.
    pub fn body_xquat(&self, body: usize) -> [f64; 4] {
        self.data.xquat()[body]
    }

    pub fn site_xpos(&self, site: usize) -> Vec3 {
        self.data.site_xpos()[site]
    }

    /// A geom's orientation as (x, y, z, w), the way SciPy's
    /// `Rotation.from_matrix(xmat).as_quat()` gives it.
    pub fn geom_quat_xyzw(&self, geom: usize) -> [f64; 4] {
        matrix_to_quat_xyzw(&self.data.geom_xmat()[geom])
    }

    /// Pose of a one-geom object: its body's position and its geom's
    /// orientation (x, y, z, w), as most tasks report it.
    pub fn body_geom_pose(&self, body: usize, geom: usize) -> (Vec<f64>, Vec<f64>) {
        (
            self.body_xpos(body).to_vec(),
            self.geom_quat_xyzw(geom).to_vec(),
        )
    }

    /// Moves the goal marker (a model site) to `target_pos`.
    pub fn place_goal_site(&mut self, site: usize) {
        let target = self.target_pos;
        self.model_mut().site_pos_mut()[site] = target;
    }

    /// Midpoint of the two fingertips.
    pub fn tcp_center(&self) -> Vec3 {
        let r = self.site_xpos(self.ids.right_end_effector);
        let l = self.site_xpos(self.ids.left_end_effector);
        [
            (r[0] + l[0]) / 2.0,
            (r[1] + l[1]) / 2.0,
            (r[2] + l[2]) / 2.0,
        ]
    }

    pub fn left_pad(&self) -> Vec3 {
        self.body_xpos(self.ids.left_pad)
    }

    pub fn right_pad(&self) -> Vec3 {
        self.body_xpos(self.ids.right_pad)
    }

    /// Sets qpos/qvel and recomputes derived quantities (`set_state`).
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    /// Places the main free object (qpos 9..12) at rest (`_set_obj_xyz`).
    pub fn set_obj_xyz(&mut self, pos: Vec3) {
        self.set_joint_qpos(9, &pos, 9..15);
    }

    /// Writes `values` at qpos address `adr`, zeroes `qvel_zero`, and runs
    /// forward kinematics.
    pub fn set_joint_qpos(
        &mut self,
        adr: usize,
        values: &[f64],
        qvel_zero: std::ops::Range<usize>,
    ) {
        let mut qpos = self.data.qpos().to_vec();
        let mut qvel = self.data.qvel().to_vec();
        qpos[adr..adr + values.len()].copy_from_slice(values);
        qvel[qvel_zero].fill(0.0);
        self.set_state(&qpos, &qvel);
    }

    /// `do_simulation`: gripper controls, `n` physics steps, then the
    /// post-constraint pass gymnasium runs.
    pub fn do_simulation(&mut self, ctrl: [f64; 2], n: usize) {
        self.data.ctrl_mut()[..2].copy_from_slice(&ctrl);
        for _ in 0..n {
            self.data.step();
        }
        self.data.rne_post_constraint();
    }

    /// Drives the hand to `hand_init_pos` over `steps` steps with the gripper
    /// open, then records the tool centre (`_reset_hand`).
    pub fn reset_hand(&mut self, steps: usize) {
        let mocap = self.ids.mocap;
        for _ in 0..steps {
            self.data.mocap_pos_mut()[mocap] = self.hand_init_pos;
            self.data.mocap_quat_mut()[mocap] = HAND_QUAT;
            self.do_simulation([-1.0, 1.0], FRAME_SKIP);
        }
        self.init_tcp = self.tcp_center();
    }

    /// Moves the mocap by the clipped xyz action (`set_xyz_action`).
    fn set_xyz_action(&mut self, xyz: [f64; 3]) {
        let mocap = self.ids.mocap;
        let mut pos = self.data.mocap_pos()[mocap];
        for i in 0..3 {
            pos[i] = (pos[i] + xyz[i].clamp(-1.0, 1.0) * ACTION_SCALE)
                .clamp(self.mocap_low[i], self.mocap_high[i]);
        }
        self.data.mocap_pos_mut()[mocap] = pos;
        self.data.mocap_quat_mut()[mocap] = HAND_QUAT;
    }

    /// Hand, gripper opening and object poses: one 18-d frame.
    fn current_frame(&self, logic: &dyn TaskLogic) -> [f64; FRAME_DIM] {
        let mut frame = [0.0; FRAME_DIM];
        frame[..3].copy_from_slice(&self.body_xpos(self.ids.hand));
        let (r, l) = (
            self.body_xpos(self.ids.right_claw),
            self.body_xpos(self.ids.left_claw),
        );
        frame[3] = (dist(r, l) / 0.1).clamp(0.0, 1.0);
        let (pos, quat) = logic.object_pose(self);
        let mut at = 4;
        for (p, q) in pos.chunks_exact(3).zip(quat.chunks_exact(4)) {
            for &v in p.iter().chain(q) {
                if at < 4 + OBJ_OBS_LEN {
                    frame[at] = v;
                    at += 1;
                }
            }
        }
        frame
    }

    /// Whether both finger pads push on `geom` (`touching_object`).
    pub fn touching_object(&self, geom: usize) -> bool {
        // SAFETY: efc_force is read-only here and sized by the current nefc.
        let efc_force = unsafe { self.data.efc_force() };
        let pad_force = |pad: usize| -> f64 {
            self.data
                .contact()
                .iter()
                .filter(|c| {
                    (c.geom1 as usize == pad || c.geom2 as usize == pad)
                        && (c.geom1 as usize == geom || c.geom2 as usize == geom)
                })
                .filter_map(|c| efc_force.get(c.efc_address as usize))
                .sum()
        };
        pad_force(self.ids.left_pad_geom) > 0.0 && pad_force(self.ids.right_pad_geom) > 0.0
    }

    /// MetaWorld's reward for caging and grasping an object
    /// (`_gripper_caging_reward`).
    pub fn gripper_caging_reward(
        &self,
        action: &[f64; ACTION_DIM],
        obj_pos: Vec3,
        params: &Caging,
    ) -> f64 {
        let (left, right) = (self.left_pad(), self.right_pad());
        let caging_y_of = |pad_y: f64| {
            let to_obj = (pad_y - obj_pos[1]).abs();
            let to_init = (pad_y - self.obj_init_pos[1]).abs();
            let margin = (to_init - params.pad_success_thresh).abs();
            tolerance(
                to_obj,
                (params.obj_radius, params.pad_success_thresh),
                margin,
                Sigmoid::LongTail,
            )
        };
        let caging_y = hamacher_product(caging_y_of(left[1]), caging_y_of(right[1]));

        let tcp = self.tcp_center();
        let xz = |v: Vec3| [v[0], v[2]];
        let xz_dist =
            |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let xz_margin = xz_dist(xz(self.obj_init_pos), xz(self.init_tcp)) - params.xz_thresh;
        let caging_xz = tolerance(
            xz_dist(xz(tcp), xz(obj_pos)),
            (0.0, params.xz_thresh),
            xz_margin,
            Sigmoid::LongTail,
        );

        let effort = params.desired_gripper_effort;
        let gripper_closed = action[3].max(0.0).min(effort) / effort;
        let caging = hamacher_product(caging_y, caging_xz);
        let gripping = if caging > 0.97 { gripper_closed } else { 0.0 };
        let mut caging_and_gripping = hamacher_product(caging, gripping);
        match params.density {
            Density::Plain => {}
            Density::High => caging_and_gripping = (caging_and_gripping + caging) / 2.0,
            Density::Medium => {
                let tcp_to_obj = dist(obj_pos, tcp);
                let tcp_to_obj_init = dist(self.obj_init_pos, self.init_tcp);
                let reach_margin = (tcp_to_obj_init - params.object_reach_radius).abs();
                let reach = tolerance(
                    tcp_to_obj,
                    (0.0, params.object_reach_radius),
                    reach_margin,
                    Sigmoid::LongTail,
                );
                caging_and_gripping = (caging_and_gripping + reach) / 2.0;
            }
        }
        caging_and_gripping
    }
}

/// Parameters of [`Sim::gripper_caging_reward`].
#[derive(Debug, Clone, Copy)]
pub struct Caging {
    pub obj_radius: f64,
    pub pad_success_thresh: f64,
    pub object_reach_radius: f64,
    pub xz_thresh: f64,
    pub desired_gripper_effort: f64,
    pub density: Density,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Density {
    Plain,
    High,
    Medium,
}

/// Id of a named model object, or an error naming what is missing.
pub fn lookup(model: &MjModel, kind: MjtObjBase, name: &str) -> Result<usize, EnvError> {
    model
        .name_to_id(kind, name)
        .ok_or_else(|| EnvError::ModelLoad {
            path: "(compiled model)".into(),
            message: format!("no {kind:?} named `{name}`"),
        })
}

/// Horizontal distance between the object (`v[0..2]`) and the goal
/// (`v[3..5]`) of a reset vector; tasks redraw vectors that put them too close.
pub fn object_goal_xy_distance(v: &[f64]) -> f64 {
    ((v[0] - v[3]).powi(2) + (v[1] - v[4]).powi(2)).sqrt()
}

/// Euclidean distance.
pub fn dist(a: Vec3, b: Vec3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Rotation matrix (row-major) to quaternion (x, y, z, w), choosing the
/// branch by the largest of the diagonal and the trace, as SciPy does.
pub fn matrix_to_quat_xyzw(m: &[f64; 9]) -> [f64; 4] {
    let at = |r: usize, c: usize| m[3 * r + c];
    let trace = at(0, 0) + at(1, 1) + at(2, 2);
    let decision = [at(0, 0), at(1, 1), at(2, 2), trace];
    let choice = (0..4).fold(0, |best, i| {
        if decision[i] > decision[best] {
            i
        } else {
            best
        }
    });
    let mut q = [0.0; 4];
    if choice != 3 {
        let i = choice;
        let j = (i + 1) % 3;
        let k = (j + 1) % 3;
        q[i] = 1.0 - trace + 2.0 * at(i, i);
        q[j] = at(j, i) + at(i, j);
        q[k] = at(k, i) + at(i, k);
        q[3] = at(k, j) - at(j, k);
    } else {
        q[0] = at(2, 1) - at(1, 2);
        q[1] = at(0, 2) - at(2, 0);
        q[2] = at(1, 0) - at(0, 1);
        q[3] = 1.0 + trace;
    }
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    q.map(|v| v / norm)
}

fn reset_mocap_welds(model: &mut MjModel) {
    if model.ffi().nmocap == 0 {
        return;
    }
    let welds: Vec<usize> = model
        .eq_type()
        .iter()
        .enumerate()
        .filter(|(_, t)| **t == mujoco_rs::prelude::MjtEq::mjEQ_WELD)
        .map(|(i, _)| i)
        .collect();
    // SAFETY: overwrites parameters of existing weld rows; no size change.
    let eq_data = unsafe { model.eq_data_mut() };
    for i in welds {
        eq_data[i][..WELD_RESET.len()].copy_from_slice(&WELD_RESET);
    }
}

/// One `step`'s outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub obs: [f64; OBS_DIM],
    pub reward: f64,
    pub success: bool,
    /// The horizon was reached: reset before stepping again.
    pub truncated: bool,
}

/// A Sawyer env: the shared sim plus one task's logic.
pub struct SawyerEnv {
    sim: Sim,
    logic: Box<dyn TaskLogic>,
    prev_frame: [f64; FRAME_DIM],
    path_length: usize,
    /// MetaWorld's MT benchmarks show the goal; ML benchmarks hide it.
    partially_observable: bool,
    last_rand_vec: Vec<f64>,
    needs_reset: bool,
}

impl SawyerEnv {
    pub fn new(model: MjModel, logic: Box<dyn TaskLogic>) -> Result<Self, EnvError> {
        let sim = Sim::new(Box::new(model), logic.config())?;
        Ok(Self {
            sim,
            logic,
            prev_frame: [0.0; FRAME_DIM],
            path_length: 0,
            partially_observable: false,
            last_rand_vec: Vec::new(),
            needs_reset: true,
        })
    }

    pub fn set_partially_observable(&mut self, hidden_goal: bool) {
        self.partially_observable = hidden_goal;
    }

    pub fn sim(&self) -> &Sim {
        &self.sim
    }

    /// The model, for visual settings (see [`crate::FrameRenderer::new`]).
    pub fn model_mut(&mut self) -> &mut MjModel {
        self.sim.model_mut()
    }

    /// The physics data, e.g. for rendering.
    pub fn data_mut(&mut self) -> &mut MjData<Box<MjModel>> {
        &mut self.sim.data
    }

    pub fn config(&self) -> &TaskConfig {
        self.logic.config()
    }

    /// Steps taken since the last reset.
    pub fn path_length(&self) -> usize {
        self.path_length
    }

    /// The reset vector of the current episode (objects, then goal).
    pub fn rand_vec(&self) -> &[f64] {
        &self.last_rand_vec
    }

    /// Resets with a reset vector drawn from the task's space by `draw`
    /// (uniform in `[0, 1)`), redrawing until the task accepts it.
    pub fn reset(&mut self, mut draw: impl FnMut() -> f64) -> Result<[f64; OBS_DIM], EnvError> {
        let (low, high) = (
            self.config().random_reset_low.clone(),
            self.config().random_reset_high.clone(),
        );
        for _ in 0..10_000 {
            let v: Vec<f64> = low
                .iter()
                .zip(&high)
                .map(|(l, h)| l + (h - l) * draw())
                .collect();
            if self.logic.accepts(&v) {
                return self.reset_to(&v);
            }
        }
        Err(EnvError::InvalidResetVector(
            "no acceptable reset vector in 10000 draws".into(),
        ))
    }

    /// Resets to the given reset vector (e.g. one taken from Python MetaWorld).
    pub fn reset_to(&mut self, rand_vec: &[f64]) -> Result<[f64; OBS_DIM], EnvError> {
        let want = self.config().random_reset_low.len();
        if rand_vec.len() != want {
            return Err(EnvError::InvalidResetVector(format!(
                "expected {want} values, got {}",
                rand_vec.len()
            )));
        }
        if rand_vec.iter().any(|v| !v.is_finite()) {
            return Err(EnvError::InvalidResetVector(
                "contains NaN or infinity".into(),
            ));
        }
        self.path_length = 0;
        self.sim.data.reset();
        self.logic.reset_model(&mut self.sim, rand_vec)?;
        self.last_rand_vec = rand_vec.to_vec();
        let frame = self.sim.current_frame(self.logic.as_ref());
        // `reset_model` moves model parameters (the goal site, as MetaWorld
        // does) after its last forward pass, so the data's derived poses
        // (`site_xpos`, ...) would still show the previous episode's goal, and
        // frame 0 (rendered from them) would depend on what ran before on
        // this env. The observation above is taken first, as in MetaWorld;
        // the pass changes neither qpos nor qvel, so physics is untouched.
        self.sim.data.forward();
        self.prev_frame = frame;
        self.needs_reset = false;
        Ok(self.assemble(frame, frame))
    }

    /// One env step with a 4-d action in [-1, 1] (xyz are clipped; the
    /// gripper effort is clamped by the actuator's control range).
    pub fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        let action: [f64; ACTION_DIM] = action.try_into().map_err(|_| {
            EnvError::InvalidAction(format!(
                "expected {ACTION_DIM} values, got {}",
                action.len()
            ))
        })?;
        if action.iter().any(|v| !v.is_finite()) {
            return Err(EnvError::InvalidAction(format!(
                "contains NaN or infinity: {action:?}"
            )));
        }
        if self.needs_reset {
            return Err(EnvError::NeedsReset);
        }
        self.sim.set_xyz_action([action[0], action[1], action[2]]);
        self.sim.do_simulation([action[3], -action[3]], FRAME_SKIP);
        self.path_length += 1;
        self.sim.data.forward();
        let frame = self.sim.current_frame(self.logic.as_ref());
        let mut obs = self.assemble(frame, self.prev_frame);
        self.prev_frame = frame;
        self.clip_obs(&mut obs);
        let eval = self.logic.evaluate(&self.sim, &obs, &action);
        let truncated = self.path_length >= MAX_PATH_LENGTH;
        self.needs_reset = truncated;
        Ok(Step {
            obs,
            reward: eval.reward,
            success: eval.success,
            truncated,
        })
    }

    fn assemble(&self, frame: [f64; FRAME_DIM], prev: [f64; FRAME_DIM]) -> [f64; OBS_DIM] {
        let mut obs = [0.0; OBS_DIM];
        obs[..FRAME_DIM].copy_from_slice(&frame);
        obs[FRAME_DIM..2 * FRAME_DIM].copy_from_slice(&prev);
        if !self.partially_observable {
            obs[2 * FRAME_DIM..].copy_from_slice(&self.sim.target_pos);
        }
        obs
    }

    /// Clips to the observation space's bounds, as `step` does in Python.
    fn clip_obs(&self, obs: &mut [f64; OBS_DIM]) {
        let (lo, hi) = HAND_SPACE;
        for base in [0, FRAME_DIM] {
            for i in 0..3 {
                obs[base + i] = obs[base + i].clamp(lo[i], hi[i]);
            }
            obs[base + 3] = obs[base + 3].clamp(-1.0, 1.0);
        }
        let cfg = self.config();
        for i in 0..3 {
            let (l, h) = if self.partially_observable {
                (0.0, 0.0)
            } else {
                (cfg.goal_low[i], cfg.goal_high[i])
            };
            obs[2 * FRAME_DIM + i] = obs[2 * FRAME_DIM + i].clamp(l, h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_actions_and_reset_vectors_are_refused_with_the_reason() {
        let mut env = crate::Task::Reach.make_env().unwrap();
        assert!(matches!(env.step(&[0.0; 4]), Err(EnvError::NeedsReset)));
        let err = env.reset_to(&[0.0; 2]).unwrap_err().to_string();
        assert!(err.contains("expected 6 values, got 2"), "{err}");
        env.reset_to(&[0.0, 0.6, 0.02, 0.0, 0.85, 0.2]).unwrap();
        let err = env.step(&[0.0; 3]).unwrap_err().to_string();
        assert!(err.contains("expected 4 values, got 3"), "{err}");
        let err = env
            .step(&[0.0, f64::NAN, 0.0, 0.0])
            .unwrap_err()
            .to_string();
        assert!(err.contains("NaN"), "{err}");
        // A refused action changes nothing: the next good step is step 1.
        env.step(&[0.0; 4]).unwrap();
        assert_eq!(env.path_length(), 1);
    }

    #[test]
    fn episodes_truncate_at_the_horizon() {
        let mut env = crate::Task::Reach.make_env().unwrap();
        env.reset_to(&[0.0, 0.6, 0.02, 0.0, 0.85, 0.2]).unwrap();
        for t in 1..=MAX_PATH_LENGTH {
            assert_eq!(env.step(&[0.0; 4]).unwrap().truncated, t == MAX_PATH_LENGTH);
        }
        assert!(matches!(env.step(&[0.0; 4]), Err(EnvError::NeedsReset)));
    }

    #[test]
    fn quaternion_of_identity_and_of_a_half_turn() {
        let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        assert_eq!(matrix_to_quat_xyzw(&id), [0.0, 0.0, 0.0, 1.0]);
        // 180 degrees about z: the diagonal branch, x/y/z form.
        let rz = [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0];
        let q = matrix_to_quat_xyzw(&rz);
        assert!(
            (q[2].abs() - 1.0).abs() < 1e-12 && q[3].abs() < 1e-12,
            "{q:?}"
        );
    }
}
