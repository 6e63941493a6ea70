//! Trajectory data for training: loading a split of a dataset file, and
//! batches of transitions built on a prefetch thread.
//!
//! Frames stay uint8 (HWC, as stored) until a batch becomes a tensor; the
//! conversion to float CHW happens on the training device. A frame stack at
//! an episode's start repeats frame 0, as in LAPO/LAOM.

use std::path::Path;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, sync_channel};

use promptlam_env::dataset::{self, Split};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use crate::TrainerError;

/// Dataset group holding per-frame embeddings: `traj_N/embeddings/KEY`.
pub const EMBEDDINGS_GROUP: &str = "embeddings";

/// Root group holding embeddings of the dataset's task instruction:
/// `/instructions/KEY`, one vector [D] (a dataset holds one task).
pub const INSTRUCTIONS_GROUP: &str = "instructions";

/// The task instruction's embedding stored under `key` (by `trainer encode
/// --instruction`), checked finite.
pub fn read_instruction(path: &Path, key: &str) -> Result<Arc<[f32]>, TrainerError> {
    let file = hdf5::File::open(path).map_err(|e| data_err(path, e))?;
    let ds = file
        .dataset(&format!("{INSTRUCTIONS_GROUP}/{key}"))
        .map_err(|_| {
            data_err(
                path,
                format!(
                    "no instruction embedding `{key}`; compute it with `trainer encode --instruction --dataset FILE --server URL`"
                ),
            )
        })?;
    let shape = ds.shape();
    if shape.len() != 1 || shape[0] == 0 {
        return Err(data_err(
            path,
            format!(
                "{INSTRUCTIONS_GROUP}/{key}: shape {shape:?}, expected [D]; recompute it with `trainer encode --instruction`"
            ),
        ));
    }
    let values: Vec<f32> = ds.read_raw().map_err(|e| data_err(path, e))?;
    check_finite(&format!("{INSTRUCTIONS_GROUP}/{key}"), &values, shape[0])
        .map_err(|e| data_err(path, e))?;
    Ok(values.into())
}

/// All trajectories of one split, concatenated.
#[derive(Debug, Clone)]
pub struct Trajectories {
    /// From the dataset's attributes (none for in-memory test data).
    pub task: Option<String>,
    pub distractors_enabled: Option<bool>,
    pub img_size: usize,
    pub action_dim: usize,
    /// Observations (distracted, if the dataset has distractors): [N, H, W, 3].
    pub frames: Vec<u8>,
    /// Their clean twins, same layout.
    pub clean: Vec<u8>,
    /// True actions [M, action_dim], M = number of transitions.
    pub actions: Vec<f32>,
    /// Optional per-frame targets [N, embedding_dim].
    pub embeddings: Option<(usize, Vec<f32>)>,
    /// The embedding of the task instruction the dataset was collected
    /// for (UniVLA's language input), from `/instructions/KEY`.
    pub instruction: Option<Arc<[f32]>>,
    /// Per episode: index of its first frame in `frames`, and its number of
    /// transitions (it has one more frame than transitions).
    pub episodes: Vec<(usize, usize)>,
}

fn data_err(path: &Path, message: impl std::fmt::Display) -> TrainerError {
    TrainerError::Data {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// Checks that a trajectory's arrays fit together and the file's
/// `img_size` (what indexing them assumes) and returns its number of
/// transitions T: obs and obs_clean [T+1, S, S, 3], actions [T, action_dim].
fn check_episode_shapes(
    group: &hdf5::Group,
    img_size: usize,
    action_dim: usize,
) -> Result<usize, String> {
    let shape = |key: &str| -> Result<Vec<usize>, String> {
        group
            .dataset(key)
            .map(|d| d.shape())
            .map_err(|e| format!("no `{key}` ({e})"))
    };
    let recollect = "recollect the dataset with `promptlam-env collect`";
    let obs = shape("obs")?;
    let frames = match obs.as_slice() {
        [n, h, w, 3] if *h == img_size && *w == img_size && *n > 0 => *n,
        [_, h, w, 3] if *h != img_size || *w != img_size => {
            return Err(format!(
                "obs is {h}x{w} but the file's img_size is {img_size}; {recollect} (every trajectory at one --img-size)"
            ));
        }
        [0, ..] => return Err(format!("obs has no frames; {recollect}")),
        other => {
            return Err(format!(
                "obs has shape {other:?}, expected [T+1, {img_size}, {img_size}, 3]; {recollect}"
            ));
        }
    };
    let clean = shape("obs_clean")?;
    if clean != obs {
        return Err(format!(
            "obs_clean has shape {clean:?} but obs has {obs:?} (each frame needs its clean twin); {recollect}"
        ));
    }
    let actions = shape("actions")?;
    let transitions = frames - 1;
    if actions != [transitions, action_dim] {
        return Err(format!(
            "actions has shape {actions:?} but obs has {frames} frames, so expected [{transitions}, {action_dim}] (T actions for T+1 observations); {recollect}"
        ));
    }
    Ok(transitions)
}

/// The first non-finite value of `values` (rows of `width`), as an error.
fn check_finite(what: &str, values: &[f32], width: usize) -> Result<(), String> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(format!(
            "{what}[{}][{}] is {}; every value must be finite (recollect or re-encode it)",
            i / width.max(1),
            i % width.max(1),
            values[i]
        )),
    }
}

impl Trajectories {
    /// Loads `split` of the dataset at `path` (at most `limit` trajectories,
    /// in file order), with the embeddings stored under `embedding_key`.
    pub fn load(
        path: &Path,
        split: Split,
        limit: Option<usize>,
        embedding_key: Option<&str>,
    ) -> Result<Self, TrainerError> {
        let file = hdf5::File::open(path).map_err(|e| {
            data_err(
                path,
                format!("{e}; is it a dataset written by `promptlam-env collect`?"),
            )
        })?;
        let info = dataset::read_info(path, &file).map_err(|e| data_err(path, e))?;
        let names = dataset::episode_names(path, &file, split).map_err(|e| data_err(path, e))?;
        let names: Vec<String> = names
            .into_iter()
            .take(limit.unwrap_or(usize::MAX))
            .collect();
        if names.is_empty() {
            return Err(data_err(
                path,
                format!("no trajectories in split `{}`", split.name()),
            ));
        }
        let mut out = Trajectories {
            task: Some(info.task.clone()),
            distractors_enabled: Some(info.distractors_enabled),
            img_size: info.img_size as usize,
            action_dim: promptlam_env::sawyer::ACTION_DIM,
            frames: Vec::new(),
            clean: Vec::new(),
            actions: Vec::new(),
            embeddings: None,
            instruction: None,
            episodes: Vec::new(),
        };
        for name in &names {
            let traj = format!("{}/{name}", split.name());
            let group = file.group(&traj).map_err(|e| data_err(path, e))?;
            let len = check_episode_shapes(&group, info.img_size as usize, out.action_dim)
                .map_err(|e| data_err(path, format!("{traj}: {e}")))?;
            let ep = dataset::read_episode(&group)
                .map_err(|e| data_err(path, format!("{traj}: {e}")))?;
            check_finite("actions", &ep.actions, out.action_dim)
                .map_err(|e| data_err(path, format!("{traj}: {e}")))?;
            let first_frame = out.episodes.iter().map(|(_, len)| len + 1).sum();
            out.episodes.push((first_frame, len));
            out.frames.extend_from_slice(&ep.obs);
            out.clean.extend_from_slice(&ep.obs_clean);
            out.actions.extend_from_slice(&ep.actions);
            if let Some(key) = embedding_key {
                let ds = group
                    .dataset(&format!("{EMBEDDINGS_GROUP}/{key}"))
                    .map_err(|_| data_err(path, format!("{traj} has no embeddings `{key}`; compute them with `trainer encode --dataset FILE --server URL` (or `pipeline --server URL`)")))?;
                let shape = ds.shape();
                if shape.len() != 2 || shape[0] != len + 1 || shape[1] == 0 {
                    return Err(data_err(
                        path,
                        format!(
                            "{traj}/{EMBEDDINGS_GROUP}/{key}: shape {shape:?}, expected [{}, D] (one vector per obs frame); recompute them with `trainer encode`",
                            len + 1
                        ),
                    ));
                }
                let values: Vec<f32> = ds.read_raw().map_err(|e| data_err(path, e))?;
                check_finite(&format!("{EMBEDDINGS_GROUP}/{key}"), &values, shape[1])
                    .map_err(|e| data_err(path, format!("{traj}: {e}")))?;
                match &mut out.embeddings {
                    None => out.embeddings = Some((shape[1], values)),
                    Some((dim, all)) if *dim == shape[1] => all.extend(values),
                    Some((dim, _)) => {
                        return Err(data_err(
                            path,
                            format!("{traj}: embedding dim {} differs from {dim}", shape[1]),
                        ));
                    }
                }
            }
        }
        Ok(out)
    }

    pub fn num_transitions(&self) -> usize {
        self.episodes.iter().map(|(_, len)| len).sum()
    }

    fn frame_len(&self) -> usize {
        self.img_size * self.img_size * 3
    }

    /// (episode, step) of every transition, in order.
    pub fn transitions(&self) -> Vec<(u32, u32)> {
        self.episodes
            .iter()
            .enumerate()
            .flat_map(|(e, (_, len))| (0..*len).map(move |t| (e as u32, t as u32)))
            .collect()
    }
}

/// One batch of transitions, still uint8 for frames.
#[derive(Debug, Clone)]
pub struct Batch {
    pub size: usize,
    pub frame_stack: usize,
    pub img_size: usize,
    /// o_{t-k+1..t} and o_{t+1}: [B, k+1, H, W, 3].
    pub frames: Vec<u8>,
    /// Clean twin of o_{t+1}: [B, H, W, 3].
    pub clean_next: Vec<u8>,
    /// Embeddings of the stack o_{t-k+1..t} and of o_{t+1}, if loaded:
    /// [B, k+1, D] (clamped at the episode's start like the frames).
    pub embeddings: Option<(usize, Vec<f32>)>,
    /// The task instruction's embedding, shared by every transition.
    pub instruction: Option<Arc<[f32]>>,
    /// a_t: [B, action_dim].
    pub actions: Vec<f32>,
    pub action_dim: usize,
}

impl Trajectories {
    /// Builds the batch for the given transitions.
    pub fn batch(&self, transitions: &[(u32, u32)], frame_stack: usize) -> Batch {
        let fl = self.frame_len();
        let mut frames = Vec::with_capacity(transitions.len() * (frame_stack + 1) * fl);
        let mut clean_next = Vec::with_capacity(transitions.len() * fl);
        let mut actions = Vec::with_capacity(transitions.len() * self.action_dim);
        let mut embeddings = self.embeddings.as_ref().map(|(d, _)| {
            (
                *d,
                Vec::with_capacity(transitions.len() * (frame_stack + 1) * d),
            )
        });
        for &(e, t) in transitions {
            let (first, _) = self.episodes[e as usize];
            let t = t as usize;
            // Stack t-k+1..t, clamped at the episode's first frame, then t+1.
            let next = first + t + 1;
            let stack = (0..frame_stack).rev().map(|s| first + t.saturating_sub(s));
            for f in stack.clone().chain([next]) {
                frames.extend_from_slice(&self.frames[f * fl..(f + 1) * fl]);
            }
            if let (Some((d, out)), Some((_, all))) = (&mut embeddings, &self.embeddings) {
                let d = *d;
                for f in stack.chain([next]) {
                    out.extend_from_slice(&all[f * d..(f + 1) * d]);
                }
            }
            clean_next.extend_from_slice(&self.clean[next * fl..(next + 1) * fl]);
            let transition = first - e as usize + t;
            actions.extend_from_slice(
                &self.actions[transition * self.action_dim..(transition + 1) * self.action_dim],
            );
        }
        Batch {
            size: transitions.len(),
            frame_stack,
            img_size: self.img_size,
            frames,
            clean_next,
            embeddings,
            instruction: self.instruction.clone(),
            actions,
            action_dim: self.action_dim,
        }
    }
}

/// Uint8 HWC frames to float CHW in [0, 1] on `device`: [B, n, H, W, 3] →
/// [B, 3n, H, W].
pub fn frames_to_tensor(
    frames: &[u8],
    batch: usize,
    n: usize,
    img: usize,
    device: Device,
) -> Tensor {
    Tensor::from_slice(frames)
        .to_device(device)
        .view([batch as i64, n as i64, img as i64, img as i64, 3])
        .permute([0, 1, 4, 2, 3])
        .reshape([batch as i64, 3 * n as i64, img as i64, img as i64])
        .to_kind(Kind::Float)
        / 255.0
}

/// Batches of one pass (epoch) over all transitions in a seeded random order,
/// built on a background thread `depth` batches ahead of the consumer.
pub struct Prefetcher {
    receiver: Receiver<Batch>,
    pub batches_per_epoch: usize,
}

impl Prefetcher {
    /// Starts producing the batches of epoch `epoch` (and later ones, until
    /// `epochs` in total); the last partial batch of an epoch is dropped.
    pub fn start(
        data: Arc<Trajectories>,
        frame_stack: usize,
        batch_size: usize,
        seed: u64,
        first_epoch: usize,
        epochs: usize,
        depth: usize,
    ) -> Self {
        let n = data.num_transitions();
        let batches_per_epoch = (n / batch_size.max(1)).max(usize::from(n > 0));
        let (sender, receiver) = sync_channel(depth.max(1));
        std::thread::spawn(move || {
            let all = data.transitions();
            let size = batch_size.min(all.len()).max(1);
            for epoch in first_epoch..epochs {
                let mut order = all.clone();
                order.shuffle(&mut ChaCha8Rng::seed_from_u64(
                    seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9),
                ));
                for chunk in order.chunks_exact(size) {
                    if sender.send(data.batch(chunk, frame_stack)).is_err() {
                        return;
                    }
                }
            }
        });
        Self {
            receiver,
            batches_per_epoch,
        }
    }

    /// The next batch, or `None` when all epochs are done.
    pub fn next_batch(&self) -> Option<Batch> {
        self.receiver.recv().ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two episodes of 3 transitions, 2x2 frames whose every byte is the
    /// frame's global index; actions = transition index.
    fn toy() -> Trajectories {
        let fl = 2 * 2 * 3;
        let frames: Vec<u8> = (0..8u8).flat_map(|f| std::iter::repeat_n(f, fl)).collect();
        Trajectories {
            task: None,
            distractors_enabled: None,
            img_size: 2,
            action_dim: 4,
            clean: frames.iter().map(|v| v + 100).collect(),
            frames,
            actions: (0..6).flat_map(|i| [i as f32; 4]).collect(),
            embeddings: Some((1, (0..8).map(|i| i as f32).collect())),
            instruction: None,
            episodes: vec![(0, 3), (4, 3)],
        }
    }

    #[test]
    fn stacks_repeat_the_first_frame_and_targets_are_the_next() {
        let data = toy();
        assert_eq!(data.num_transitions(), 6);
        let b = data.batch(&[(0, 0), (1, 2)], 3);
        let fl = 12;
        let frame_ids: Vec<u8> = b.frames.chunks(fl).map(|f| f[0]).collect();
        // Episode 0, t=0: [0,0,0] then next 1; episode 1 (frames 4..8), t=2: [4,5,6] then 7.
        assert_eq!(frame_ids, vec![0, 0, 0, 1, 4, 5, 6, 7]);
        assert_eq!(
            b.clean_next.chunks(fl).map(|f| f[0]).collect::<Vec<_>>(),
            vec![101, 107]
        );
        assert_eq!(
            b.actions.chunks(4).map(|a| a[0]).collect::<Vec<_>>(),
            vec![0.0, 5.0]
        );
        // The embeddings follow the frames: the stack, then the next one.
        assert_eq!(
            b.embeddings.unwrap().1,
            vec![0.0, 0.0, 0.0, 1.0, 4.0, 5.0, 6.0, 7.0]
        );
    }

    #[test]
    fn frames_become_float_chw_in_unit_range() {
        let data = toy();
        let b = data.batch(&[(0, 1)], 2);
        let t = frames_to_tensor(&b.frames, 1, 3, 2, Device::Cpu);
        assert_eq!(t.size(), vec![1, 9, 2, 2]);
        let max = t.max().double_value(&[]);
        assert!((max - 2.0 / 255.0).abs() < 1e-6, "{max}");
    }

    #[test]
    fn prefetcher_covers_each_transition_once_per_epoch() {
        let data = Arc::new(toy());
        let p = Prefetcher::start(data, 1, 2, 7, 0, 2, 2);
        assert_eq!(p.batches_per_epoch, 3);
        let mut seen = Vec::new();
        while let Some(b) = p.next_batch() {
            seen.extend(b.actions.chunks(4).map(|a| a[0] as u32));
        }
        assert_eq!(seen.len(), 12);
        let (first, second) = seen.split_at(6);
        let mut sorted = first.to_vec();
        sorted.sort_unstable();
        assert_eq!(sorted, vec![0, 1, 2, 3, 4, 5]);
        assert_ne!(first, second, "epochs are shuffled differently");
    }

    use std::path::PathBuf;

    use promptlam_env::dataset::{DatasetInfo, Episode, traj_name, write_episode, write_info};

    fn episode(img_size: u32, len: usize) -> Episode {
        let fl = (img_size * img_size * 3) as usize;
        Episode {
            episode_seed: 1,
            img_size,
            obs: vec![1; (len + 1) * fl],
            obs_clean: vec![2; (len + 1) * fl],
            states: vec![0.0; (len + 1) * promptlam_env::sawyer::OBS_DIM],
            actions: vec![0.5; len * 4],
            rewards: vec![0.0; len],
            success: vec![0; len],
        }
    }

    /// A dataset whose file says `img_size` 8, with these unlabelled
    /// trajectories; `edit` may then change the file.
    fn write(name: &str, episodes: &[Episode], edit: impl FnOnce(&hdf5::Group)) -> PathBuf {
        let path = std::env::temp_dir().join(format!("data-{name}-{}.h5", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let file = hdf5::File::create(&path).unwrap();
        let info = DatasetInfo {
            task: "reach".into(),
            seed: 0,
            img_size: 8,
            camera: "test".into(),
            distractors: "none".into(),
            distractors_enabled: false,
            episode_steps: 3,
            action_noise: 0.0,
        };
        write_info(&file, &info).unwrap();
        let split = file.create_group("unlabeled").unwrap();
        for (i, ep) in episodes.iter().enumerate() {
            write_episode(&split, &traj_name(i), ep).unwrap();
        }
        edit(&split);
        path
    }

    fn load_err(path: &Path) -> String {
        let err = Trajectories::load(path, Split::Unlabeled, None, None)
            .unwrap_err()
            .to_string();
        std::fs::remove_file(path).unwrap();
        err
    }

    #[test]
    fn consistent_files_load() {
        let path = write("ok", &[episode(8, 3), episode(8, 2)], |_| {});
        let data = Trajectories::load(&path, Split::Unlabeled, None, None).unwrap();
        assert_eq!((data.img_size, data.num_transitions()), (8, 5));
        assert_eq!(data.episodes, vec![(0, 3), (4, 2)]);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn frames_of_another_size_than_the_files_img_size_are_refused() {
        let path = write("size", &[episode(4, 3)], |_| {});
        let err = load_err(&path);
        assert!(
            err.contains("unlabeled/traj_00000")
                && err.contains("obs is 4x4 but the file's img_size is 8")
                && err.contains("recollect"),
            "{err}"
        );
        let path = write(
            "mixed",
            &[episode(8, 3), episode(8, 3), episode(4, 3)],
            |_| {},
        );
        let err = load_err(&path);
        assert!(
            err.contains("unlabeled/traj_00002") && err.contains("obs is 4x4"),
            "{err}"
        );
    }

    #[test]
    fn actions_must_be_one_fewer_than_obs() {
        let path = write("short", &[episode(8, 3), episode(8, 3)], |split| {
            let g = split.group("traj_00001").unwrap();
            g.unlink("actions").unwrap();
            g.new_dataset::<f32>()
                .shape([2, 4])
                .create("actions")
                .unwrap()
                .write_raw(&[0.0f32; 8])
                .unwrap();
        });
        let err = load_err(&path);
        assert!(
            err.contains("unlabeled/traj_00001")
                && err.contains("actions has shape [2, 4]")
                && err.contains("[3, 4]"),
            "{err}"
        );
    }

    #[test]
    fn a_clean_twin_of_another_shape_is_refused() {
        let path = write("clean", &[episode(8, 3)], |split| {
            let g = split.group("traj_00000").unwrap();
            g.unlink("obs_clean").unwrap();
            g.new_dataset::<u8>()
                .shape([3, 8, 8, 3])
                .create("obs_clean")
                .unwrap()
                .write_raw(&[0u8; 3 * 8 * 8 * 3])
                .unwrap();
        });
        let err = load_err(&path);
        assert!(
            err.contains("traj_00000") && err.contains("obs_clean"),
            "{err}"
        );
    }

    #[test]
    fn non_finite_actions_are_refused_naming_the_trajectory() {
        for (bad, shown) in [(f32::NAN, "NaN"), (f32::INFINITY, "inf")] {
            let mut ep = episode(8, 3);
            ep.actions[6] = bad;
            let path = write("nan", &[episode(8, 3), ep], |_| {});
            let err = load_err(&path);
            assert!(
                err.contains("unlabeled/traj_00001")
                    && err.contains(&format!("actions[1][2] is {shown}")),
                "{err}"
            );
        }
    }
}
