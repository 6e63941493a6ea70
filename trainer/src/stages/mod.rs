//! The training stages (LAPO/LAOM's three programs) and the run folder they
//! share: resolved config, metrics log, checkpoints.
//!
//! Checkpoints are crash-safe: each is written into a fresh folder that is
//! renamed into place, then `NAME.latest` (written atomically) points at it;
//! `--resume` loads the latest one. A killed run loses at most one interval.

pub mod bc;
pub mod decoder;
pub mod eval;
pub mod lam;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use tch::nn;

use crate::TrainerError;
use crate::config::Config;
use crate::io::write_atomic;
use crate::optim::AdamW;

/// Where a stage reports progress (a progress bar in the CLI).
pub trait StageProgress {
    fn start(&self, stage: &str, total_steps: usize, done: usize);
    fn step(&self, step: usize, loss: f64, probe_mse: f64);
    fn finish(&self);
}

/// Reports nothing.
pub struct Quiet;

impl StageProgress for Quiet {
    fn start(&self, _: &str, _: usize, _: usize) {}
    fn step(&self, _: usize, _: f64, _: f64) {}
    fn finish(&self) {}
}

/// One run's folder.
pub struct RunDir {
    root: PathBuf,
    resume: bool,
    checkpoint_every: usize,
    /// Stop (after a checkpoint) once this many steps are done in total.
    max_steps: Option<usize>,
    metrics: Mutex<Option<std::fs::File>>,
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> TrainerError + '_ {
    move |source| TrainerError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl RunDir {
    /// Opens `root` for a run of `config`: a new folder, or one holding a
    /// run with the same config (for its later stages, or to resume).
    pub fn open(
        root: &Path,
        config: &Config,
        resume: bool,
        checkpoint_every: usize,
        max_steps: Option<usize>,
    ) -> Result<Self, TrainerError> {
        let config_path = root.join("config.toml");
        if config_path.exists() {
            let saved = Config::load(&config_path)?;
            if &saved != config {
                return Err(TrainerError::Config(format!(
                    "{} holds a run with a different config; use the same --preset/--config/--set, or another --run-dir",
                    config_path.display()
                )));
            }
        } else {
            config.save(&config_path)?;
        }
        std::fs::create_dir_all(root.join("checkpoints")).map_err(io_err(root))?;
        Ok(Self {
            root: root.to_path_buf(),
            resume,
            checkpoint_every: checkpoint_every.max(1),
            max_steps,
            metrics: Mutex::new(None),
        })
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }

    pub fn checkpoint_due(&self, step: usize) -> bool {
        step.is_multiple_of(self.checkpoint_every) || self.max_steps.is_some_and(|m| step >= m)
    }

    /// Whether the stage should stop now (the `--max-steps` budget is spent).
    pub fn should_stop(&self, step: usize) -> bool {
        self.max_steps.is_some_and(|m| step >= m)
    }

    /// Saves weights and optimiser state of each (VarStore, optimiser) pair.
    pub fn save_checkpoint(
        &self,
        name: &str,
        step: usize,
        parts: &[(&nn::VarStore, &AdamW)],
    ) -> Result<(), TrainerError> {
        let dir = self.root.join("checkpoints");
        let final_dir = dir.join(format!("{name}-{step:09}"));
        let tmp_dir = dir.join(format!("{name}-{step:09}.tmp"));
        let _ = std::fs::remove_dir_all(&tmp_dir);
        std::fs::create_dir_all(&tmp_dir).map_err(io_err(&tmp_dir))?;
        for (i, (vs, opt)) in parts.iter().enumerate() {
            vs.save(tmp_dir.join(format!("weights{i}.ot")))?;
            opt.save(&tmp_dir.join(format!("optim{i}.ot")))?;
        }
        let _ = std::fs::remove_dir_all(&final_dir);
        std::fs::rename(&tmp_dir, &final_dir).map_err(io_err(&final_dir))?;
        let latest = dir.join(format!("{name}.latest"));
        let previous = std::fs::read_to_string(&latest).ok();
        write_atomic(&latest, format!("{name}-{step:09}").as_bytes())?;
        if let Some(prev) = previous.filter(|p| p.trim() != format!("{name}-{step:09}")) {
            let _ = std::fs::remove_dir_all(dir.join(prev.trim()));
        }
        Ok(())
    }

    /// Loads the stage's latest checkpoint and returns its step (0 when it
    /// has none). A checkpoint without `--resume` is an error, so finished
    /// work is never silently overwritten.
    pub fn resume_step(
        &self,
        name: &str,
        parts: &mut [(&mut nn::VarStore, &mut AdamW)],
    ) -> Result<usize, TrainerError> {
        let dir = self.root.join("checkpoints");
        let latest = dir.join(format!("{name}.latest"));
        if !latest.exists() {
            return Ok(0);
        }
        let folder = std::fs::read_to_string(&latest).map_err(io_err(&latest))?;
        let folder = folder.trim();
        if !self.resume {
            return Err(TrainerError::Config(format!(
                "stage `{name}` already has a checkpoint in {} ({folder}): pass --resume to continue it, or choose another --run-dir",
                self.root.display()
            )));
        }
        let step: usize = folder
            .rsplit('-')
            .next()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| {
                TrainerError::Config(format!(
                    "bad checkpoint pointer {}: `{folder}`",
                    latest.display()
                ))
            })?;
        for (i, (vs, opt)) in parts.iter_mut().enumerate() {
            vs.load(dir.join(folder).join(format!("weights{i}.ot")))?;
            opt.load(&dir.join(folder).join(format!("optim{i}.ot")))?;
        }
        tracing::info!(stage = name, step, "resumed from checkpoint");
        Ok(step)
    }

    /// Loads part `index` of stage `name`'s latest weights into `vs` (e.g.
    /// the trained LAM for the later stages).
    pub fn load_weights(
        &self,
        name: &str,
        index: usize,
        vs: &mut nn::VarStore,
    ) -> Result<(), TrainerError> {
        let dir = self.root.join("checkpoints");
        let latest = dir.join(format!("{name}.latest"));
        let folder = std::fs::read_to_string(&latest).map_err(|_| {
            TrainerError::Config(format!(
                "{} has no `{name}` checkpoint: run that stage first (or `trainer pipeline`)",
                self.root.display()
            ))
        })?;
        vs.load(dir.join(folder.trim()).join(format!("weights{index}.ot")))?;
        Ok(())
    }

    /// Appends one JSON line to `metrics.jsonl`.
    pub fn log_metrics(
        &self,
        stage: &str,
        step: usize,
        values: &[(&str, f64)],
    ) -> Result<(), TrainerError> {
        let path = self.root.join("metrics.jsonl");
        let mut line = serde_json::json!({ "stage": stage, "step": step });
        for (k, v) in values {
            line[*k] = serde_json::json!(v);
        }
        let mut guard = self.metrics.lock().unwrap_or_else(|p| p.into_inner());
        if guard.is_none() {
            *guard = Some(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&path)
                    .map_err(io_err(&path))?,
            );
        }
        if let Some(file) = guard.as_mut() {
            // One write per line, so a kill never leaves half a line joined to the next.
            file.write_all(format!("{line}\n").as_bytes())
                .map_err(io_err(&path))?;
        }
        Ok(())
    }

    /// Writes `value` as pretty JSON, atomically.
    pub fn write_json<T: serde::Serialize>(
        &self,
        name: &str,
        value: &T,
    ) -> Result<(), TrainerError> {
        let text =
            serde_json::to_vec_pretty(value).map_err(|e| TrainerError::Config(e.to_string()))?;
        write_atomic(&self.root.join(name), &text)
    }
}
