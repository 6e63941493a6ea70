//! Errors of the env crate; each says what was wrong and what to do.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown task `{name}`; expected one of: {known}")]
    UnknownTask { name: String, known: String },

    #[error(
        "MetaWorld assets not found at {path}: run `make setup` in the repository root, \
         or set PROMPTLAM_METAWORLD_ASSETS to a folder holding `sawyer_xyz/` and `scene/`"
    )]
    AssetsMissing { path: PathBuf },

    #[error("could not load MuJoCo model {path}: {message}")]
    ModelLoad { path: PathBuf, message: String },

    #[error(
        "image size {width}x{height} exceeds the model's offscreen buffer {max_width}x{max_height}; \
         choose a smaller --img-size"
    )]
    ImageTooLarge {
        width: u32,
        height: u32,
        max_width: u32,
        max_height: u32,
    },

    #[error("datasets hold square images, got {width}x{height}")]
    NonSquareImage { width: u32, height: u32 },

    #[error("image size must be positive, got {width}x{height}")]
    ZeroImageSize { width: u32, height: u32 },

    #[error(
        "offscreen rendering failed: {0}; headless rendering needs EGL + Mesa \
         (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri, installed by `make setup`)"
    )]
    Render(String),

    #[error("task `{0}` has no task logic yet")]
    NotImplemented(&'static str),

    #[error("invalid action: {0}; an action is 4 finite numbers in [-1, 1] (dx, dy, dz, gripper)")]
    InvalidAction(String),

    #[error("invalid reset vector: {0}")]
    InvalidResetVector(String),

    #[error("the episode is over (truncated at the horizon) or never started: call reset first")]
    NeedsReset,

    #[error("invalid --distractors `{0}`; expected none, procedural or davis:PATH")]
    InvalidDistractors(String),

    #[error("DAVIS videos at {path}: {message}")]
    Davis { path: PathBuf, message: String },

    #[error("dataset {path}: {message}")]
    Dataset { path: PathBuf, message: String },

    #[error(
        "{path} already exists; choose another --out or move it away (it is never overwritten)"
    )]
    OutputExists { path: PathBuf },

    #[error(
        "found an unfinished collection in {path}: pass --resume to continue it, or delete that folder to start over"
    )]
    PartialCollection { path: PathBuf },

    #[error(
        "collection interrupted; finished episodes are kept in {path}: run again with --resume"
    )]
    Interrupted { path: PathBuf },

    #[error("benchmark: {message}")]
    Bench { message: String },

    #[error("could not write {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("could not encode {path}: {message}")]
    Encode { path: PathBuf, message: String },
}
