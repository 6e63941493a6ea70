//! Where MetaWorld's MJCF assets live.
//!
//! `make setup` unpacks them from the metaworld 3.1.1 wheel, keeping the
//! wheel's layout because the XMLs include meshes and textures by relative
//! path. The folder can be overridden at run time with
//! `PROMPTLAM_METAWORLD_ASSETS`; otherwise the path baked in at build time
//! (from `.cargo/config.toml`) is used.

use std::path::PathBuf;

use crate::EnvError;

/// Name of the variable that overrides the asset folder.
pub const ASSETS_ENV: &str = "PROMPTLAM_METAWORLD_ASSETS";

/// The asset folder: the run-time override if set, else the build-time path.
pub fn assets_dir() -> Result<PathBuf, EnvError> {
    let path = std::env::var_os(ASSETS_ENV)
        .map(PathBuf::from)
        .or_else(|| option_env!("PROMPTLAM_METAWORLD_ASSETS").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(".deps/metaworld-assets"));
    if path.join("sawyer_xyz").is_dir() && path.join("scene").is_dir() {
        Ok(path)
    } else {
        Err(EnvError::AssetsMissing { path })
    }
}
