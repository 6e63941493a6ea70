//! The training stages (LAPO/LAOM's three programs) and the run folder they
//! share: resolved config, metrics log, checkpoints.
//!
//! Checkpoints are crash-safe: each is written into a fresh folder that is
//! renamed into place, then `NAME.latest` (written atomically) points at it;
//! `--resume` loads the latest one. A killed run loses at most one interval.
//! A checkpoint also holds the [`StageState`] the stage's summary needs, so a
//! run killed after its last checkpoint (e.g. during the final evaluation)
//! resumes to the same summary; resuming also drops the metrics lines logged
//! after the checkpoint, so every step appears once in `metrics.jsonl`.

pub mod bc;
pub mod decoder;
pub mod eval;
pub mod lam;
pub mod train_loop;
pub mod univla;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use tch::{Device, nn};

use crate::TrainerError;
use crate::config::{Config, Method};
use crate::data::Trajectories;
use crate::io::write_atomic;
use crate::optim::AdamW;
use crate::run_folder::{self, LamSummary};

/// Trains the latent action model `config`'s method names on the unlabelled
/// split of `data`, into `run`: UniVLA's two models ([`univla::train`]) or
/// one LAPO-style LAM ([`lam::train`]).
pub fn train_lam(
    config: &Config,
    data: Arc<Trajectories>,
    run: &RunDir,
    device: Device,
    progress: &dyn StageProgress,
) -> Result<LamSummary, TrainerError> {
    match config.method()? {
        Method::Univla { .. } => univla::train(config, data, run, device, progress),
        _ => lam::train(config, data, run, device, progress),
    }
}

/// Where a stage reports progress (a progress bar in the CLI).
pub trait StageProgress {
    fn start(&self, stage: &str, total_steps: usize, done: usize);
    /// `values`: what the stage logs for `step` (its loss first).
    fn step(&self, step: usize, values: &[(&str, f64)]);
    fn finish(&self);
}

/// Reports nothing.
pub struct Quiet;

impl StageProgress for Quiet {
    fn start(&self, _: &str, _: usize, _: usize) {}
    fn step(&self, _: usize, _: &[(&str, f64)]) {}
    fn finish(&self) {}
}

/// What a stage keeps beside its weights in a checkpoint: the values of the
/// checkpoint's step that its summary reports.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageState {
    /// The training loss of the checkpoint's step (`None`: not finite, or a
    /// checkpoint written before this was recorded).
    pub last_loss: Option<f64>,
}

impl StageState {
    pub fn new(last_loss: f64) -> Self {
        Self {
            last_loss: Some(last_loss).filter(|v| v.is_finite()),
        }
    }

    /// The last loss, NaN when unknown (as before any step).
    pub fn last_loss(&self) -> f64 {
        self.last_loss.unwrap_or(f64::NAN)
    }
}

/// Where a stage starts: the step of its latest checkpoint (0 without one)
/// and the state saved with it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Resumed {
    pub step: usize,
    pub state: StageState,
}

const STATE_FILE: &str = "state.json";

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
        config.validate()?;
        let config_path = root.join(run_folder::CONFIG);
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

    /// Saves weights and optimiser state of each (VarStore, optimiser) pair,
    /// and the stage's `state` at `step`.
    pub fn save_checkpoint(
        &self,
        name: &str,
        step: usize,
        parts: &[(&nn::VarStore, &AdamW)],
        state: &StageState,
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
        let state_text =
            serde_json::to_vec_pretty(state).map_err(|e| TrainerError::Config(e.to_string()))?;
        write_atomic(&tmp_dir.join(STATE_FILE), &state_text)?;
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
    /// has none) and saved state. A checkpoint without `--resume` is an
    /// error, so finished work is never silently overwritten. The stage's
    /// `metrics.jsonl` lines past that step (logged by a run that died before
    /// its next checkpoint) are dropped, as they will be logged again; the
    /// stage's metrics name must be `name`.
    pub fn resume_step(
        &self,
        name: &str,
        parts: &mut [(&mut nn::VarStore, &mut AdamW)],
    ) -> Result<Resumed, TrainerError> {
        let resumed = self.load_checkpoint(name, parts)?;
        self.truncate_metrics(name, resumed.step)?;
        Ok(resumed)
    }

    fn load_checkpoint(
        &self,
        name: &str,
        parts: &mut [(&mut nn::VarStore, &mut AdamW)],
    ) -> Result<Resumed, TrainerError> {
        let dir = self.root.join("checkpoints");
        let latest = dir.join(format!("{name}.latest"));
        if !latest.exists() {
            return Ok(Resumed::default());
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
        let state_path = dir.join(folder).join(STATE_FILE);
        let state = match std::fs::read(&state_path) {
            Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| {
                TrainerError::Config(format!(
                    "{}: {e}; delete this checkpoint folder and its `{name}.latest` to restart the stage",
                    state_path.display()
                ))
            })?,
            // Checkpoints written before the state was kept have none.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => StageState::default(),
            Err(e) => return Err(io_err(&state_path)(e)),
        };
        tracing::info!(stage = name, step, "resumed from checkpoint");
        Ok(Resumed { step, state })
    }

    /// Drops the lines of `stage` past `step` from `metrics.jsonl` (and any
    /// line a kill left unparseable), atomically; the file is reopened on the
    /// next [`RunDir::log_metrics`].
    fn truncate_metrics(&self, stage: &str, step: usize) -> Result<(), TrainerError> {
        let path = self.root.join(run_folder::METRICS);
        let mut guard = self.metrics.lock().unwrap_or_else(|p| p.into_inner());
        let text = match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(e) => return Err(io_err(&path)(e)),
        };
        let kept: Vec<&str> = run_folder::parse_metrics(&text)
            .into_iter()
            .filter(|p| {
                p.line
                    .as_ref()
                    .is_ok_and(|l| l.stage != stage || l.step as usize <= step)
            })
            .map(|p| p.text)
            .collect();
        if kept.len() == text.lines().count() && (text.is_empty() || text.ends_with('\n')) {
            return Ok(());
        }
        let mut out = kept.join("\n");
        if !out.is_empty() {
            out.push('\n');
        }
        // The open handle (if any) points at the file being replaced.
        *guard = None;
        write_atomic(&path, out.as_bytes())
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
        let path = self.root.join(run_folder::METRICS);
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

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use tch::Device;

    use super::lam::tests::{checkpoint_weights, same_weights, tiny_config, tiny_data};
    use super::*;

    fn tiny_stages_config() -> Config {
        let mut c = tiny_config();
        c.bc.encoder_scale = 1;
        c.bc.encoder_channels = vec![4, 4, 4, 4];
        c.bc.batch_size = 8;
        c.bc.num_epochs = 2;
        c.decoder.total_updates = 6;
        c.decoder.batch_size = 8;
        c.decoder.hidden_dim = 16;
        c.decoder.num_labeled_trajectories = vec![2];
        c
    }

    /// A folder with a trained tiny LAM, and its config.
    fn run_with_lam(name: &str) -> (PathBuf, Config) {
        let dir = std::env::temp_dir().join(format!("stages-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config = tiny_stages_config();
        let run = RunDir::open(&dir, &config, false, 2, None).unwrap();
        train_lam(&config, Arc::new(tiny_data()), &run, Device::Cpu, &Quiet).unwrap();
        (dir, config)
    }

    fn files(dir: &Path, summary: &str) -> (Vec<u8>, Vec<u8>) {
        (
            std::fs::read(dir.join("metrics.jsonl")).unwrap(),
            std::fs::read(dir.join(summary)).unwrap(),
        )
    }

    /// A decoder run killed after its last checkpoint, before its summary,
    /// resumes to the same weights, metrics and summary.
    #[test]
    fn a_finished_decoder_run_resumes_to_the_same_summary() {
        let (dir, config) = run_with_lam("decoder");
        let data = Arc::new(tiny_data());
        let open = |resume| RunDir::open(&dir, &config, resume, 2, None).unwrap();
        let name = decoder::checkpoint_name(2);
        let summary_name = format!("{name}_summary.json");
        decoder::train(&config, data.clone(), 2, &open(false), Device::Cpu, &Quiet).unwrap();
        let (w, (metrics, summary)) = (checkpoint_weights(&dir, &name), files(&dir, &summary_name));
        assert!(!String::from_utf8_lossy(&summary).contains("null"));
        std::fs::remove_file(dir.join(&summary_name)).unwrap();
        let again = decoder::train(&config, data, 2, &open(true), Device::Cpu, &Quiet).unwrap();
        assert_eq!(again.steps, 6);
        assert!(same_weights(&w, &checkpoint_weights(&dir, &name)));
        assert_eq!(files(&dir, &summary_name), (metrics, summary));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// bc finished by --max-steps or by its epochs, then resumed (also after
    /// its summary was lost), trains nothing more and writes the same files.
    #[test]
    fn resuming_a_finished_bc_run_changes_nothing() {
        let (dir, config) = run_with_lam("bc");
        let data = Arc::new(tiny_data());
        let open = |resume, max_steps| RunDir::open(&dir, &config, resume, 2, max_steps).unwrap();
        for max_steps in [Some(3), None] {
            let resume = max_steps.is_none();
            let first = bc::train(
                &config,
                data.clone(),
                &open(resume, max_steps),
                Device::Cpu,
                &Quiet,
            )
            .unwrap();
            let (w, before) = (
                checkpoint_weights(&dir, bc::CHECKPOINT),
                files(&dir, "bc_summary.json"),
            );
            std::fs::remove_file(dir.join("bc_summary.json")).unwrap();
            let second = bc::train(
                &config,
                data.clone(),
                &open(true, max_steps),
                Device::Cpu,
                &Quiet,
            )
            .unwrap();
            let expected = max_steps.unwrap_or(8);
            assert_eq!((first.steps, second.steps), (expected, expected));
            assert!(
                same_weights(&w, &checkpoint_weights(&dir, bc::CHECKPOINT)),
                "weights changed"
            );
            assert_eq!(files(&dir, "bc_summary.json"), before);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
