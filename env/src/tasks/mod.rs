//! The ten MT10 tasks (MetaWorld v3 names), the MJCF file each one loads,
//! and their task logic (one file per task, ported from metaworld 3.1.1's
//! `sawyer_*_v3.py` with the v2 rewards it uses by default).

mod button_press_topdown;
mod door_open;
mod drawer_close;
mod drawer_open;
mod peg_insert_side;
mod pick_place;
mod puck;
mod push;
mod reach;
mod window_close;
mod window_open;

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use mujoco_rs::prelude::MjModel;

use crate::sawyer::{SawyerEnv, TaskLogic};
use crate::{EnvError, assets};

/// One MT10 task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Task {
    Reach,
    Push,
    PickPlace,
    DoorOpen,
    DrawerOpen,
    DrawerClose,
    ButtonPressTopdown,
    PegInsertSide,
    WindowOpen,
    WindowClose,
}

impl Task {
    /// All ten, in MT10 order.
    pub const ALL: [Task; 10] = [
        Task::Reach,
        Task::Push,
        Task::PickPlace,
        Task::DoorOpen,
        Task::DrawerOpen,
        Task::DrawerClose,
        Task::ButtonPressTopdown,
        Task::PegInsertSide,
        Task::WindowOpen,
        Task::WindowClose,
    ];

    /// The v3 name, as on the command line and in dataset attributes.
    pub fn name(self) -> &'static str {
        match self {
            Task::Reach => "reach",
            Task::Push => "push",
            Task::PickPlace => "pick-place",
            Task::DoorOpen => "door-open",
            Task::DrawerOpen => "drawer-open",
            Task::DrawerClose => "drawer-close",
            Task::ButtonPressTopdown => "button-press-topdown",
            Task::PegInsertSide => "peg-insert-side",
            Task::WindowOpen => "window-open",
            Task::WindowClose => "window-close",
        }
    }

    /// The MJCF file under `sawyer_xyz/` (open/close variants share one).
    pub fn xml_file(self) -> &'static str {
        match self {
            Task::Reach => "sawyer_reach_v3.xml",
            Task::Push => "sawyer_push_v3.xml",
            Task::PickPlace => "sawyer_pick_place_v3.xml",
            Task::DoorOpen => "sawyer_door_pull.xml",
            Task::DrawerOpen | Task::DrawerClose => "sawyer_drawer.xml",
            Task::ButtonPressTopdown => "sawyer_button_press_topdown.xml",
            Task::PegInsertSide => "sawyer_peg_insertion_side.xml",
            Task::WindowOpen | Task::WindowClose => "sawyer_window_horizontal.xml",
        }
    }

    /// Full path of the task's MJCF file.
    pub fn xml_path(self) -> Result<PathBuf, EnvError> {
        Ok(assets::assets_dir()?
            .join("sawyer_xyz")
            .join(self.xml_file()))
    }

    /// Compiles the task's MuJoCo model.
    pub fn load_model(self) -> Result<MjModel, EnvError> {
        let path = self.xml_path()?;
        MjModel::from_xml(&path).map_err(|e| EnvError::ModelLoad {
            message: e.to_string(),
            path,
        })
    }
}

impl Task {
    /// A ready-to-reset env of this task.
    pub fn make_env(self) -> Result<SawyerEnv, EnvError> {
        let model = self.load_model()?;
        let logic: Box<dyn TaskLogic> = match self {
            Task::Reach => reach::logic(&model)?,
            Task::Push => push::logic(&model)?,
            Task::PickPlace => pick_place::logic(&model)?,
            Task::DoorOpen => door_open::logic(&model)?,
            Task::DrawerOpen => drawer_open::logic(&model)?,
            Task::DrawerClose => drawer_close::logic(&model)?,
            Task::ButtonPressTopdown => button_press_topdown::logic(&model)?,
            Task::PegInsertSide => peg_insert_side::logic(&model)?,
            Task::WindowOpen => window_open::logic(&model)?,
            Task::WindowClose => window_close::logic(&model)?,
        };
        SawyerEnv::new(model, logic)
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Task {
    type Err = EnvError;

    /// Accepts the v3 name (`pick-place`), with `_` for `-` and an optional
    /// `-v3` suffix, as MetaWorld spells them.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let norm = s.trim().to_ascii_lowercase().replace('_', "-");
        let norm = norm.strip_suffix("-v3").unwrap_or(&norm);
        Task::ALL
            .into_iter()
            .find(|t| t.name() == norm)
            .ok_or_else(|| EnvError::UnknownTask {
                name: s.to_string(),
                known: Task::ALL.map(Task::name).join(", "),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_accept_metaworld_spelling() {
        for t in Task::ALL {
            assert_eq!(t.name().parse::<Task>().unwrap(), t);
        }
        assert_eq!("pick_place-v3".parse::<Task>().unwrap(), Task::PickPlace);
    }

    #[test]
    fn unknown_task_error_lists_the_known_ones() {
        let err = "stack-blocks".parse::<Task>().unwrap_err().to_string();
        assert!(
            err.contains("stack-blocks") && err.contains("window-close"),
            "{err}"
        );
    }
}
