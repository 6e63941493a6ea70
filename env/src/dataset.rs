//! Trajectory datasets in HDF5, in the LAOM layout.
//!
//! ```text
//! /                       attrs: format, format_version, task, seed, img_size,
//!                                camera, distractors, distractors_enabled,
//!                                episode_steps, action_noise
//! /unlabeled/traj_00000/  obs        u8  [T+1, H, W, 3]  (with distractors, if any)
//!                         obs_clean  u8  [T+1, H, W, 3]  (the twin: same step, no distractors)
//!                         states     f32 [T+1, 39]
//!                         actions    f32 [T, 4]
//!                         rewards    f32 [T]
//!                         success    u8  [T]
//!                         attrs: episode_seed, solved
//! /labeled/traj_00000/    the same, for the few action-labelled trajectories
//! ```
//! Observation `t` is the frame before action `t`; frame stacks at an
//! episode's start repeat frame 0 (the reader's concern, not stored).

use std::path::Path;

use hdf5::types::VarLenUnicode;

use crate::EnvError;
use crate::sawyer::{ACTION_DIM, OBS_DIM};

/// Written to `format`; readers check it.
pub const FORMAT: &str = "promptlam-laom";
pub const FORMAT_VERSION: u32 = 1;

/// The two splits of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Split {
    /// The large action-free part (actions are stored for probing only).
    Unlabeled,
    /// The few trajectories whose actions train the decoder.
    Labeled,
}

impl Split {
    pub const ALL: [Split; 2] = [Split::Unlabeled, Split::Labeled];

    pub fn name(self) -> &'static str {
        match self {
            Split::Unlabeled => "unlabeled",
            Split::Labeled => "labeled",
        }
    }
}

/// One recorded trajectory of `len` steps.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub episode_seed: u64,
    pub img_size: u32,
    pub obs: Vec<u8>,
    pub obs_clean: Vec<u8>,
    pub states: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub success: Vec<u8>,
}

impl Episode {
    /// Number of actions (the episode has `len() + 1` observations).
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Whether the task was solved at any step.
    pub fn solved(&self) -> bool {
        self.success.iter().any(|s| *s != 0)
    }
}

/// File-level attributes.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetInfo {
    pub task: String,
    pub seed: u64,
    pub img_size: u32,
    pub camera: String,
    pub distractors: String,
    pub distractors_enabled: bool,
    pub episode_steps: u32,
    pub action_noise: f64,
}

fn h5_err(path: &Path) -> impl Fn(hdf5::Error) -> EnvError + '_ {
    move |e| EnvError::Dataset {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn text(s: &str) -> Result<VarLenUnicode, hdf5::Error> {
    s.parse::<VarLenUnicode>()
        .map_err(|e| hdf5::Error::from(e.to_string().as_str()))
}

/// Writes a text attribute (variable-length UTF-8), as every text here is.
pub fn write_text(loc: &hdf5::Location, name: &str, value: &str) -> hdf5::Result<()> {
    loc.new_attr::<VarLenUnicode>()
        .create(name)?
        .write_scalar(&text(value)?)
}

fn read_text(loc: &hdf5::Location, name: &str) -> hdf5::Result<String> {
    Ok(loc
        .attr(name)?
        .read_scalar::<VarLenUnicode>()?
        .as_str()
        .to_string())
}

/// Writes the file attributes.
pub fn write_info(file: &hdf5::File, info: &DatasetInfo) -> hdf5::Result<()> {
    write_text(file, "format", FORMAT)?;
    file.new_attr::<u32>()
        .create("format_version")?
        .write_scalar(&FORMAT_VERSION)?;
    write_text(file, "task", &info.task)?;
    file.new_attr::<u64>()
        .create("seed")?
        .write_scalar(&info.seed)?;
    file.new_attr::<u32>()
        .create("img_size")?
        .write_scalar(&info.img_size)?;
    write_text(file, "camera", &info.camera)?;
    write_text(file, "distractors", &info.distractors)?;
    file.new_attr::<u8>()
        .create("distractors_enabled")?
        .write_scalar(&u8::from(info.distractors_enabled))?;
    file.new_attr::<u32>()
        .create("episode_steps")?
        .write_scalar(&info.episode_steps)?;
    file.new_attr::<f64>()
        .create("action_noise")?
        .write_scalar(&info.action_noise)
}

/// Reads and checks the file attributes.
pub fn read_info(path: &Path, file: &hdf5::File) -> Result<DatasetInfo, EnvError> {
    let err = h5_err(path);
    let format = read_text(file, "format").map_err(&err)?;
    let version: u32 = file
        .attr("format_version")
        .and_then(|a| a.read_scalar())
        .map_err(&err)?;
    if format != FORMAT || version != FORMAT_VERSION {
        return Err(EnvError::Dataset {
            path: path.to_path_buf(),
            message: format!(
                "format {format} v{version}, expected {FORMAT} v{FORMAT_VERSION}; re-collect it with this version"
            ),
        });
    }
    let scalar = |name: &str| file.attr(name).map_err(&err);
    Ok(DatasetInfo {
        task: read_text(file, "task").map_err(&err)?,
        seed: scalar("seed")?.read_scalar().map_err(&err)?,
        img_size: scalar("img_size")?.read_scalar().map_err(&err)?,
        camera: read_text(file, "camera").map_err(&err)?,
        distractors: read_text(file, "distractors").map_err(&err)?,
        distractors_enabled: scalar("distractors_enabled")?
            .read_scalar::<u8>()
            .map_err(&err)?
            != 0,
        episode_steps: scalar("episode_steps")?.read_scalar().map_err(&err)?,
        action_noise: scalar("action_noise")?.read_scalar().map_err(&err)?,
    })
}

/// Name of trajectory `index`'s group.
pub fn traj_name(index: usize) -> String {
    format!("traj_{index:05}")
}

/// Writes one episode as a group (frames chunked per step and compressed).
pub fn write_episode(parent: &hdf5::Group, name: &str, ep: &Episode) -> hdf5::Result<()> {
    let g = parent.create_group(name)?;
    let (n, s) = (ep.len(), ep.img_size as usize);
    for (key, frames) in [("obs", &ep.obs), ("obs_clean", &ep.obs_clean)] {
        g.new_dataset::<u8>()
            .shape([n + 1, s, s, 3])
            .chunk([1, s, s, 3])
            .deflate(4)
            .create(key)?
            .write_raw(frames.as_slice())?;
    }
    g.new_dataset::<f32>()
        .shape([n + 1, OBS_DIM])
        .create("states")?
        .write_raw(ep.states.as_slice())?;
    g.new_dataset::<f32>()
        .shape([n, ACTION_DIM])
        .create("actions")?
        .write_raw(ep.actions.as_slice())?;
    g.new_dataset::<f32>()
        .shape([n])
        .create("rewards")?
        .write_raw(ep.rewards.as_slice())?;
    g.new_dataset::<u8>()
        .shape([n])
        .create("success")?
        .write_raw(ep.success.as_slice())?;
    g.new_attr::<u64>()
        .create("episode_seed")?
        .write_scalar(&ep.episode_seed)?;
    g.new_attr::<u8>()
        .create("solved")?
        .write_scalar(&u8::from(ep.solved()))
}

/// Reads one episode group.
pub fn read_episode(group: &hdf5::Group) -> hdf5::Result<Episode> {
    let obs_ds = group.dataset("obs")?;
    let shape = obs_ds.shape();
    let img_size = shape.get(1).copied().unwrap_or(0) as u32;
    Ok(Episode {
        episode_seed: group.attr("episode_seed")?.read_scalar()?,
        img_size,
        obs: obs_ds.read_raw()?,
        obs_clean: group.dataset("obs_clean")?.read_raw()?,
        states: group.dataset("states")?.read_raw()?,
        actions: group.dataset("actions")?.read_raw()?,
        rewards: group.dataset("rewards")?.read_raw()?,
        success: group.dataset("success")?.read_raw()?,
    })
}

/// A file's trajectories, sorted by name, for one split.
pub fn episode_names(
    path: &Path,
    file: &hdf5::File,
    split: Split,
) -> Result<Vec<String>, EnvError> {
    let err = h5_err(path);
    if !file.link_exists(split.name()) {
        return Ok(Vec::new());
    }
    let mut names = file
        .group(split.name())
        .and_then(|g| g.member_names())
        .map_err(err)?;
    names.sort();
    Ok(names)
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn tiny_episode(seed: u64, len: usize) -> Episode {
        let s = 4;
        Episode {
            episode_seed: seed,
            img_size: s as u32,
            obs: (0..(len + 1) * s * s * 3)
                .map(|i| (i % 251) as u8)
                .collect(),
            obs_clean: vec![7; (len + 1) * s * s * 3],
            states: (0..(len + 1) * OBS_DIM).map(|i| i as f32 * 0.5).collect(),
            actions: (0..len * ACTION_DIM).map(|i| i as f32 / 10.0).collect(),
            rewards: (0..len).map(|i| i as f32).collect(),
            success: (0..len).map(|i| u8::from(i + 1 == len)).collect(),
        }
    }

    #[test]
    fn episode_and_info_round_trip() {
        let path = std::env::temp_dir().join(format!("ds-rt-{}.h5", std::process::id()));
        let info = DatasetInfo {
            task: "push".into(),
            seed: 3,
            img_size: 4,
            camera: "moved-back".into(),
            distractors: "procedural".into(),
            distractors_enabled: true,
            episode_steps: 5,
            action_noise: 0.1,
        };
        let ep = tiny_episode(11, 5);
        {
            let file = hdf5::File::create(&path).unwrap();
            write_info(&file, &info).unwrap();
            let split = file.create_group("labeled").unwrap();
            write_episode(&split, &traj_name(0), &ep).unwrap();
        }
        let file = hdf5::File::open(&path).unwrap();
        assert_eq!(read_info(&path, &file).unwrap(), info);
        assert_eq!(
            episode_names(&path, &file, Split::Labeled).unwrap(),
            vec!["traj_00000"]
        );
        assert!(
            episode_names(&path, &file, Split::Unlabeled)
                .unwrap()
                .is_empty()
        );
        let back = read_episode(&file.group("labeled/traj_00000").unwrap()).unwrap();
        assert_eq!(back, ep);
        assert!(back.solved());
        std::fs::remove_file(&path).unwrap();
    }
}
