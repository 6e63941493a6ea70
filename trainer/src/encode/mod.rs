//! `trainer encode`: every `obs` frame of a dataset through embed-server,
//! stored beside the frames as `traj_N/embeddings/KEY` [T+1, D] f32, the
//! LAPO+VLM target (`lam.target = "embedding:KEY"`). Several
//! representations (layer x source x reduce) come from one pass over the
//! frames, one key each.
//!
//! The main thread owns the HDF5 file: it reads a trajectory's frames, cuts
//! them into batches for a pool of `concurrency` request threads, and writes
//! a trajectory only once all its vectors are back and checked, under a
//! temporary name that is then linked to KEY. A trajectory with KEY is
//! therefore complete, and a rerun skips it. [`instruction`] stores the
//! embedding of the dataset's task instruction (UniVLA's language input).

pub mod client;
pub mod instruction;
pub mod key;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use base64::Engine;
use image::ImageEncoder;
use promptlam_env::Task;
use promptlam_env::dataset::{self, Split, write_text};
use serde::{Deserialize, Serialize};

pub use client::{Client, ClientError, RetryPolicy, ServedModel};
pub use instruction::{InstructionOptions, InstructionSummary, encode_instruction};
pub use key::KeySpec;

use crate::data::EMBEDDINGS_GROUP;
use crate::prompts::PromptSpec;

#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    #[error("dataset {path}: {message}")]
    Data { path: PathBuf, message: String },
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error("{0}")]
    Options(String),
}

fn data_err(path: &Path) -> impl Fn(String) -> EncodeError + '_ {
    move |message| EncodeError::Data {
        path: path.to_path_buf(),
        message,
    }
}

/// Which positions are pooled: the prompt's forward pass, a greedy answer,
/// or OTTER's text-aware features (a CLIP server, frame + prompt).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Prompt,
    Generated,
    Otter,
}

/// How positions become one vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reduce {
    Mean,
    Last,
}

/// `FromStr` and the wire name of the server's option enums.
macro_rules! wire_enum {
    ($ty:ident, $what:literal, $($variant:ident => $name:literal),+) => {
        impl $ty {
            pub fn as_str(self) -> &'static str {
                match self { $(Self::$variant => $name),+ }
            }
        }
        impl serde::Serialize for $ty {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(self.as_str())
            }
        }
        impl<'de> serde::Deserialize<'de> for $ty {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
            }
        }
        impl std::str::FromStr for $ty {
            type Err = EncodeError;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                match s {
                    $($name => Ok(Self::$variant),)+
                    other => Err(EncodeError::Options(format!(
                        concat!($what, " `{}`: expected ", $($name, " "),+), other
                    ))),
                }
            }
        }
    };
}
wire_enum!(Source, "--source", Prompt => "prompt", Generated => "generated", Otter => "otter");
wire_enum!(Reduce, "--reduce", Mean => "mean", Last => "last");

/// One representation of a frame: which hidden state, positions, pooling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Representation {
    pub layer: i64,
    pub source: Source,
    pub reduce: Reduce,
}

impl Representation {
    /// Every combination of the given values, layers outermost.
    pub fn grid(layers: &[i64], sources: &[Source], reduces: &[Reduce]) -> Vec<Self> {
        let mut out = Vec::new();
        for &layer in layers {
            for &source in sources {
                for &reduce in reduces {
                    let r = Self {
                        layer,
                        source,
                        reduce,
                    };
                    if !out.contains(&r) {
                        out.push(r);
                    }
                }
            }
        }
        out
    }
}

/// What to ask the server for, and how hard to push it.
#[derive(Debug, Clone)]
pub struct EncodeOptions {
    /// None for image encoders (CLIP, DINOv2), which take no prompt.
    pub prompt: Option<PromptSpec>,
    /// At least one; each is stored under its own key, all from one pass.
    pub representations: Vec<Representation>,
    /// Frames per request.
    pub batch_size: usize,
    /// Requests in flight at once (over all servers).
    pub concurrency: usize,
    /// Encode only the first N unlabeled trajectories (what a LAM run with
    /// the same limit reads), e.g. the benchmark's 64-trajectory subsets;
    /// None encodes both splits whole.
    pub limit_trajectories: Option<usize>,
}

/// One representation's key and everything it stands for.
#[derive(Debug, Clone)]
pub struct PlannedKey {
    pub key: String,
    pub spec: KeySpec,
}

/// The keys of one encode (one per representation, in order) for one
/// dataset and server.
#[derive(Debug, Clone)]
pub struct Plan {
    pub keys: Vec<PlannedKey>,
    pub model: ServedModel,
    /// Width of every vector: the model's `hidden_size`, or for OTTER
    /// features its joint space.
    pub width: usize,
    /// The filled prompt sent with every frame, if any.
    pub prompt: Option<String>,
    pub representations: Vec<Representation>,
}

impl Plan {
    /// The first representation's key (the only one of a single-output plan).
    pub fn key(&self) -> &str {
        self.keys.first().map_or("", |k| k.key.as_str())
    }

    pub fn key_names(&self) -> Vec<String> {
        self.keys.iter().map(|k| k.key.clone()).collect()
    }
}

/// The dataset's task, from its attributes.
pub fn dataset_task(path: &Path) -> Result<Task, EncodeError> {
    let err = data_err(path);
    let file = hdf5::File::open(path).map_err(|e| err(e.to_string()))?;
    let info = dataset::read_info(path, &file).map_err(|e| err(e.to_string()))?;
    info.task
        .parse()
        .map_err(|e: promptlam_env::EnvError| err(e.to_string()))
}

/// Asks the server(s) what they serve and derives the keys for `options`
/// on `task`'s dataset.
pub fn plan(client: &Client, options: &EncodeOptions, task: Task) -> Result<Plan, EncodeError> {
    if options.representations.is_empty() {
        return Err(EncodeError::Options(
            "give at least one --layer, --source and --reduce".into(),
        ));
    }
    let model = client.model()?;
    let width = vector_width(&model, options)?;
    let prompt = options.prompt.as_ref().map(|p| p.fill(task));
    let keys = options
        .representations
        .iter()
        .map(|r| {
            let spec = KeySpec {
                model: model.name.clone(),
                revision: model.revision.clone(),
                prompt_name: options.prompt.as_ref().map(|p| p.name.clone()),
                prompt: prompt.clone(),
                layer: r.layer,
                source: r.source.as_str().into(),
                reduce: r.reduce.as_str().into(),
                image_size: Some((model.image_size.height, model.image_size.width)),
            };
            PlannedKey {
                key: spec.key(),
                spec,
            }
        })
        .collect();
    Ok(Plan {
        keys,
        model,
        width,
        prompt,
        representations: options.representations.clone(),
    })
}

/// The width of the vectors `options` ask `model` for. OTTER features
/// (`--source otter`) take each frame with the prompt, from a server that has
/// them, and come alone, since one request gives vectors of one width.
fn vector_width(model: &ServedModel, options: &EncodeOptions) -> Result<usize, EncodeError> {
    let otter = options
        .representations
        .iter()
        .filter(|r| r.source == Source::Otter)
        .count();
    if otter == 0 {
        return Ok(model.hidden_size);
    }
    let Some(features) = &model.otter else {
        return Err(EncodeError::Options(format!(
            "--source otter needs a server with OTTER features (a CLIP checkpoint with both towers); it serves `{}`",
            model.model_type
        )));
    };
    if otter != options.representations.len() {
        return Err(EncodeError::Options(
            "--source otter cannot be mixed with other sources in one encode: run them separately"
                .into(),
        ));
    }
    if options.prompt.is_none() {
        return Err(EncodeError::Options(
            "--source otter weights the patches by the prompt: give --prompt (the task instruction)"
                .into(),
        ));
    }
    Ok(features.projection_dim)
}

/// Trajectories (split, name) of the dataset that have no `key` embeddings.
pub fn missing(path: &Path, key: &str) -> Result<Vec<(Split, String)>, EncodeError> {
    let err = data_err(path);
    let file = hdf5::File::open(path).map_err(|e| err(e.to_string()))?;
    missing_in(path, &file, &[key.to_string()])
}

/// Trajectories that lack any of `keys`.
fn missing_in(
    path: &Path,
    file: &hdf5::File,
    keys: &[String],
) -> Result<Vec<(Split, String)>, EncodeError> {
    let err = data_err(path);
    let mut out = Vec::new();
    for split in Split::ALL {
        for name in dataset::episode_names(path, file, split).map_err(|e| err(e.to_string()))? {
            let has = |key: &String| {
                file.link_exists(&format!("{}/{name}/{EMBEDDINGS_GROUP}/{key}", split.name()))
            };
            if !keys.iter().all(has) {
                out.push((split, name));
            }
        }
    }
    Ok(out)
}

/// The trajectories an encode covers: both splits, or with `limit` the
/// first `limit` unlabeled ones (in the order `Trajectories::load` takes).
fn selection(
    path: &Path,
    file: &hdf5::File,
    limit: Option<usize>,
) -> Result<Vec<(Split, String)>, EncodeError> {
    let err = data_err(path);
    let splits: &[Split] = match limit {
        Some(_) => &[Split::Unlabeled],
        None => &Split::ALL,
    };
    let mut out = Vec::new();
    for &split in splits {
        let names = dataset::episode_names(path, file, split).map_err(|e| err(e.to_string()))?;
        out.extend(
            names
                .into_iter()
                .take(limit.unwrap_or(usize::MAX))
                .map(|name| (split, name)),
        );
    }
    Ok(out)
}

/// What one `encode` did.
#[derive(Debug, Clone, Serialize)]
pub struct EncodeSummary {
    /// The first representation's key (the only one, usually).
    pub key: String,
    /// What to pass to the trainer: `lam.target=embedding:KEY`.
    pub target: String,
    /// Every representation's key, in the order asked for.
    pub keys: Vec<String>,
    pub model: String,
    pub revision: Option<String>,
    pub prompt: Option<String>,
    pub hidden_size: usize,
    pub trajectories_encoded: usize,
    pub trajectories_skipped: usize,
    pub frames: usize,
    pub seconds: f64,
    pub frames_per_second: f64,
}

/// A batch of one trajectory's frames for a request thread.
struct Job {
    traj: usize,
    offset: usize,
    count: usize,
    /// The whole trajectory's frames [T+1, H, W, 3], shared by its batches.
    frames: Arc<Vec<u8>>,
    height: usize,
    width: usize,
}

/// A batch's vectors (per representation), or why it failed for good.
struct Done {
    traj: usize,
    offset: usize,
    count: usize,
    vectors: Result<Vec<Vec<f32>>, String>,
}

/// A trajectory whose vectors are coming back.
struct Pending {
    split: Split,
    name: String,
    rows: usize,
    /// Per representation, `rows x hidden_size`.
    values: Vec<Vec<f32>>,
    received: usize,
}

#[derive(Serialize)]
struct RequestItem<'a> {
    image: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    prompt: Option<&'a str>,
}

#[derive(Serialize)]
struct OutputRequest {
    layer: i64,
    source: &'static str,
    reduce: &'static str,
    normalize: bool,
}

impl From<&Representation> for OutputRequest {
    fn from(r: &Representation) -> Self {
        Self {
            layer: r.layer,
            source: r.source.as_str(),
            reduce: r.reduce.as_str(),
            normalize: false,
        }
    }
}

/// One representation as the single-output fields (what every server
/// version takes), several as `outputs`.
#[derive(Serialize)]
#[serde(untagged)]
enum Outputs {
    One(OutputRequest),
    Many { outputs: Vec<OutputRequest> },
}

#[derive(Serialize)]
struct EmbedRequest<'a> {
    items: Vec<RequestItem<'a>>,
    #[serde(flatten)]
    outputs: Outputs,
    encoding: &'static str,
    dtype: &'static str,
}

/// The JSON body for a job: PNG frames (lossless), vectors asked for as
/// base64 f32 so they arrive bit-exact and a third of the size of text.
/// The PNGs are stored, not deflated: dataset frames are small, and
/// compressing them was most of the client's CPU time, taken from a server
/// that shares the machine.
fn request_body(job: &Job, plan: &Plan) -> Result<Vec<u8>, String> {
    let frame_len = job.height * job.width * 3;
    let items = (job.offset..job.offset + job.count)
        .map(|f| {
            let mut png = Vec::new();
            image::codecs::png::PngEncoder::new_with_quality(
                &mut png,
                image::codecs::png::CompressionType::Uncompressed,
                image::codecs::png::FilterType::NoFilter,
            )
            .write_image(
                &job.frames[f * frame_len..(f + 1) * frame_len],
                job.width as u32,
                job.height as u32,
                image::ExtendedColorType::Rgb8,
            )
            .map_err(|e| format!("PNG-encoding frame {f}: {e}"))?;
            Ok(RequestItem {
                image: base64::engine::general_purpose::STANDARD.encode(png),
                prompt: plan.prompt.as_deref(),
            })
        })
        .collect::<Result<Vec<_>, String>>()?;
    let outputs = match &plan.representations[..] {
        [one] => Outputs::One(one.into()),
        many => Outputs::Many {
            outputs: many.iter().map(Into::into).collect(),
        },
    };
    serde_json::to_vec(&EmbedRequest {
        items,
        outputs,
        encoding: "base64",
        dtype: "f32",
    })
    .map_err(|e| e.to_string())
}

/// A request thread: takes jobs until the channel closes; after any failure
/// (`abort`) it drops the rest without sending them.
fn worker(
    jobs: &Mutex<Receiver<Job>>,
    done: Sender<Done>,
    client: &Client,
    plan: &Plan,
    abort: &AtomicBool,
) {
    loop {
        let job = match jobs.lock() {
            Ok(rx) => rx.recv(),
            Err(_) => return,
        };
        let Ok(job) = job else { return };
        if abort.load(Ordering::SeqCst) {
            continue;
        }
        let vectors = request_body(&job, plan).and_then(|body| {
            client
                .embed(&body, job.count, plan.keys.len(), plan.width)
                .map_err(|e| e.to_string())
        });
        if vectors.is_err() {
            abort.store(true, Ordering::SeqCst);
        }
        let sent = done.send(Done {
            traj: job.traj,
            offset: job.offset,
            count: job.count,
            vectors,
        });
        if sent.is_err() {
            return;
        }
    }
}

/// Stores one trajectory's vectors of one representation under a temporary
/// name, then links it to its key, so a crash leaves either nothing or the
/// whole set. A key already there is kept.
fn write_embeddings(
    group: &hdf5::Group,
    plan: &Plan,
    planned: &PlannedKey,
    rows: usize,
    values: &[f32],
) -> hdf5::Result<()> {
    let emb = if group.link_exists(EMBEDDINGS_GROUP) {
        group.group(EMBEDDINGS_GROUP)?
    } else {
        group.create_group(EMBEDDINGS_GROUP)?
    };
    if emb.link_exists(&planned.key) {
        return Ok(());
    }
    let tmp = format!("{}.partial", planned.key);
    if emb.link_exists(&tmp) {
        emb.unlink(&tmp)?;
    }
    let ds = emb
        .new_dataset::<f32>()
        .shape([rows, plan.width])
        .create(tmp.as_str())?;
    ds.write_raw(values)?;
    let s = &planned.spec;
    write_text(&ds, "model", &s.model)?;
    write_text(&ds, "revision", s.revision.as_deref().unwrap_or(""))?;
    write_text(&ds, "model_type", &plan.model.model_type)?;
    write_text(&ds, "prompt_name", s.prompt_name.as_deref().unwrap_or(""))?;
    write_text(&ds, "prompt", s.prompt.as_deref().unwrap_or(""))?;
    write_text(&ds, "source", &s.source)?;
    write_text(&ds, "reduce", &s.reduce)?;
    ds.new_attr::<i64>()
        .create("layer")?
        .write_scalar(&s.layer)?;
    if let Some((h, w)) = s.image_size {
        ds.new_attr::<u64>()
            .shape([2])
            .create("image_size")?
            .write_raw(&[h as u64, w as u64])?;
    }
    emb.relink(&tmp, &planned.key)
}

/// The main thread's side: the file, the trajectories in flight and the
/// first failure (after which nothing more is written).
struct Assembler<'a> {
    path: &'a Path,
    file: hdf5::File,
    plan: &'a Plan,
    pending: HashMap<usize, Pending>,
    written: usize,
    bar: indicatif::ProgressBar,
    error: Option<EncodeError>,
}

impl Assembler<'_> {
    fn err(&self, message: String) -> EncodeError {
        data_err(self.path)(message)
    }

    fn fail(&mut self, e: EncodeError) {
        self.error.get_or_insert(e);
    }

    /// Reads trajectory `name`'s frames: (rows, height, width, bytes).
    fn frames(
        &self,
        split: Split,
        name: &str,
    ) -> Result<(usize, usize, usize, Vec<u8>), EncodeError> {
        let ds = self
            .file
            .dataset(&format!("{}/{name}/obs", split.name()))
            .map_err(|e| self.err(e.to_string()))?;
        let shape = ds.shape();
        match shape[..] {
            [rows, height, width, 3] if rows > 0 => {
                let bytes = ds.read_raw().map_err(|e| self.err(e.to_string()))?;
                Ok((rows, height, width, bytes))
            }
            _ => Err(self.err(format!(
                "{name}/obs has shape {shape:?}, expected [T+1, H, W, 3]"
            ))),
        }
    }

    /// Takes a finished batch; writes its trajectory once all are in.
    fn receive(&mut self, done: Done) {
        if self.error.is_none()
            && let Err(e) = self.try_receive(done)
        {
            self.fail(e);
        }
    }

    fn try_receive(&mut self, done: Done) -> Result<(), EncodeError> {
        let hidden = self.plan.width;
        let vectors = done.vectors.map_err(EncodeError::Options)?;
        let Some(p) = self.pending.get_mut(&done.traj) else {
            return Err(self.err(format!("a batch for unknown trajectory {}", done.traj)));
        };
        let bad = vectors.len() != p.values.len()
            || vectors
                .iter()
                .any(|v| v.len() != done.count * hidden || v.iter().any(|x| !x.is_finite()));
        if bad {
            let message = format!(
                "{}: not {} sets of {} finite vectors of {hidden}",
                p.name,
                p.values.len(),
                done.count
            );
            return Err(self.err(message));
        }
        for (all, part) in p.values.iter_mut().zip(&vectors) {
            all[done.offset * hidden..(done.offset + done.count) * hidden].copy_from_slice(part);
        }
        p.received += done.count;
        self.bar.inc(done.count as u64);
        if p.received < p.rows {
            return Ok(());
        }
        let Some(p) = self.pending.remove(&done.traj) else {
            return Ok(());
        };
        let at = format!("{}/{}", p.split.name(), p.name);
        self.file
            .group(&at)
            .and_then(|group| {
                for (planned, values) in self.plan.keys.iter().zip(&p.values) {
                    write_embeddings(&group, self.plan, planned, p.rows, values)?;
                }
                Ok(())
            })
            .and_then(|()| self.file.flush())
            .map_err(|e| self.err(format!("{at}: {e}")))?;
        self.written += 1;
        tracing::debug!(trajectory = %at, "written");
        Ok(())
    }
}

/// Encodes every trajectory of both splits that lacks any of `plan`'s keys,
/// all representations from one pass.
pub fn encode(
    path: &Path,
    client: &Client,
    plan: &Plan,
    options: &EncodeOptions,
) -> Result<EncodeSummary, EncodeError> {
    if options.batch_size == 0 || options.concurrency == 0 {
        return Err(EncodeError::Options(
            "--batch-size and --concurrency must be at least 1".into(),
        ));
    }
    // A request larger than a server admits at once can never succeed.
    let batch_size = match client.max_items_per_request() {
        Some(limit) if limit < options.batch_size => {
            tracing::warn!(
                requested = options.batch_size,
                limit,
                "--batch-size is more than the server takes in one request; using its limit"
            );
            limit
        }
        _ => options.batch_size,
    };
    let err = data_err(path);
    let h5 = |e: hdf5::Error| err(e.to_string());
    let started = Instant::now();
    let file = hdf5::File::open_rw(path).map_err(h5)?;
    let selected = selection(path, &file, options.limit_trajectories)?;
    let wanted: std::collections::HashSet<&(Split, String)> = selected.iter().collect();
    let todo: Vec<(Split, String)> = missing_in(path, &file, &plan.key_names())?
        .into_iter()
        .filter(|t| wanted.contains(t))
        .collect();
    let total_trajectories = selected.len();
    let mut total_frames = 0;
    for (split, name) in &todo {
        let ds = file
            .dataset(&format!("{}/{name}/obs", split.name()))
            .map_err(h5)?;
        total_frames += ds.shape().first().copied().unwrap_or(0);
    }
    tracing::info!(
        keys = ?plan.key_names(),
        encode = todo.len(),
        skip = total_trajectories - todo.len(),
        frames = total_frames,
        "encoding"
    );
    let bar = indicatif::ProgressBar::new(total_frames as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "encode [{bar:30}] {pos}/{len} frames {per_sec} eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let mut asm = Assembler {
        path,
        file,
        plan,
        pending: HashMap::new(),
        written: 0,
        bar,
        error: None,
    };

    let abort = AtomicBool::new(false);
    let (job_tx, job_rx) = sync_channel::<Job>(options.concurrency * 2);
    let job_rx = Mutex::new(job_rx);
    let (done_tx, done_rx) = channel::<Done>();
    std::thread::scope(|scope| {
        for _ in 0..options.concurrency {
            let done_tx = done_tx.clone();
            let (job_rx, abort) = (&job_rx, &abort);
            scope.spawn(move || worker(job_rx, done_tx, client, plan, abort));
        }
        drop(done_tx);
        'read: for (traj, (split, name)) in todo.iter().enumerate() {
            let (rows, height, width, frames) = match asm.frames(*split, name) {
                Ok(v) => v,
                Err(e) => {
                    asm.fail(e);
                    break;
                }
            };
            asm.pending.insert(
                traj,
                Pending {
                    split: *split,
                    name: name.clone(),
                    rows,
                    values: vec![vec![0.0; rows * plan.width]; plan.keys.len()],
                    received: 0,
                },
            );
            let frames = Arc::new(frames);
            for offset in (0..rows).step_by(batch_size) {
                let job = Job {
                    traj,
                    offset,
                    count: batch_size.min(rows - offset),
                    frames: frames.clone(),
                    height,
                    width,
                };
                if asm.error.is_some() || job_tx.send(job).is_err() {
                    break 'read;
                }
                while let Ok(done) = done_rx.try_recv() {
                    asm.receive(done);
                }
            }
        }
        if asm.error.is_some() {
            abort.store(true, Ordering::SeqCst);
        }
        drop(job_tx);
        for done in done_rx.iter() {
            asm.receive(done);
            if asm.error.is_some() {
                abort.store(true, Ordering::SeqCst);
            }
        }
    });
    asm.bar.finish_and_clear();
    if let Some(e) = asm.error {
        return Err(e);
    }
    if !asm.pending.is_empty() {
        return Err(err(format!(
            "{} trajectories did not come back complete",
            asm.pending.len()
        )));
    }
    let seconds = started.elapsed().as_secs_f64();
    Ok(EncodeSummary {
        key: plan.key().to_string(),
        target: format!("embedding:{}", plan.key()),
        keys: plan.key_names(),
        model: plan.model.name.clone(),
        revision: plan.model.revision.clone(),
        prompt: plan.prompt.clone(),
        hidden_size: plan.width,
        trajectories_encoded: asm.written,
        trajectories_skipped: total_trajectories - todo.len(),
        frames: total_frames,
        seconds,
        frames_per_second: total_frames as f64 / seconds.max(1e-9),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clip(otter: Option<usize>) -> ServedModel {
        ServedModel {
            name: "clip".into(),
            revision: None,
            model_type: "clip".into(),
            hidden_size: 32,
            image_size: client::ImageSize {
                height: 32,
                width: 32,
            },
            promptable: false,
            can_generate: false,
            otter: otter.map(|projection_dim| client::OtterFeatures { projection_dim }),
            text: None,
        }
    }

    fn options(sources: &[Source], prompt: Option<&str>) -> EncodeOptions {
        EncodeOptions {
            prompt: prompt.map(|p| p.parse().unwrap()),
            representations: Representation::grid(&[-1], sources, &[Reduce::Mean]),
            batch_size: 8,
            concurrency: 1,
            limit_trajectories: None,
        }
    }

    #[test]
    fn otter_vectors_are_as_wide_as_the_joint_space_and_need_a_prompt() {
        let with_task = options(&[Source::Otter], Some("[task]"));
        assert_eq!(vector_width(&clip(Some(16)), &with_task).unwrap(), 16);
        assert_eq!(
            vector_width(&clip(Some(16)), &options(&[Source::Prompt], None)).unwrap(),
            32
        );
        let refused = [
            (clip(None), with_task.clone(), "needs a server with OTTER"),
            (
                clip(Some(16)),
                options(&[Source::Otter, Source::Prompt], Some("[task]")),
                "cannot be mixed",
            ),
            (
                clip(Some(16)),
                options(&[Source::Otter], None),
                "give --prompt",
            ),
        ];
        for (model, options, why) in refused {
            let err = vector_width(&model, &options).unwrap_err().to_string();
            assert!(err.contains(why), "{err}");
        }
        assert_eq!("otter".parse::<Source>().unwrap(), Source::Otter);
        assert_eq!(Source::Otter.as_str(), "otter");
    }
}
