//! The embedding service: one loaded model behind the batching queue.
//!
//! Requests are decoded and preprocessed on a bounded blocking pool (so
//! image work never stalls the async runtime nor the model), then their
//! items are queued; the inference thread stacks each batch's pixels, runs
//! the vision tower once, and pools every item with its own options.

use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use image::DynamicImage;
use tokio::sync::Semaphore;

use crate::images::{ImageLimits, decode_image};
use crate::models::{EmbedModel, ModelInfo};
use crate::pooling::{self, Reduce};
use crate::queue::{BatchLimits, BatchStats, Queue, QueueError};

/// Per-item pooling options (validated against the model before queueing).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoolOptions {
    /// Resolved (non-negative) index into the hidden-states tuple.
    pub layer: usize,
    pub reduce: Reduce,
    pub normalize: bool,
}

/// One item ready for the model.
pub struct Prepared {
    pixel_values: Tensor,
    options: PoolOptions,
}

/// One item's result.
#[derive(Debug, Clone, PartialEq)]
pub struct Embedding {
    pub vector: Vec<f32>,
    /// Positions pooled over.
    pub n_tokens: usize,
}

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum ServiceError {
    #[error("{0}")]
    Image(String),
    #[error("{0}")]
    Model(String),
    #[error(transparent)]
    Queue(#[from] QueueError),
    #[error("the request's deadline passed")]
    Timeout,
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
        }
    }
}

/// Counters for `/metrics`.
#[derive(Debug, Default)]
pub struct BatchCounters {
    pub batches: std::sync::atomic::AtomicU64,
    pub items: std::sync::atomic::AtomicU64,
    /// Total inference time, in microseconds.
    pub inference_us: std::sync::atomic::AtomicU64,
}

pub struct EmbeddingService {
    info: ModelInfo,
    model_name: String,
    queue: Queue<Prepared, Result<Embedding, ServiceError>>,
    preprocess: Arc<Semaphore>,
    model: Arc<dyn EmbedModel>,
    pub limits: ServiceLimits,
    pub counters: Arc<BatchCounters>,
}

impl EmbeddingService {
    /// Starts the inference thread for `model`.
    pub fn start(
        model: Box<dyn EmbedModel>,
        model_name: String,
        limits: ServiceLimits,
    ) -> std::io::Result<(Self, std::thread::JoinHandle<()>)> {
        let model: Arc<dyn EmbedModel> = Arc::from(model);
        let info = model.info().clone();
        let counters = Arc::new(BatchCounters::default());
        let worker_model = model.clone();
        let worker_counters = counters.clone();
        let (queue, handle) = Queue::start(
            limits.max_queued_items,
            limits.batch,
            move |items: Vec<Prepared>| run_batch(worker_model.as_ref(), items),
            move |stats: BatchStats| {
                use std::sync::atomic::Ordering::Relaxed;
                worker_counters.batches.fetch_add(1, Relaxed);
                worker_counters.items.fetch_add(stats.items as u64, Relaxed);
                worker_counters
                    .inference_us
                    .fetch_add((stats.seconds * 1e6) as u64, Relaxed);
            },
        )?;
        Ok((
            Self {
                info,
                model_name,
                queue,
                preprocess: Arc::new(Semaphore::new(limits.preprocess_workers.max(1))),
                model,
                limits,
                counters,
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

    pub fn queue_len(&self) -> usize {
        self.queue.len()
    }

    /// Stops accepting work; queued items still finish.
    pub fn close(&self) {
        self.queue.close();
    }

    /// Decodes, preprocesses, queues and awaits `images` with `options`.
    pub async fn embed(
        &self,
        images: Vec<Vec<u8>>,
        options: PoolOptions,
    ) -> Result<Vec<Embedding>, ServiceError> {
        let deadline = Instant::now() + self.limits.request_timeout;
        let admission = self.queue.try_admit(images.len())?;
        // All images of the request are decoded in parallel on the pool.
        let mut jobs = Vec::with_capacity(images.len());
        for (index, bytes) in images.into_iter().enumerate() {
            let pool = self.preprocess.clone();
            let model = self.model.clone();
            let limits = self.limits.image;
            jobs.push(tokio::spawn(async move {
                let permit = pool
                    .acquire_owned()
                    .await
                    .map_err(|_| ServiceError::Queue(QueueError::ShuttingDown))?;
                tokio::task::spawn_blocking(move || {
                    let _permit = permit;
                    let image: DynamicImage = decode_image(&bytes, &limits)
                        .map_err(|e| ServiceError::Image(format!("items[{index}].image: {e}")))?;
                    model
                        .preprocess(&image)
                        .map_err(|e| ServiceError::Image(format!("items[{index}].image: {e}")))
                })
                .await
                .map_err(|e| ServiceError::Model(format!("preprocessing task failed: {e}")))?
            }));
        }
        let mut prepared = Vec::with_capacity(jobs.len());
        for job in jobs {
            let pixels = job
                .await
                .map_err(|e| ServiceError::Model(format!("preprocessing task failed: {e}")))??;
            prepared.push((
                Prepared {
                    pixel_values: pixels,
                    options,
                },
                self.info.num_image_tokens.max(1),
            ));
        }
        let receivers = self.queue.push(admission, prepared, deadline);
        let left = deadline.saturating_duration_since(Instant::now());
        let answers = tokio::time::timeout(left, futures_join(receivers))
            .await
            .map_err(|_| ServiceError::Timeout)?;
        answers.into_iter().collect()
    }
}

/// Awaits every receiver in order.
async fn futures_join(
    receivers: Vec<
        tokio::sync::oneshot::Receiver<Result<Result<Embedding, ServiceError>, QueueError>>,
    >,
) -> Vec<Result<Embedding, ServiceError>> {
    let mut out = Vec::with_capacity(receivers.len());
    for rx in receivers {
        out.push(match rx.await {
            Ok(Ok(result)) => result,
            Ok(Err(e)) => Err(ServiceError::Queue(e)),
            Err(_) => Err(ServiceError::Queue(QueueError::ShuttingDown)),
        });
    }
    out
}

/// The inference thread's work: one forward for the batch, then pooling
/// per item. A failing forward fails every item of the batch with its message.
fn run_batch(model: &dyn EmbedModel, items: Vec<Prepared>) -> Vec<Result<Embedding, ServiceError>> {
    let n = items.len();
    let forward = || -> Result<Vec<Tensor>, ServiceError> {
        let pixels: Vec<&Tensor> = items.iter().map(|p| &p.pixel_values).collect();
        let batch = Tensor::stack(&pixels, 0).map_err(model_err)?;
        model.vision_hidden_states(&batch).map_err(model_err)
    };
    match forward() {
        Err(e) => vec![Err(e); n],
        Ok(hidden) => items
            .iter()
            .enumerate()
            .map(|(i, item)| pool_item(&hidden, i, item.options))
            .collect(),
    }
}

fn model_err(e: impl std::fmt::Display) -> ServiceError {
    ServiceError::Model(e.to_string())
}

fn pool_item(
    hidden: &[Tensor],
    index: usize,
    options: PoolOptions,
) -> Result<Embedding, ServiceError> {
    let layer = hidden
        .get(options.layer)
        .ok_or_else(|| ServiceError::Model(format!("layer {} missing", options.layer)))?;
    let states = layer.narrow(0, index, 1).map_err(model_err)?;
    let tokens = states.dim(1).map_err(model_err)?;
    let mask = Tensor::ones((1, tokens), DType::U8, &Device::Cpu)
        .and_then(|m| m.to_device(states.device()))
        .map_err(model_err)?;
    let pooled =
        pooling::pool(&states, &mask, options.reduce, options.normalize).map_err(model_err)?;
    let vector = pooled
        .squeeze(0)
        .and_then(|v| v.to_dtype(DType::F32))
        .and_then(|v| v.to_vec1::<f32>())
        .map_err(model_err)?;
    if vector.iter().any(|v| !v.is_finite()) {
        return Err(ServiceError::Model(
            "the model produced NaN or infinity (try --dtype f32)".into(),
        ));
    }
    Ok(Embedding {
        vector,
        n_tokens: tokens,
    })
}
