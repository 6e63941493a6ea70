//! One model behind its queue, typed by the model's own input.
//!
//! [`Servable`] is what the registry hands out (any family, boxed);
//! [`Engine`] is what the service talks to once the model runs. Between
//! them, everything is generic over the family's [`EmbedModel::Input`], so a
//! prepared item reaches the family's `forward` as the type its `prepare`
//! made, with no downcast.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use candle_core::DType;
use image::DynamicImage;
use tokio::sync::Semaphore;

use super::batch::{Job, run_batch};
use super::{
    Embedding, ItemInput, ItemPlan, ServiceError, ServiceLimits, Ticket, Timings, max_prompt_bytes,
};
use crate::images::{ImageError, ImageLimits, decode_image};
use crate::metrics::Metrics;
use crate::models::{EmbedModel, ModelError, ModelInfo, Prepared, Taps};
use crate::queue::{BatchLimits, Done, Queue, QueueError, Reply};

/// A loaded model of any family, ready to be started.
pub trait Servable: Send {
    fn info(&self) -> &ModelInfo;

    /// Runs `batch` copies of a synthetic item (a grey `image_side`-pixel
    /// square, the size users send rather than the processor's largest, with
    /// [`WARMUP_PROMPT`] for promptable models; [`TEXT_WARMUP_PROMPT`] alone
    /// for text-only ones) through the same `prepare` + `forward` that
    /// requests take, so the first request does not pay for allocator and
    /// kernel set-up, and fails when the output is not finite (f16
    /// overflow). The batch is cut to what `max_batch_memory` admits.
    fn warm_up(
        &self,
        batch: usize,
        image_side: u32,
        max_batch_memory: usize,
    ) -> Result<(), ModelError>;

    /// Starts the inference thread.
    fn into_engine(
        self: Box<Self>,
        limits: ServiceLimits,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<(Arc<dyn Engine>, std::thread::JoinHandle<()>)>;
}

/// The prompt the warm-up gives promptable models: the paper's best, filled
/// with a MetaWorld object.
pub const WARMUP_PROMPT: &str =
    "Do not describe background features. Focus on the robot arm and the drawer.";

/// The prompt the warm-up gives text-only models: a task instruction, short
/// enough for any tokenizer's limit.
pub const TEXT_WARMUP_PROMPT: &str = "open the drawer";

/// A boxed future, for the object-safe [`Engine`].
pub type BoxFuture<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

/// What an item gets back: one embedding per planned output.
type ItemResult = Result<Vec<Embedding>, ServiceError>;

/// A request's embeddings (per item, per output) and where its time went.
pub type EngineOutput = Result<(Vec<Vec<Embedding>>, Timings), ServiceError>;

/// A started model: prepares, queues and runs planned items.
pub trait Engine: Send + Sync {
    /// Every item's embeddings (one per planned output), by `deadline`.
    fn embed(
        &self,
        items: Vec<ItemInput>,
        plans: Vec<ItemPlan>,
        deadline: Instant,
    ) -> BoxFuture<'_, EngineOutput>;

    fn queue_len(&self) -> usize;

    /// Stops accepting work; queued items still finish.
    fn close(&self);
}

impl<M: EmbedModel> Servable for M {
    fn info(&self) -> &ModelInfo {
        EmbedModel::info(self)
    }

    fn warm_up(
        &self,
        batch: usize,
        image_side: u32,
        max_batch_memory: usize,
    ) -> Result<(), ModelError> {
        let info = EmbedModel::info(self);
        let side = image_side.max(1);
        let image = DynamicImage::ImageRgb8(image::RgbImage::from_pixel(
            side,
            side,
            image::Rgb([128, 128, 128]),
        ));
        let item = if info.text_only {
            self.prepare(None, Some(TEXT_WARMUP_PROMPT))?
        } else {
            self.prepare(Some(&image), info.promptable.then_some(WARMUP_PROMPT))?
        };
        let last = Taps::new([info.num_hidden_states.saturating_sub(1)]);
        let cost = self.working_bytes(&item, 1, 0).max(1);
        let batch = batch.min(max_batch_memory / cost).max(1);
        let hidden = self.forward(item.tower, &vec![&item.input; batch], &last)?;
        let finite = match hidden.layers.last() {
            Some(last) => last
                .to_dtype(DType::F32)
                .and_then(|t| t.abs())
                .and_then(|t| t.max_all())
                .and_then(|t| t.to_scalar::<f32>())?
                .is_finite(),
            None => false,
        };
        if finite {
            Ok(())
        } else {
            Err(ModelError::InvalidInput(
                "the model gives NaN or infinity".into(),
            ))
        }
    }

    fn into_engine(
        self: Box<Self>,
        limits: ServiceLimits,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<(Arc<dyn Engine>, std::thread::JoinHandle<()>)> {
        let model: Arc<M> = Arc::from(self);
        let worker_model = model.clone();
        let (batch_metrics, pass_metrics) = (metrics.clone(), metrics.clone());
        // The inference thread reaches its own queue between generation
        // steps; the queue exists only once started.
        let own_queue: Arc<OnceLock<Queue<Job<M::Input>, ItemResult>>> = Arc::default();
        let worker_queue = own_queue.clone();
        let (queue, handle) = Queue::start(
            limits.max_queued_items,
            limits.batch,
            move |jobs: Vec<Job<M::Input>>| {
                let model = worker_model.as_ref();
                let between = || {
                    if let Some(queue) = worker_queue.get() {
                        serve_prompts_now(model, queue, limits.batch, &pass_metrics);
                    }
                };
                run_batch(model, jobs, &pass_metrics, &between)
            },
            move |stats| {
                batch_metrics.record_batch(stats.items, Duration::from_secs_f64(stats.seconds))
            },
        )?;
        let _ = own_queue.set(queue.clone());
        let engine = Typed {
            max_prompt_bytes: max_prompt_bytes(model.max_prompt_tokens()),
            model,
            queue,
            preprocess: Arc::new(Semaphore::new(limits.preprocess_workers.max(1))),
            metrics,
            image_limits: limits.image,
        };
        Ok((Arc::new(engine), handle))
    }
}

/// The engine of one family.
struct Typed<M: EmbedModel> {
    model: Arc<M>,
    queue: Queue<Job<M::Input>, ItemResult>,
    preprocess: Arc<Semaphore>,
    metrics: Arc<Metrics>,
    image_limits: ImageLimits,
    /// Longest prompt taken, in bytes ([`max_prompt_bytes`]).
    max_prompt_bytes: usize,
}

/// Between the steps of a generation (on the inference thread): runs and
/// answers the queued items that generate nothing, so a prompt request sent
/// during a long answer does not wait for all of it. Their batch holds no
/// generation, so this never nests.
fn serve_prompts_now<M: EmbedModel>(
    model: &M,
    queue: &Queue<Job<M::Input>, ItemResult>,
    limits: BatchLimits,
    metrics: &Metrics,
) {
    let quick = |job: &Job<M::Input>| job.plan.answer_taps.is_empty();
    let stats = queue.run_now(limits, quick, |jobs| {
        run_batch(model, jobs, metrics, &|| {})
    });
    if let Some(stats) = stats {
        metrics.record_batch(stats.items, Duration::from_secs_f64(stats.seconds));
    }
}

impl<M: EmbedModel> Engine for Typed<M> {
    fn embed(
        &self,
        items: Vec<ItemInput>,
        plans: Vec<ItemPlan>,
        deadline: Instant,
    ) -> BoxFuture<'_, EngineOutput> {
        Box::pin(self.run(items, plans, deadline))
    }

    fn queue_len(&self) -> usize {
        self.queue.len()
    }

    fn close(&self) {
        self.queue.close();
    }
}

impl<M: EmbedModel> Typed<M> {
    /// Decodes, preprocesses, queues and awaits `items`.
    ///
    /// Every job of the request carries its [`Ticket`]: when the request
    /// fails, its client hangs up (this future is dropped) or its deadline
    /// passes, jobs not yet started never start and a generation in progress
    /// drops the row at its next token.
    async fn run(
        &self,
        items: Vec<ItemInput>,
        plans: Vec<ItemPlan>,
        deadline: Instant,
    ) -> EngineOutput {
        let started = Instant::now();
        for (index, item) in items.iter().enumerate() {
            check_prompt(self.model.as_ref(), index, item, self.max_prompt_bytes)?;
        }
        let mut admission = self.queue.try_admit(items.len())?;
        let (ticket, _cancel_on_drop) = Ticket::new(deadline);
        // All items of the request are prepared in parallel on the pool; each
        // job holds its item's admission permit until it is done.
        let mut jobs = Vec::with_capacity(items.len());
        for (index, item) in items.into_iter().enumerate() {
            let pool = self.preprocess.clone();
            let model = self.model.clone();
            let limits = self.image_limits;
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
                    prepare_item(model.as_ref(), index, item, &limits, &ticket)
                })
                .await
                .map_err(|e| ServiceError::Model(format!("preprocessing task failed: {e}")))??;
                Ok::<_, ServiceError>((prepared, permit))
            }));
        }
        let model_ref = self.model.as_ref();
        let collect = async {
            let mut queued = Vec::with_capacity(jobs.len());
            for (job, plan) in jobs.into_iter().zip(plans) {
                let (prepared, permit) = job.await.map_err(|e| {
                    ServiceError::Model(format!("preprocessing task failed: {e}"))
                })??;
                if let Some(permit) = permit {
                    admission.merge(permit);
                }
                let kept = plan.prompt_taps.indices().len() + plan.answer_taps.indices().len();
                let cost = model_ref.working_bytes(&prepared, kept, plan.max_new_tokens);
                let index = queued.len();
                queued.push((
                    Job {
                        index,
                        prepared,
                        plan,
                        ticket: ticket.clone(),
                    },
                    cost,
                ));
            }
            Ok::<_, ServiceError>(queued)
        };
        let queued = tokio::time::timeout_at(deadline.into(), collect)
            .await
            .map_err(|_| ServiceError::Timeout)??;
        let preprocess = started.elapsed();
        let receivers = self.queue.push(admission, queued, deadline);
        let answers = tokio::time::timeout_at(deadline.into(), join_in_order(receivers))
            .await
            .map_err(|_| ServiceError::Timeout)?;
        let mut timings = Timings {
            preprocess,
            ..Timings::default()
        };
        let mut out = Vec::with_capacity(answers.len());
        for answer in answers {
            let done = answer?;
            timings.queue = timings.queue.max(done.queued);
            timings.inference = timings.inference.max(done.inference);
            out.push(done.output?);
        }
        Ok((out, timings))
    }
}

/// Refuses, before any work, a prompt longer than `max_bytes` (422) or
/// holding text the model's processor reads as an image placeholder (400):
/// either would cost the request's preprocessing for nothing, and a
/// placeholder would reach the batch as image tokens without an image.
fn check_prompt<M: EmbedModel>(
    model: &M,
    index: usize,
    item: &ItemInput,
    max_bytes: usize,
) -> Result<(), ServiceError> {
    let Some(prompt) = &item.prompt else {
        return Ok(());
    };
    let param = Some(format!("items[{index}].prompt"));
    if prompt.len() > max_bytes {
        return Err(ServiceError::Unprocessable {
            param,
            message: format!(
                "items[{index}].prompt has {} bytes; this model takes at most {max_bytes} ({} positions x {} bytes, at least {}): shorten it",
                prompt.len(),
                model.max_prompt_tokens(),
                super::PROMPT_BYTES_PER_TOKEN,
                super::MIN_PROMPT_BYTES,
            ),
        });
    }
    model
        .image_markers()
        .check(prompt)
        .map_err(|e| ServiceError::from_item(index, "prompt", e))
}

/// Decodes one item's image and lets the model prepare it, unless its
/// request has given up in between (decoding a large image takes a while).
fn prepare_item<M: EmbedModel>(
    model: &M,
    index: usize,
    item: ItemInput,
    limits: &ImageLimits,
    ticket: &Ticket,
) -> Result<Prepared<M::Input>, ServiceError> {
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
    ticket.check()?;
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
async fn join_in_order(
    receivers: Vec<tokio::sync::oneshot::Receiver<Reply<ItemResult>>>,
) -> Vec<Result<Done<ItemResult>, ServiceError>> {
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
