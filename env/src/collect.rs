//! Collecting expert datasets with every core.
//!
//! Each worker thread owns an env, a renderer (EGL contexts are
//! thread-bound) and a distractor. Every episode's randomness derives from
//! (seed, split, index) alone, so a dataset does not depend on how episodes
//! were spread over workers, and a resumed collection equals an
//! uninterrupted one.
//!
//! Crash safety: each finished episode is written to its own file in
//! `OUT.parts/` (temporary name, then rename); `--resume` keeps those and
//! collects the rest. At the end the parts are merged into `OUT.tmp`, which
//! is renamed to `OUT`. A killed run loses at most the episodes in flight.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::dataset::{self, DatasetInfo, Episode, Split};
use crate::distractors::DistractorSpec;
use crate::experts::expert_for;
use crate::observed::{Frames, ObservedEnv};
use crate::render::RenderConfig;
use crate::sawyer::{ACTION_DIM, MAX_PATH_LENGTH};
use crate::{EnvError, Task};

/// What to collect (the `collect` command's flags).
#[derive(Debug, Clone)]
pub struct CollectConfig {
    pub task: Task,
    /// Unlabelled (action-free) trajectories.
    pub episodes: usize,
    /// Additional action-labelled trajectories.
    pub labeled: usize,
    /// Image size and visual settings (square images: width = height).
    pub render: RenderConfig,
    pub distractors: DistractorSpec,
    pub seed: u64,
    pub out: PathBuf,
    pub resume: bool,
    pub workers: usize,
    pub episode_steps: usize,
    /// Std of Gaussian noise added to the expert's actions (then clipped).
    pub action_noise: f64,
}

/// Counters the caller can show while collection runs.
#[derive(Debug, Default)]
pub struct Progress {
    pub episodes_done: AtomicU64,
    pub frames_done: AtomicU64,
}

/// What a finished collection holds.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub episodes: usize,
    pub labeled: usize,
    pub solved: usize,
    pub resumed: usize,
}

/// Randomness of one episode: a SplitMix64 hash of (seed, split, index).
pub fn episode_seed(seed: u64, split: Split, index: usize) -> u64 {
    let mut z = seed ^ ((split as u64) << 40) ^ (index as u64);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Streams of one episode, split so each consumer has its own.
struct EpisodeRngs {
    reset: ChaCha8Rng,
    noise: ChaCha8Rng,
    distractor: u64,
}

impl EpisodeRngs {
    fn new(episode_seed: u64) -> Self {
        let mut root = ChaCha8Rng::seed_from_u64(episode_seed);
        Self {
            reset: ChaCha8Rng::seed_from_u64(root.random()),
            noise: ChaCha8Rng::seed_from_u64(root.random()),
            distractor: root.random(),
        }
    }
}

/// One worker's observed env and expert.
pub struct Recorder {
    env: ObservedEnv,
    expert: Box<dyn crate::experts::Expert>,
}

impl Recorder {
    pub fn new(
        task: Task,
        render: &RenderConfig,
        distractors: &DistractorSpec,
        seed: u64,
    ) -> Result<Self, EnvError> {
        Ok(Self {
            env: ObservedEnv::new(task, render, distractors, seed)?,
            expert: expert_for(task)?,
        })
    }

    /// Runs the expert for `steps` steps (or to the horizon) and records it.
    pub fn record(
        &mut self,
        episode_seed: u64,
        steps: usize,
        action_noise: f64,
        frames: &AtomicU64,
    ) -> Result<Episode, EnvError> {
        let mut rngs = EpisodeRngs::new(episode_seed);
        let noise = Normal::new(0.0, action_noise.max(0.0))
            .map_err(|e| EnvError::InvalidAction(e.to_string()))?;
        let steps = steps.min(MAX_PATH_LENGTH);
        let mut obs = self
            .env
            .reset(|| rngs.reset.random::<f64>(), rngs.distractor)?;
        let img_size = self.env.img_size();
        let frame_len = (img_size * img_size * 3) as usize;
        let mut ep = Episode {
            episode_seed,
            img_size,
            obs: Vec::with_capacity((steps + 1) * frame_len),
            obs_clean: Vec::with_capacity((steps + 1) * frame_len),
            states: Vec::with_capacity((steps + 1) * obs.len()),
            actions: Vec::with_capacity(steps * ACTION_DIM),
            rewards: Vec::with_capacity(steps),
            success: Vec::with_capacity(steps),
        };
        let push_obs = |ep: &mut Episode, state: &[f64], frames: Frames| {
            ep.obs.extend(frames.distracted);
            ep.obs_clean.extend(frames.clean);
            ep.states.extend(state.iter().map(|v| *v as f32));
        };
        let first = self.env.frames()?;
        push_obs(&mut ep, &obs, first);
        frames.fetch_add(1, Ordering::Relaxed);
        for _ in 0..steps {
            let mut action = self.expert.act(&obs);
            if action_noise > 0.0 {
                for a in &mut action {
                    *a += noise.sample(&mut rngs.noise);
                }
            }
            let action = action.map(|a| a.clamp(-1.0, 1.0));
            let step = self.env.step(&action)?;
            obs = step.obs;
            ep.actions.extend(action.iter().map(|a| *a as f32));
            ep.rewards.push(step.reward as f32);
            ep.success.push(u8::from(step.success));
            let rendered = self.env.frames()?;
            push_obs(&mut ep, &obs, rendered);
            frames.fetch_add(1, Ordering::Relaxed);
            if step.truncated {
                break;
            }
        }
        Ok(ep)
    }

    pub fn task(&self) -> Task {
        self.env.task()
    }
}

fn parts_dir(out: &Path) -> PathBuf {
    let mut name = out.as_os_str().to_owned();
    name.push(".parts");
    PathBuf::from(name)
}

fn part_path(parts: &Path, split: Split, index: usize) -> PathBuf {
    parts.join(format!("{}_{index:05}.h5", split.name()))
}

fn write_part(path: &Path, ep: &Episode) -> Result<(), EnvError> {
    let tmp = path.with_extension("h5.tmp");
    let err = |e: hdf5::Error| EnvError::Dataset {
        path: tmp.clone(),
        message: e.to_string(),
    };
    {
        let file = hdf5::File::create(&tmp).map_err(err)?;
        dataset::write_episode(&file, "episode", ep).map_err(err)?;
    }
    std::fs::rename(&tmp, path).map_err(|source| EnvError::Write {
        path: path.to_path_buf(),
        source,
    })
}

fn read_part(path: &Path) -> Result<Episode, EnvError> {
    let err = |e: hdf5::Error| EnvError::Dataset {
        path: path.to_path_buf(),
        message: format!("{e}; delete this part file and resume to re-collect it"),
    };
    let file = hdf5::File::open(path).map_err(err)?;
    dataset::read_episode(&file.group("episode").map_err(err)?).map_err(err)
}

/// Collects the dataset described by `config`, updating `progress`.
/// `cancel` stops workers after their current episode.
pub fn collect(
    config: &CollectConfig,
    progress: &Progress,
    cancel: &AtomicBool,
) -> Result<Summary, EnvError> {
    let out = &config.out;
    if out.exists() {
        return Err(EnvError::OutputExists { path: out.clone() });
    }
    let parts = parts_dir(out);
    if parts.exists() && !config.resume {
        return Err(EnvError::PartialCollection { path: parts });
    }
    std::fs::create_dir_all(&parts).map_err(|source| EnvError::Write {
        path: parts.clone(),
        source,
    })?;

    let wanted: Vec<(Split, usize)> = (0..config.episodes)
        .map(|i| (Split::Unlabeled, i))
        .chain((0..config.labeled).map(|i| (Split::Labeled, i)))
        .collect();
    let todo: VecDeque<(Split, usize)> = wanted
        .iter()
        .copied()
        .filter(|(s, i)| !part_path(&parts, *s, *i).exists())
        .collect();
    let resumed = wanted.len() - todo.len();
    progress
        .episodes_done
        .store(resumed as u64, Ordering::Relaxed);
    if resumed > 0 {
        tracing::info!(resumed, remaining = todo.len(), "resuming collection");
    }

    let queue = Mutex::new(todo);
    let first_error: Mutex<Option<EnvError>> = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..config.workers.max(1) {
            let (queue, first_error, parts) = (&queue, &first_error, parts.as_path());
            scope.spawn(move || {
                let result = run_worker(config, queue, parts, progress, cancel);
                if let Err(e) = result {
                    cancel.store(true, Ordering::Relaxed);
                    first_error
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .get_or_insert(e);
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().unwrap_or_else(|p| p.into_inner()) {
        return Err(e);
    }
    if cancel.load(Ordering::Relaxed) {
        return Err(EnvError::Interrupted { path: parts });
    }
    let summary = merge(config, &wanted, &parts, resumed)?;
    std::fs::remove_dir_all(&parts).map_err(|source| EnvError::Write {
        path: parts,
        source,
    })?;
    Ok(summary)
}

fn run_worker(
    config: &CollectConfig,
    queue: &Mutex<VecDeque<(Split, usize)>>,
    parts: &Path,
    progress: &Progress,
    cancel: &AtomicBool,
) -> Result<(), EnvError> {
    let mut recorder: Option<Recorder> = None;
    loop {
        if cancel.load(Ordering::Relaxed) {
            return Ok(());
        }
        let Some((split, index)) = queue.lock().unwrap_or_else(|p| p.into_inner()).pop_front()
        else {
            return Ok(());
        };
        let rec = match &mut recorder {
            Some(r) => r,
            None => recorder.insert(Recorder::new(
                config.task,
                &config.render,
                &config.distractors,
                config.seed,
            )?),
        };
        let seed = episode_seed(config.seed, split, index);
        let ep = rec.record(
            seed,
            config.episode_steps,
            config.action_noise,
            &progress.frames_done,
        )?;
        write_part(&part_path(parts, split, index), &ep)?;
        progress.episodes_done.fetch_add(1, Ordering::Relaxed);
    }
}

/// Merges the part files into the final dataset, atomically.
fn merge(
    config: &CollectConfig,
    wanted: &[(Split, usize)],
    parts: &Path,
    resumed: usize,
) -> Result<Summary, EnvError> {
    let out = &config.out;
    let tmp = out.with_extension("h5.tmp");
    let err = |e: hdf5::Error| EnvError::Dataset {
        path: tmp.clone(),
        message: e.to_string(),
    };
    let info = DatasetInfo {
        task: config.task.name().into(),
        seed: config.seed,
        img_size: config.render.width,
        camera: format!("{:?}", config.render.camera),
        distractors: config.distractors.describe(),
        distractors_enabled: config.distractors != DistractorSpec::None,
        episode_steps: config.episode_steps.min(MAX_PATH_LENGTH) as u32,
        action_noise: config.action_noise,
    };
    let mut solved = 0;
    {
        let file = hdf5::File::create(&tmp).map_err(err)?;
        dataset::write_info(&file, &info).map_err(err)?;
        for split in Split::ALL {
            let group = file.create_group(split.name()).map_err(err)?;
            for (_, index) in wanted.iter().filter(|(s, _)| *s == split) {
                let ep = read_part(&part_path(parts, split, *index))?;
                solved += usize::from(ep.solved());
                dataset::write_episode(&group, &dataset::traj_name(*index), &ep).map_err(err)?;
            }
        }
    }
    std::fs::rename(&tmp, out).map_err(|source| EnvError::Write {
        path: out.clone(),
        source,
    })?;
    Ok(Summary {
        episodes: config.episodes,
        labeled: config.labeled,
        solved,
        resumed,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_seeds_differ_by_split_and_index() {
        let a = episode_seed(0, Split::Unlabeled, 0);
        assert_ne!(a, episode_seed(0, Split::Labeled, 0));
        assert_ne!(a, episode_seed(0, Split::Unlabeled, 1));
        assert_ne!(a, episode_seed(1, Split::Unlabeled, 0));
        assert_eq!(a, episode_seed(0, Split::Unlabeled, 0));
    }
}
