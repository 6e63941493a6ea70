//! The scripted expert policies of metaworld 3.1.1 (`policies/sawyer_*_v3_policy.py`),
//! one file per task. They read only the 39-d observation, as in Python.

mod button_press_topdown;
mod door_open;
mod drawer_close;
mod drawer_open;
mod peg_insert_side;
mod pick_place;
mod push;
mod reach;
mod window_close;
mod window_open;

use crate::sawyer::{ACTION_DIM, OBS_DIM, Vec3};
use crate::{EnvError, Task};

/// A policy from observations to 4-d actions.
pub trait Expert: Send {
    fn act(&mut self, obs: &[f64; OBS_DIM]) -> [f64; ACTION_DIM];
}

/// The scripted expert of a task.
pub fn expert_for(task: Task) -> Result<Box<dyn Expert>, EnvError> {
    match task {
        Task::Reach => reach::expert(),
        Task::Push => push::expert(),
        Task::PickPlace => pick_place::expert(),
        Task::DoorOpen => door_open::expert(),
        Task::DrawerOpen => drawer_open::expert(),
        Task::DrawerClose => drawer_close::expert(),
        Task::ButtonPressTopdown => button_press_topdown::expert(),
        Task::PegInsertSide => peg_insert_side::expert(),
        Task::WindowOpen => window_open::expert(),
        Task::WindowClose => window_close::expert(),
    }
}

/// `move(from, to, p)`: a proportional step towards `to`.
pub fn move_towards(from: Vec3, to: Vec3, p: f64) -> Vec3 {
    [
        p * (to[0] - from[0]),
        p * (to[1] - from[1]),
        p * (to[2] - from[2]),
    ]
}

/// Assembles an action the way Python's `Action` does: float32 values.
pub fn action(delta: Vec3, grab_effort: f64) -> [f64; ACTION_DIM] {
    [delta[0], delta[1], delta[2], grab_effort].map(|v| v as f32 as f64)
}

/// Slices of the observation the experts read.
pub fn hand_pos(obs: &[f64; OBS_DIM]) -> Vec3 {
    [obs[0], obs[1], obs[2]]
}

pub fn gripper_opening(obs: &[f64; OBS_DIM]) -> f64 {
    obs[3]
}

/// The first object's position (obs[4..7]).
pub fn obj_pos(obs: &[f64; OBS_DIM]) -> Vec3 {
    [obs[4], obs[5], obs[6]]
}

/// The second object's position (obs[11..14]).
pub fn obj2_pos(obs: &[f64; OBS_DIM]) -> Vec3 {
    [obs[11], obs[12], obs[13]]
}

pub fn goal_pos(obs: &[f64; OBS_DIM]) -> Vec3 {
    [obs[36], obs[37], obs[38]]
}
