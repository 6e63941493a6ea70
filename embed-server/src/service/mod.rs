//! The embedding service: one loaded model behind the batching queue.
//!
//! A request is validated against the model and planned ([`resolve`]: per
//! item, which hidden states to tap and how to pool each requested output),
//! then handed to the model's [`Engine`](engine::Engine): its items are
//! decoded and preprocessed on a bounded blocking pool (so image work never
//! stalls the async runtime nor the model) and queued; the inference thread
//! runs each batch ([`batch`]) with one forward per tower and one batched
//! generation, and pools every output of every item.

mod batch;
mod engine;
mod ticket;

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::images::ImageLimits;
use crate::metrics::Metrics;
use crate::models::{ModelError, ModelInfo, SourceRule, Taps, Tower};
use crate::pooling::{Reduce, Source, layer_index};
use crate::queue::{BatchLimits, QueueError};

pub use engine::{Engine, Servable};
pub use ticket::Ticket;

/// One item of a request: an image, a prompt, or both (promptable models).
#[derive(Debug, Clone, Default)]
pub struct ItemInput {
    /// Encoded image bytes (PNG, JPEG).
    pub image: Option<Vec<u8>>,
    pub prompt: Option<String>,
}

/// The `layer` a request gets when it names none: the next-to-last hidden
/// state, the paper's best.
pub const DEFAULT_LAYER: i64 = -2;

fn default_layer() -> i64 {
    DEFAULT_LAYER
}

// The HTTP routes read it as it is (an entry of `outputs`; the single form
// fills one from `layer`, `source`, `reduce`, `normalize`); its doc is the
// OpenAPI schema's description.
/// One representation: which hidden state, which positions, how pooled.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = Output)]
pub struct OutputSpec {
    /// Index into the `hidden_states` tuple (0 = embeddings, negative from
    /// the end).
    #[serde(default = "default_layer")]
    #[schema(default = -2)]
    pub layer: i64,
    #[serde(default)]
    pub source: Source,
    #[serde(default)]
    pub reduce: Reduce,
    /// L2-normalise the vector.
    #[serde(default)]
    pub normalize: bool,
}

/// What a request asks for, shared by every item.
#[derive(Debug, Clone, PartialEq)]
pub struct EmbedOptions {
    /// At least one; each item gets one vector per output, in this order.
    pub outputs: Vec<OutputSpec>,
    pub max_new_tokens: Option<usize>,
    /// Whether the outputs came as a list (`outputs`), which names the
    /// fields at fault `outputs[j].layer` rather than `layer`.
    pub listed: bool,
    /// The vector width the client requires (OpenAI's `dimensions`),
    /// checked with the rest of the request before any image is decoded.
    pub dimensions: Option<usize>,
}

impl EmbedOptions {
    /// The single-output form.
    pub fn single(output: OutputSpec, max_new_tokens: Option<usize>) -> Self {
        Self {
            outputs: vec![output],
            max_new_tokens,
            listed: false,
            dimensions: None,
        }
    }

    fn param(&self, j: usize, field: &str) -> String {
        if self.listed {
            format!("outputs[{j}].{field}")
        } else {
            field.to_string()
        }
    }
}

/// Most outputs one request may ask for.
pub const MAX_OUTPUTS: usize = 32;

/// Answer length for `source=generated` when a request gives none: long
/// enough for a short description, short enough to keep generation cheap.
/// The paper does not state its value.
pub const DEFAULT_MAX_NEW_TOKENS: usize = 32;

/// The server's default bound on `max_new_tokens` (`--max-new-tokens-limit`):
/// a generation holds the inference thread, so one request must not be able
/// to ask for thousands of tokens.
pub const DEFAULT_MAX_NEW_TOKENS_LIMIT: usize = 256;

/// Bytes of prompt text allowed per position of the model
/// ([`max_prompt_bytes`]): far more than any tokenizer's longest token
/// takes, so a prompt that fits the model always passes.
pub const PROMPT_BYTES_PER_TOKEN: usize = 64;

/// The floor of [`max_prompt_bytes`], for models with few positions whose
/// text towers truncate (CLIP's 77): prompts this long are tokenised in
/// milliseconds.
pub const MIN_PROMPT_BYTES: usize = 64 * 1024;

/// The most bytes a prompt may have, checked before any rendering or
/// tokenising (422 above it): `max_prompt_tokens` (the model's positions)
/// times [`PROMPT_BYTES_PER_TOKEN`], at least [`MIN_PROMPT_BYTES`]. Without
/// it a prompt of tens of megabytes (within the body limit) would hold a
/// preprocessing worker for a minute and gigabytes of memory only to be
/// refused as too long.
pub fn max_prompt_bytes(max_prompt_tokens: usize) -> usize {
    max_prompt_tokens
        .saturating_mul(PROMPT_BYTES_PER_TOKEN)
        .max(MIN_PROMPT_BYTES)
}

/// One output, resolved against an item's tower.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResolvedOutput {
    /// Resolved (non-negative) index into the hidden-states tuple.
    pub layer: usize,
    pub source: Source,
    pub reduce: Reduce,
    pub normalize: bool,
}

/// What the inference thread does for one item.
#[derive(Debug, Clone, PartialEq)]
pub struct ItemPlan {
    pub outputs: Vec<ResolvedOutput>,
    /// Hidden states the forward pass keeps (empty: no prompt or OTTER
    /// output).
    pub prompt_taps: Taps,
    /// Hidden states kept at the answer's positions (empty: no generation).
    pub answer_taps: Taps,
    pub max_new_tokens: usize,
}

impl ItemPlan {
    fn new(outputs: Vec<ResolvedOutput>, max_new_tokens: usize) -> Self {
        let taps = |forward| {
            Taps::new(
                outputs
                    .iter()
                    .filter(|o| o.source.is_forward() == forward)
                    .map(|o| o.layer),
            )
        };
        Self {
            prompt_taps: taps(true),
            answer_taps: taps(false),
            outputs,
            max_new_tokens,
        }
    }
}

/// One output of one item.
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

/// A request's results: per item, one embedding per output.
#[derive(Debug, Clone)]
pub struct EmbedOutput {
    pub items: Vec<Vec<Embedding>>,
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
            | ModelError::NoTextAware { .. }
            | ModelError::TextOnly { .. }
            | ModelError::PromptTooLong { .. }
            | ModelError::TooManyNewTokens { .. } => Self::Unprocessable { param, message },
            ModelError::Cancelled => Self::Timeout,
            ModelError::InvalidInput(_)
            | ModelError::ImageMarkerInPrompt { .. }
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
                max_cost: 4 << 30,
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
    engine: Arc<dyn Engine>,
    pub limits: ServiceLimits,
}

impl EmbeddingService {
    /// Starts the inference thread for `model`; batches and items are
    /// recorded in `metrics`.
    pub fn start(
        model: Box<dyn Servable>,
        model_name: String,
        revision: Option<String>,
        limits: ServiceLimits,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<(Self, std::thread::JoinHandle<()>)> {
        let info = model.info().clone();
        let (engine, handle) = model.into_engine(limits, metrics)?;
        Ok((
            Self {
                info,
                model_name,
                revision,
                engine,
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
        self.engine.queue_len()
    }

    /// Stops accepting work; queued items still finish.
    pub fn close(&self) {
        self.engine.close();
    }

    /// Checks `options` against the model for each item's tower and plans
    /// each item; fails before any work is done. Returns the plans and the
    /// width of every vector.
    fn resolve(
        &self,
        items: &[ItemInput],
        options: &EmbedOptions,
    ) -> Result<(Vec<ItemPlan>, usize), ServiceError> {
        let info = &self.info;
        let count = options.outputs.len();
        if count == 0 || count > MAX_OUTPUTS {
            return Err(ServiceError::Invalid {
                param: Some("outputs".into()),
                message: format!("`outputs` holds {count}; give 1 to {MAX_OUTPUTS}"),
            });
        }
        let generates = options
            .outputs
            .iter()
            .position(|o| o.source == Source::Generated);
        if let Some(j) = generates
            && !info.can_generate
        {
            return Err(ServiceError::unprocessable(
                options.param(j, "source"),
                format!(
                    "source=generated needs a generative model; `{}` is an encoder: use source=prompt",
                    info.model_type
                ),
            ));
        }
        let rules = info.extra_sources();
        let rule = self.extra_source_rule(options, &rules)?;
        // The source a non-promptable model embeds an image and its prompt
        // together as, if any: such items are refused for other sources.
        let pairs = rules
            .iter()
            .find(|r| r.image_and_prompt && !info.promptable);
        let max_new_tokens = match (generates, options.max_new_tokens) {
            (Some(_), Some(0)) => {
                return Err(ServiceError::unprocessable(
                    "max_new_tokens",
                    "max_new_tokens must be at least 1",
                ));
            }
            (Some(_), Some(n)) if n > self.limits.max_new_tokens => {
                return Err(ServiceError::unprocessable(
                    "max_new_tokens",
                    format!(
                        "max_new_tokens is {n}; this server allows at most {} (--max-new-tokens-limit)",
                        self.limits.max_new_tokens
                    ),
                ));
            }
            (Some(_), n) => n.unwrap_or(DEFAULT_MAX_NEW_TOKENS.min(self.limits.max_new_tokens)),
            (None, Some(_)) => {
                return Err(ServiceError::unprocessable(
                    "max_new_tokens",
                    "max_new_tokens only applies to source=generated",
                ));
            }
            (None, None) => 0,
        };
        let mut plans = Vec::with_capacity(items.len());
        let mut width = None;
        for (i, item) in items.iter().enumerate() {
            let (count, hidden_size) = self.item_widths(i, item, rule.as_ref(), pairs)?;
            let outputs = options
                .outputs
                .iter()
                .enumerate()
                .map(|(j, o)| {
                    let layer = layer_index(o.layer, count).map_err(|e| {
                        ServiceError::unprocessable(
                            options.param(j, "layer"),
                            format!("items[{i}]: {e}"),
                        )
                    })?;
                    if rule.is_some_and(|r| r.source == o.source && r.last_layer_only)
                        && layer + 1 != count
                    {
                        return Err(ServiceError::unprocessable(
                            options.param(j, "layer"),
                            format!(
                                "source={} reads the last layer only: use layer -1 (or {}), not {}",
                                o.source.name(),
                                count - 1,
                                o.layer
                            ),
                        ));
                    }
                    Ok(ResolvedOutput {
                        layer,
                        source: o.source,
                        reduce: o.reduce,
                        normalize: o.normalize,
                    })
                })
                .collect::<Result<Vec<_>, ServiceError>>()?;
            if *width.get_or_insert(hidden_size) != hidden_size {
                return Err(ServiceError::unprocessable(
                    "items",
                    "images and prompts of this model give vectors of different widths: send them in separate requests",
                ));
            }
            plans.push(ItemPlan::new(outputs, max_new_tokens));
        }
        let width = width.unwrap_or(info.hidden_size);
        if let Some(d) = options.dimensions
            && d != width
        {
            return Err(ServiceError::unprocessable(
                "dimensions",
                format!(
                    "dimensions={d}, but this model's vectors have {width} (no truncation is done)"
                ),
            ));
        }
        Ok((plans, width))
    }

    /// The rule of the one source beyond `prompt` and `generated` that
    /// `options` asks for, if any, checked against the model's `rules`
    /// ([`ModelInfo::extra_sources`]): the model serves it, a source whose
    /// items are an image and a prompt together is the request's only one,
    /// and its outputs use the `reduce` it takes.
    fn extra_source_rule(
        &self,
        options: &EmbedOptions,
        rules: &[SourceRule],
    ) -> Result<Option<SourceRule>, ServiceError> {
        let info = &self.info;
        let Some(j) = options
            .outputs
            .iter()
            .position(|o| !matches!(o.source, Source::Prompt | Source::Generated))
        else {
            return Ok(None);
        };
        let source = options.outputs[j].source;
        let Some(rule) = rules.iter().find(|r| r.source == source).copied() else {
            let (what, served_by) = source.describe();
            return Err(ServiceError::unprocessable(
                options.param(j, "source"),
                format!(
                    "source={} ({what}) needs {served_by}; `{}` has none",
                    source.name(),
                    info.model_type
                ),
            ));
        };
        let together = rule.image_and_prompt && !info.promptable;
        if let Some(k) = options.outputs.iter().position(|o| o.source != source)
            && together
        {
            return Err(ServiceError::unprocessable(
                options.param(k, "source"),
                format!(
                    "source={} takes an image with its prompt, every other source one or the other: ask for them in separate requests",
                    source.name()
                ),
            ));
        }
        if let Some(reduce) = rule.reduce
            && let Some(k) = options
                .outputs
                .iter()
                .position(|o| o.source == source && o.reduce != reduce)
        {
            return Err(ServiceError::unprocessable(
                options.param(k, "reduce"),
                format!(
                    "source={} pools its rows one way only: use reduce={}",
                    source.name(),
                    reduce.name()
                ),
            ));
        }
        Ok(Some(rule))
    }

    /// The hidden-state count and vector width of item `i`: an item without
    /// an image goes to the text tower; one with an image to the vision
    /// tower, or for promptable models (whose info describes the language
    /// model) to the language model; for a source whose items are an image
    /// and its prompt together (`rule`, the request's only source), both go
    /// to the model together; an image with a prompt for another source is
    /// refused when the model embeds them together only as `pairs`.
    fn item_widths(
        &self,
        i: usize,
        item: &ItemInput,
        rule: Option<&SourceRule>,
        pairs: Option<&SourceRule>,
    ) -> Result<(usize, usize), ServiceError> {
        let info = &self.info;
        let refuse = |field: &str, message: String| {
            Err(ServiceError::unprocessable(
                format!("items[{i}].{field}"),
                format!("items[{i}] {message}"),
            ))
        };
        let together = rule.filter(|r| r.image_and_prompt && !info.promptable);
        match (together, &item.image, &item.prompt, &info.text) {
            (Some(r), Some(_), Some(_), _) => Ok((info.num_hidden_states, r.width)),
            (Some(r), image, _, _) => {
                let missing = if image.is_some() { "prompt" } else { "image" };
                refuse(
                    missing,
                    format!(
                        "has no {missing}: source={} needs an image and a prompt (the task instruction)",
                        r.source.name()
                    ),
                )
            }
            (None, Some(_), _, _) if info.text_only => refuse(
                "image",
                format!(
                    "has an image and `{}` is a text-only encoder: send a prompt without an image",
                    info.model_type
                ),
            ),
            (None, Some(_), Some(_), _) if pairs.is_some() => refuse(
                "prompt",
                pairs
                    .map(|p| format!(
                        "has an image and a prompt: `{}` embeds them together only as {} (source={}); send one or the other for source=prompt",
                        info.model_type,
                        p.source.describe().0,
                        p.source.name()
                    ))
                    .unwrap_or_default(),
            ),
            (None, Some(_), _, _) => Ok((info.num_hidden_states, info.hidden_size)),
            (None, None, _, Some(text)) => Ok((text.num_hidden_states, text.hidden_size)),
            (None, None, _, None) => refuse(
                "image",
                format!(
                    "has no image and `{}` has no text tower: every item needs an image",
                    info.model_type
                ),
            ),
        }
    }

    /// Validates, plans, decodes, preprocesses, queues and awaits `items`.
    pub async fn embed(
        &self,
        items: Vec<ItemInput>,
        options: EmbedOptions,
    ) -> Result<EmbedOutput, ServiceError> {
        let started = Instant::now();
        let deadline = started + self.limits.request_timeout;
        let (plans, hidden_size) = self.resolve(&items, &options)?;
        let (items, timings) = self.engine.embed(items, plans, deadline).await?;
        Ok(EmbedOutput {
            items,
            hidden_size,
            timings,
        })
    }
}
