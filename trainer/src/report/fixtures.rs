//! Run folders written by hand for the report's tests.

use std::path::{Path, PathBuf};

pub(crate) struct TempDir(pub(crate) PathBuf);

impl TempDir {
    pub(crate) fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("report-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub(crate) fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

/// A run folder as `train-lam` leaves it.
pub(crate) fn fake_run(dir: &Path, lam: &str, seed: u64, summary: &str, metrics: &str) {
    write(
        &dir.join("config.toml"),
        &format!("[general]\nseed = {seed}\nframe_stack = 4\n\n[lam]\n{lam}\n"),
    );
    write(&dir.join("lam_summary.json"), summary);
    write(&dir.join("metrics.jsonl"), metrics);
}

pub(crate) fn metrics(steps: impl Iterator<Item = u64>, mse: impl Fn(u64) -> f64) -> String {
    steps
        .map(|s| format!("{{\"stage\":\"lam\",\"step\":{s},\"fdm_loss\":1.0,\"probe_mse\":{},\"lr\":0.0001}}\n", mse(s)))
        .collect()
}
