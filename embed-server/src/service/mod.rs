//! The embedding service: one loaded model behind the batching queue.
//!
//! Requests are validated against the model, then decoded and preprocessed
//! on a bounded blocking pool (so image work never stalls the async runtime
//! nor the model), then their items are queued; the inference thread groups
//! each batch by tower, runs each group once, and pools every item with its
//! own options.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use candle_core::{DType, Tensor};
use tokio::sync::Semaphore;

use crate::images::{ImageError, ImageLimits, decode_image};
use crate::metrics::Metrics;
use crate::models::{BatchHiddenStates, EmbedModel, ModelError, ModelInfo, Prepared, Tower};
use crate::pooling::{self, Reduce, Source, layer_index};
use crate::queue::{BatchLimits, Done, Queue, QueueError, Reply};

/// One item of a request: an image, a prompt, or both (promptable models).
#[derive(Debug, Clone, Default)]
pub struct ItemInput {
    /// Encoded image bytes (PNG, JPEG).
    pub image: Option<Vec<u8>>,
    pub prompt: Option<String>,
}

/// What a request asks for, shared by every item.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmbedOptions {
    /// Index into the `hidden_states` tuple; negative counts from the end.
    pub layer: i64,
    pub source: Source,
    pub reduce: Reduce,
    pub normalize: bool,
    pub max_new_tokens: Option<usize>,
}

/// Answer length for `source=generated` when a request gives none: long
/// enough for a short description, short enough to keep generation (one
/// item at a time) cheap. The paper does not state its value.
pub const DEFAULT_MAX_NEW_TOKENS: usize = 32;

/// The server's default bound on `max_new_tokens` (`--max-new-tokens-limit`):
/// a generation holds the inference thread, so one request must not be able
/// to ask for thousands of tokens.
pub const DEFAULT_MAX_NEW_TOKENS_LIMIT: usize = 256;

/// Per-item options, resolved against the item's tower.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoolOptions {
    /// Resolved (non-negative) index into the hidden-states tuple.
    pub layer: usize,
    pub reduce: Reduce,
    pub normalize: bool,
    /// `source=generated`: pool the positions of a greedy answer of at most
    /// this many tokens instead of the prompt pass.
    pub generate: Option<usize>,
}

/// One item's result.
#[derive(Debug, Clone, PartialEq)]
pub struct Embedding {
    pub vector: Vec<f32>,
    /// Positions pooled over.
    pub n_tokens: usize,
    pub tower: Tower,
}

/// Where a request's time went (the slowest item of each phase).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    pub preprocess: Duration,
    pub queue: Duration,
    pub inference: Duration,
}

/// A request's results, in item order.
#[derive(Debug, Clone)]
pub struct EmbedOutput {
    pub embeddings: Vec<Embedding>,
    /// Width of every vector.
    pub hidden_size: usize,
    pub timings: Timings,
}

/// Why a request failed. `param` names the request field at fault.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum ServiceError {
    /// Malformed input (an undecodable image): 400.
    #[error("{message}")]
    Invalid {
        param: Option<String>,
        message: String,
    },
    /// An input over a size limit (an image's encoded bytes): 413.
    #[error("{message}")]
    TooLarge {
        param: Option<String>,
        message: String,
    },
    /// Well-formed input this model cannot serve: 422.
    #[error("{message}")]
    Unprocessable {
        param: Option<String>,
        message: String,
    },
    #[error("{0}")]
    Model(String),
    #[error(transparent)]
    Queue(#[from] QueueError),
    #[error("the request's deadline passed")]
    Timeout,
}

impl ServiceError {
    fn unprocessable(param: impl Into<String>, message: impl Into<String>) -> Self {
        Self::Unprocessable {
            param: Some(param.into()),
            message: message.into(),
        }
    }

    /// Sorts a model's complaint about item `index` into 400 or 422.
    fn from_item(index: usize, field: &str, e: ModelError) -> Self {
        let field = match e {
            ModelError::UnservableImage(_) => "image",
            _ => field,
        };
        let message = format!("items[{index}]: {e}");
        Self::from_model(Some(format!("items[{index}].{field}")), message, e)
    }

    /// 422 for input this model cannot serve, 400 for malformed input, 500
    /// for the rest.
    fn from_model(param: Option<String>, message: String, e: ModelError) -> Self {
        match e {
            ModelError::NotPromptable { .. }
            | ModelError::NoTextTower { .. }
            | ModelError::NeedsImageAndPrompt { .. }
            | ModelError::NotGenerative { .. }
            | ModelError::PromptTooLong { .. }
            | ModelError::TooManyNewTokens { .. } => Self::Unprocessable { param, message },
            ModelError::Cancelled => Self::Timeout,
            ModelError::InvalidInput(_)
            | ModelError::UnservableImage(_)
            | ModelError::Preprocess(_) => Self::Invalid { param, message },
            _ => Self::Model(message),
        }
    }
}

/// Serving limits.
#[derive(Debug, Clone, Copy)]
pub struct ServiceLimits {
    pub batch: BatchLimits,
    /// Items admitted (queued or running) at once; more get 429.
    pub max_queued_items: usize,
    /// Concurrent image decode/preprocess jobs.
    pub preprocess_workers: usize,
    pub request_timeout: Duration,
    pub image: ImageLimits,
    /// Most answer tokens a `source=generated` request may ask for.
    pub max_new_tokens: usize,
}

impl Default for ServiceLimits {
    fn default() -> Self {
        Self {
            batch: BatchLimits {
                max_items: 32,
                max_cost: 32 * 1024,
            },
            max_queued_items: 512,
            preprocess_workers: std::thread::available_parallelism().map_or(2, |n| n.get()),
            request_timeout: Duration::from_secs(60),
            image: ImageLimits::default(),
            max_new_tokens: DEFAULT_MAX_NEW_TOKENS_LIMIT,
        }
    }
}

pub struct EmbeddingService {
    info: ModelInfo,
    model_name: String,
    revision: Option<String>,
    queue: Queue<(Prepared, PoolOptions, Ticket), Result<Embedding, ServiceError>>,
    preprocess: Arc<Semaphore>,
    model: Arc<dyn EmbedModel>,
    metrics: Arc<Metrics>,
    pub limits: ServiceLimits,
}

impl EmbeddingService {
    /// Starts the inference thread for `model`; batches are recorded in
    /// `metrics`.
    pub fn start(
        model: Box<dyn EmbedModel>,
        model_name: String,
        revision: Option<String>,
        limits: ServiceLimits,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<(Self, std::thread::JoinHandle<()>)> {
        let model: Arc<dyn EmbedModel> = Arc::from(model);
        let info = model.info().clone();
        let worker_model = model.clone();
        let batch_metrics = metrics.clone();
        let (queue, handle) = Queue::start(
            limits.max_queued_items,
            limits.batch,
            move |items: Vec<(Prepared, PoolOptions, Ticket)>| {
                run_batch(worker_model.as_ref(), items)
            },
            move |stats| {
                batch_metrics.record_batch(stats.items, Duration::from_secs_f64(stats.seconds))
            },
        )?;
        Ok((
            Self {
                info,
                model_name,
                revision,
                queue,
                preprocess: Arc::new(Semaphore::new(limits.preprocess_workers.max(1))),
                model,
                metrics,
                limits,
            },
            handle,
        ))
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    pub fn model_name(&self) -> &str {
        &self.model_name
    }

    pub fn revision(&self) -> Option<&str> {
        self.revision.as_deref()
    }

    pub fn queue_len(&self) -> usize {
        self.queue.len()
    }

    /// Stops accepting work; queued items still finish.
    pub fn close(&self) {
        self.queue.close();
    }

    /// Checks `options` against the model for each item's tower and resolves
    /// the layer; fails before any work is done.
    fn resolve(
        &self,
        items: &[ItemInput],
        options: EmbedOptions,
    ) -> Result<(Vec<PoolOptions>, usize), ServiceError> {
        let info = &self.info;
        if options.source == Source::Generated && !info.can_generate {
            return Err(ServiceError::unprocessable(
                "source",
                format!(
                    "source=generated needs a generative model; `{}` is an encoder: use source=prompt",
                    info.model_type
                ),
            ));
        }
        let generate = match (options.source, options.max_new_tokens) {
            (Source::Generated, Some(0)) => {
                return Err(ServiceError::unprocessable(
                    "max_new_tokens",
                    "max_new_tokens must be at least 1",
                ));
            }
            (Source::Generated, Some(n)) if n > self.limits.max_new_tokens => {
                return Err(ServiceError::unprocessable(
                    "max_new_tokens",
                    format!(
                        "max_new_tokens is {n}; this server allows at most {} (--max-new-tokens-limit)",
                        self.limits.max_new_tokens
                    ),
                ));
            }
            (Source::Generated, n) => {
                Some(n.unwrap_or(DEFAULT_MAX_NEW_TOKENS.min(self.limits.max_new_tokens)))
            }
            (_, Some(_)) => {
                return Err(ServiceError::unprocessable(
                    "max_new_tokens",
                    "max_new_tokens only applies to source=generated",
                ));
            }
            (_, None) => None,
        };
        let mut resolved = Vec::with_capacity(items.len());
        let mut width = None;
        for (i, item) in items.iter().enumerate() {
            // An item without an image goes to the text tower; one with an
            // image to the vision tower, or for promptable models (whose
            // info describes the language model) to the language model.
            let (count, hidden_size) = match (&item.image, &info.text) {
                (Some(_), _) => (info.num_hidden_states, info.hidden_size),
                (None, Some(text)) => (text.num_hidden_states, text.hidden_size),
                (None, None) => {
                    return Err(ServiceError::unprocessable(
                        format!("items[{i}].image"),
                        format!(
                            "items[{i}] has no image and `{}` has no text tower: every item needs an image",
                            info.model_type
                        ),
                    ));
                }
            };
            let layer = layer_index(options.layer, count)
                .map_err(|e| ServiceError::unprocessable("layer", format!("items[{i}]: {e}")))?;
            if *width.get_or_insert(hidden_size) != hidden_size {
                return Err(ServiceError::unprocessable(
                    "items",
                    "images and prompts of this model give vectors of different widths: send them in separate requests",
                ));
            }
            resolved.push(PoolOptions {
                layer,
                reduce: options.reduce,
                normalize: options.normalize,
                generate,
            });
        }
        Ok((resolved, width.unwrap_or(info.hidden_size)))
    }

    /// Validates, decodes, preprocesses, queues and awaits `items`.
    ///
    /// Every job of the request carries its [`Ticket`]: when the request
    /// fails, its client hangs up (this future is dropped) or its deadline
    /// passes, jobs not yet started never start and a generation in progress
    /// stops at its next token.
    pub async fn embed(
        &self,
        items: Vec<ItemInput>,
        options: EmbedOptions,
    ) -> Result<EmbedOutput, ServiceError> {
        let started = Instant::now();
        let deadline = started + self.limits.request_timeout;
        let (pool_options, hidden_size) = self.resolve(&items, options)?;
        let mut admission = self.queue.try_admit(items.len())?;
        let (ticket, _cancel_on_drop) = Ticket::new(deadline);
        // All items of the request are prepared in parallel on the pool; each
        // job holds its item's admission permit until it is done.
        let mut jobs = Vec::with_capacity(items.len());
        for (index, item) in items.into_iter().enumerate() {
            let pool = self.preprocess.clone();
            let model = self.model.clone();
            let limits = self.limits.image;
            let ticket = ticket.clone();
            let metrics = self.metrics.clone();
            let permit = admission.split_one();
            jobs.push(tokio::spawn(async move {
                let worker = pool
                    .acquire_owned()
                    .await
                    .map_err(|_| ServiceError::Queue(QueueError::ShuttingDown))?;
                let prepared = tokio::task::spawn_blocking(move || {
                    let _worker = worker;
                    if let Err(e) = ticket.check() {
                        metrics.record_abandoned();
                        return Err(e);
                    }
                    metrics.record_preprocessed();
                    prepare_item(model.as_ref(), index, item, &limits)
                })
                .await
                .map_err(|e| ServiceError::Model(format!("preprocessing task failed: {e}")))??;
                Ok::<_, ServiceError>((prepared, permit))
            }));
        }
        let collect = async {
            let mut prepared = Vec::with_capacity(jobs.len());
            for (job, options) in jobs.into_iter().zip(pool_options) {
                let (item, permit) = job.await.map_err(|e| {
                    ServiceError::Model(format!("preprocessing task failed: {e}"))
                })??;
                if let Some(permit) = permit {
                    admission.merge(permit);
                }
                let cost = item.cost(&self.info);
                prepared.push(((item, options, ticket.clone()), cost));
            }
            Ok::<_, ServiceError>(prepared)
        };
        let prepared = tokio::time::timeout_at(deadline.into(), collect)
            .await
            .map_err(|_| ServiceError::Timeout)??;
        let preprocess = started.elapsed();
        let receivers = self.queue.push(admission, prepared, deadline);
        let answers = tokio::time::timeout_at(deadline.into(), futures_join(receivers))
            .await
            .map_err(|_| ServiceError::Timeout)?;
        let mut timings = Timings {
            preprocess,
            ..Timings::default()
        };
        let mut embeddings = Vec::with_capacity(answers.len());
        for answer in answers {
            let done = answer?;
            timings.queue = timings.queue.max(done.queued);
            timings.inference = timings.inference.max(done.inference);
            embeddings.push(done.output?);
        }
        Ok(EmbedOutput {
            embeddings,
            hidden_size,
            timings,
        })
    }
}

/// Whether a request still wants its work: not cancelled (failed, or its
/// client gone) and not past its deadline. Shared by its jobs and items.
#[derive(Debug, Clone)]
pub struct Ticket {
    deadline: Instant,
    cancelled: Arc<AtomicBool>,
}

/// Cancels its request's [`Ticket`] when the request's future ends, however
/// it ends.
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::SeqCst);
    }
}

impl Ticket {
    fn new(deadline: Instant) -> (Self, CancelOnDrop) {
        let cancelled = Arc::new(AtomicBool::new(false));
        (
            Self {
                deadline,
                cancelled: cancelled.clone(),
            },
            CancelOnDrop(cancelled),
        )
    }

    pub fn is_live(&self) -> bool {
        !self.cancelled.load(Ordering::SeqCst) && Instant::now() < self.deadline
    }

    fn check(&self) -> Result<(), ServiceError> {
        if self.is_live() {
            Ok(())
        } else {
            Err(ServiceError::Timeout)
        }
    }
}

/// Decodes one item's image and lets the model prepare it.
fn prepare_item(
    model: &dyn EmbedModel,
    index: usize,
    item: ItemInput,
    limits: &ImageLimits,
) -> Result<Prepared, ServiceError> {
    let image = match &item.image {
        Some(bytes) => Some(decode_image(bytes, limits).map_err(|e| {
            let param = Some(format!("items[{index}].image"));
            let message = format!("items[{index}].image: {e}");
            match e {
                ImageError::TooLarge { .. } => ServiceError::TooLarge { param, message },
                _ => ServiceError::Invalid { param, message },
            }
        })?),
        None => None,
    };
    let field = if item.prompt.is_some() {
        "prompt"
    } else {
        "image"
    };
    model
        .prepare(image.as_ref(), item.prompt.as_deref())
        .map_err(|e| ServiceError::from_item(index, field, e))
}

/// Awaits every receiver in order.
async fn futures_join(
    receivers: Vec<tokio::sync::oneshot::Receiver<Reply<Result<Embedding, ServiceError>>>>,
) -> Vec<Result<Done<Result<Embedding, ServiceError>>, ServiceError>> {
    let mut out = Vec::with_capacity(receivers.len());
    for rx in receivers {
        out.push(match rx.await {
            Ok(Ok(done)) => Ok(done),
            Ok(Err(e)) => Err(ServiceError::Queue(e)),
            Err(_) => Err(ServiceError::Queue(QueueError::ShuttingDown)),
        });
    }
    out
}

/// The inference thread's work: a greedy answer per `source=generated` item
/// (answers differ in length and stop on their own, so one at a time; each
/// stops early once its request is gone or late), one forward per tower
/// present among the other items, then pooling per item. A failing forward
/// fails its group's items.
fn run_batch(
    model: &dyn EmbedModel,
    items: Vec<(Prepared, PoolOptions, Ticket)>,
) -> Vec<Result<Embedding, ServiceError>> {
    let mut results: Vec<Option<Result<Embedding, ServiceError>>> = vec![None; items.len()];
    for (i, (item, options, ticket)) in items.iter().enumerate() {
        if let Some(max_new_tokens) = options.generate {
            let answer = model
                .generated_hidden_states(item, max_new_tokens, &|| ticket.is_live())
                .map_err(|e| {
                    ServiceError::from_model(Some("max_new_tokens".into()), e.to_string(), e)
                });
            results[i] = Some(answer.and_then(|h| pool_item(&h, 0, *options, item.tower())));
        }
    }
    for tower in Tower::ALL {
        let group: Vec<usize> = (0..items.len())
            .filter(|&i| items[i].1.generate.is_none() && items[i].0.tower() == tower)
            .collect();
        if group.is_empty() {
            continue;
        }
        let inputs: Vec<&Prepared> = group.iter().map(|&i| &items[i].0).collect();
        match model.forward(&inputs).map_err(model_err) {
            Err(e) => group
                .iter()
                .for_each(|&i| results[i] = Some(Err(e.clone()))),
            Ok(hidden) => {
                for (row, &i) in group.iter().enumerate() {
                    results[i] = Some(pool_item(&hidden, row, items[i].1, tower));
                }
            }
        }
    }
    results
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(ServiceError::Model("an item was not run".into()))))
        .collect()
}

fn model_err(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Model(e.to_string())
}

fn pool_item(
    hidden: &BatchHiddenStates,
    row: usize,
    options: PoolOptions,
    tower: Tower,
) -> Result<Embedding, ServiceError> {
    let layer = hidden
        .layers
        .get(options.layer)
        .ok_or_else(|| ServiceError::Model(format!("layer {} missing", options.layer)))?;
    let states = layer.narrow(0, row, 1).map_err(model_err)?;
    let mask = hidden.mask.narrow(0, row, 1).map_err(model_err)?;
    let n_tokens = mask
        .to_dtype(DType::F32)
        .and_then(|m| m.sum_all())
        .and_then(|m| m.to_scalar::<f32>())
        .map_err(model_err)? as usize;
    let pooled =
        pooling::pool(&states, &mask, options.reduce, options.normalize).map_err(model_err)?;
    let vector = pooled
        .squeeze(0)
        .and_then(|v| v.to_dtype(DType::F32))
        .and_then(|v: Tensor| v.to_vec1::<f32>())
        .map_err(model_err)?;
    if vector.iter().any(|v| !v.is_finite()) {
        return Err(ServiceError::Model(
            "the model produced NaN or infinity (try --dtype f32)".into(),
        ));
    }
    Ok(Embedding {
        vector,
        n_tokens,
        tower,
    })
}
