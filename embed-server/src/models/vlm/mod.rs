//! The parts the LLaVA-style families compose, and [`Composed`], the model
//! they make: a vision tower, a connector ([`projector`]) and a causal LM
//! from [`crate::models::text`]; the image's features replace its
//! placeholder tokens (`ChatLm::merge_image_features`) and the decoder runs
//! with 1-D rotary positions. A family — LLaVA-NeXT / OneVision
//! ([`crate::models::llava`]), Pixtral ([`crate::models::pixtral`]),
//! Aya-Vision ([`crate::models::aya_vision`]), SmolVLM
//! ([`crate::models::smolvlm`]) — is its config, its
//! processor and its [`ImagePath`]: how an image becomes tiles and the text
//! that stands for it, and how tiles become features. The prompt pass,
//! decoding and serving are [`Composed`]'s, the same for all of them.
//!
//! Weights load lazily in any of the namings checkpoints carry
//! ([`weights`]): the hub's (`vision_tower.vision_model.*` — Pixtral's
//! `vision_tower.*` —, `multi_modal_projector.*`, `language_model.model.*`,
//! `language_model.lm_head.*`, `image_newline`), transformers 5's module
//! paths (`model.vision_tower.*`, `model.language_model.*`, `lm_head.*`,
//! ...) and what transformers 5.23 writes (`vision_tower.*` without
//! `vision_model.`); Idefics3-style checkpoints name the tower
//! `model.vision_model.*` and the decoder `model.text_model.*`.

mod config;
mod got_ocr2;
mod processor;
mod projector;

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use image::DynamicImage;

pub use config::{
    ComposedConfig, ComposedDefaults, TowerShape, encoder_layer_parameters, siglip_parameters,
    siglip_tower,
};
pub use got_ocr2::GotOcr2Tiler;
pub use processor::Tiles;
pub(crate) use processor::{bad, processor_configs};
pub use projector::{
    FeatureSelect, MlpProjector, ShuffleDims, ShuffleProjector, avg_pool, pixel_shuffle,
};

use super::chat::{ImagePrompter, ImageText};
use super::chat_vlm::{ChatLm, ChatVlm};
use super::decoder::{Decoder, RopeAngles};
use super::text::generation_eos;
use super::weights::LazySafetensors;
use super::{ImageMarkers, ImageSize, ModelError, ModelInfo, Result, Taps};

/// One item, processed.
#[derive(Debug, Clone)]
pub struct VlmInput {
    /// The prompt's ids with the image's text in place of its placeholder.
    pub input_ids: Vec<u32>,
    pub tiles: Tiles,
}

impl VlmInput {
    pub fn seq_len(&self) -> usize {
        self.input_ids.len()
    }
}

/// How a family's image becomes decoder features.
pub trait ImagePath: Send + Sync + 'static {
    /// The shared keys of the family's config.
    fn common(&self) -> &ComposedConfig;

    /// One image's tiles and the text that stands for it in the prompt.
    fn process(&self, image: &DynamicImage) -> Result<(Tiles, ImageText)>;

    /// Each item's image features `[tokens, D]`, one per image token its
    /// text holds, on `lm`'s device and dtype; the tiles are checked first.
    fn features(&self, batch: &[&Tiles], lm: &ChatLm) -> Result<Vec<Tensor>>;

    /// Whether each run of image tokens attends to itself bidirectionally
    /// (Gemma-3's `token_type_ids` mask); causal by default.
    fn bidirectional_images(&self) -> bool {
        false
    }
}

/// The features of several items' `pixel_values` at once: one pass of the
/// `tower` (on `lm`'s device and dtype) over them all, the states `select`
/// reads, through the `projector`.
pub fn encode(
    pixels: &[&Tensor],
    lm: &ChatLm,
    select: &FeatureSelect,
    tower: impl FnOnce(&Tensor, &Taps) -> candle_core::Result<Vec<Tensor>>,
    projector: &impl Module,
) -> Result<Tensor> {
    let pixels = Tensor::cat(pixels, 0)?
        .to_device(&lm.device)?
        .to_dtype(lm.dtype)?;
    let states = tower(&pixels, &select.taps())?;
    Ok(projector.forward(&select.select(&states)?)?)
}

/// A tiles tensor whose shape is not what its image size gives.
pub fn bad_tiles(tiles: &Tiles, want: &str) -> ModelError {
    ModelError::InvalidInput(format!(
        "pixel values {:?} for {want}",
        tiles.pixel_values.dims()
    ))
}

/// A composed VLM: its image path `P`, its prompter and its language model.
pub struct Composed<P> {
    pub(crate) path: P,
    prompter: ImagePrompter,
    lm: ChatLm,
    inv_freq: Vec<f32>,
    /// The sliding-window layers' frequencies where they have their own.
    sliding_freq: Option<Vec<f32>>,
    info: ModelInfo,
    /// Texts whose decoding ends an answer ([`Self::set_stops`]); none for
    /// most families.
    stop_words: Vec<String>,
}

/// The checkpoint's weights under transformers 5's module paths, whatever
/// naming its files use; `vision_probe` is a weight of the vision tower
/// under its prefix, which tells the tower's.
pub fn weights(
    dir: &Path,
    vision_probe: &str,
    device: &Device,
    dtype: DType,
) -> Result<VarBuilder<'static>> {
    let lazy = LazySafetensors::open(dir)?;
    let names: std::collections::HashSet<&str> = lazy.names().collect();
    // The first candidate holding a name that starts with `probe` under it.
    let pick = |candidates: &[&str], probe: &str| {
        candidates
            .iter()
            .find(|c| {
                let want = format!("{c}{probe}");
                names.iter().any(|n| n.starts_with(want.as_str()))
            })
            .or(candidates.first())
            .map(|c| c.to_string())
            .unwrap_or_default()
    };
    // (module path of transformers 5, the files' prefix)
    let prefixes: Vec<(&'static str, String)> = vec![
        (
            "model.vision_tower.",
            pick(
                &[
                    "model.vision_tower.",
                    "model.vision_tower.vision_model.",
                    "vision_tower.vision_model.",
                    "vision_tower.",
                    "model.vision_model.",
                    "vision_model.",
                ],
                vision_probe,
            ),
        ),
        (
            "model.multi_modal_projector.",
            pick(
                &["model.multi_modal_projector.", "multi_modal_projector."],
                "",
            ),
        ),
        (
            "model.image_newline",
            pick(&["model.image_newline", "image_newline"], ""),
        ),
        (
            "model.language_model.",
            pick(
                &[
                    "model.language_model.",
                    "language_model.model.",
                    "model.text_model.",
                ],
                "embed_tokens.weight",
            ),
        ),
        (
            "lm_head.",
            pick(&["lm_head.", "language_model.lm_head."], "weight"),
        ),
    ];
    drop(names);
    let file_name = move |module: &str| {
        for (path, file) in &prefixes {
            if let Some(rest) = module.strip_prefix(path) {
                return format!("{file}{rest}");
            }
        }
        module.to_string()
    };
    Ok(VarBuilder::from_backend(Box::new(lazy), dtype, device.clone()).rename_f(file_name))
}

/// What a family hands [`Composed::assemble`] besides its image path.
pub struct Assembly<'a> {
    pub dir: &'a Path,
    pub prompter: ImagePrompter,
    /// The checkpoint's weights ([`weights`]).
    pub vb: &'a VarBuilder<'static>,
    /// One crop's size and its tokens (the largest image's, for a family
    /// that takes images at their own size).
    pub image_size: ImageSize,
    pub image_tokens: usize,
    /// Parameters of the whole checkpoint, for the log.
    pub parameters: usize,
    pub device: &'a Device,
    pub dtype: DType,
}

impl<P: ImagePath> Composed<P> {
    /// The model of `path`, its language model loaded from `parts.vb`.
    pub fn assemble(path: P, parts: Assembly<'_>) -> Result<Self> {
        let config = path.common();
        let decoder = Decoder::load(
            &config.text.decoder,
            parts.vb.pp("model.language_model"),
            parts.vb.clone(),
        )?;
        let eos = generation_eos(parts.dir)?.unwrap_or_else(|| config.text.eos_token_ids.clone());
        tracing::info!(
            model_type = config.model_type,
            parameters = parts.parameters,
            gib = (parts.parameters * parts.dtype.size_in_bytes()) as f64 / (1u64 << 30) as f64,
            "weights"
        );
        let info = ModelInfo {
            model_type: config.model_type.clone(),
            hidden_size: config.text.decoder.hidden_size,
            num_hidden_states: decoder.num_layers() + 1,
            image_size: parts.image_size,
            num_image_tokens: parts.image_tokens,
            promptable: true,
            text_only: false,
            has_text_tower: false,
            text: None,
            can_generate: true,
            otter: None,
            lora: None,
        };
        Ok(Self {
            inv_freq: config.text.inverse_frequencies(),
            sliding_freq: config
                .text
                .sliding_rope
                .as_ref()
                .map(|_| config.text.sliding_inverse_frequencies()),
            lm: ChatLm {
                decoder,
                eos,
                max_positions: config.text.max_position_embeddings,
                device: parts.device.clone(),
                dtype: parts.dtype,
            },
            prompter: parts.prompter,
            path,
            info,
            stop_words: Vec::new(),
        })
    }

    /// Replaces what ends an answer, for a family whose code stops by its
    /// own rules rather than `generation_config.json`'s: the `eos` ids, and
    /// the decoded answer ending with one of `stop_words` once line breaks
    /// are dropped (Sa2VA's `StopWordStoppingCriteria`).
    pub(crate) fn set_stops(&mut self, eos: Vec<u32>, stop_words: Vec<String>) {
        self.lm.eos = eos;
        self.stop_words = stop_words;
    }

    /// The processor's outputs for one image and prompt (CPU only).
    pub fn process(&self, image: &DynamicImage, prompt: &str) -> Result<VlmInput> {
        let (tiles, text) = self.path.process(image)?;
        let input_ids = self.prompter.ids(prompt, &text)?;
        Ok(VlmInput { input_ids, tiles })
    }

    fn check_ids(&self, item: &VlmInput) -> Result<()> {
        let vocab = self.lm.decoder.vocab_size();
        match item.input_ids.iter().find(|&&i| i as usize >= vocab) {
            Some(id) => Err(ModelError::InvalidInput(format!(
                "token id {id} outside the vocabulary of {vocab}"
            ))),
            None => Ok(()),
        }
    }

    /// Embeddings (hidden state 0) of a right-padded batch, the image
    /// features in place of the image tokens, and its rotary angles.
    fn embed_batch(&self, batch: &[&VlmInput]) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        if batch.is_empty() {
            return Err(ModelError::InvalidInput("empty batch".into()));
        }
        for item in batch {
            self.check_ids(item)?;
        }
        let tiles: Vec<&Tiles> = batch.iter().map(|i| &i.tiles).collect();
        let features = self.path.features(&tiles, &self.lm)?;
        let ids = batch.iter().map(|i| i.input_ids.as_slice());
        let x = self
            .lm
            .merge_image_features(ids.zip(&features), self.path.common().image_token_id)?;
        let rope = self.angles(&self.inv_freq, batch, None)?;
        let lengths = batch.iter().map(|i| i.seq_len()).collect();
        Ok((x, rope, lengths))
    }

    /// 1-D rotary angles at `inv_freq` of `rows` ([`rope_1d`]).
    fn angles(
        &self,
        inv_freq: &[f32],
        rows: &[&VlmInput],
        step: Option<usize>,
    ) -> Result<RopeAngles> {
        let lengths: Vec<usize> = rows.iter().map(|i| i.seq_len()).collect();
        rope_1d(inv_freq, &lengths, step, &self.lm.device)
    }
}

/// 1-D rotary angles at `inv_freq` for rows of `lengths` tokens: of the
/// prompts padded to the longest (`step` `None`), or of each row's
/// decoding step `step` (position `length + step`).
pub fn rope_1d(
    inv_freq: &[f32],
    lengths: &[usize],
    step: Option<usize>,
    device: &Device,
) -> Result<RopeAngles> {
    let (positions, t): (Vec<u32>, usize) = match step {
        None => {
            let s = lengths.iter().copied().max().unwrap_or(0);
            (lengths.iter().flat_map(|_| 0..s as u32).collect(), s)
        }
        Some(step) => (lengths.iter().map(|&l| (l + step) as u32).collect(), 1),
    };
    Ok(RopeAngles::from_positions(
        inv_freq,
        &positions,
        lengths.len(),
        t,
        device,
    )?)
}

impl<P: ImagePath> ChatVlm for Composed<P> {
    type Input = VlmInput;

    fn markers(&self) -> &ImageMarkers {
        self.prompter.markers()
    }

    fn lm(&self) -> &ChatLm {
        &self.lm
    }

    fn model_info(&self) -> &ModelInfo {
        &self.info
    }

    fn process(&self, image: &DynamicImage, prompt: &str) -> Result<VlmInput> {
        Composed::process(self, image, prompt)
    }

    fn seq_len(input: &VlmInput) -> usize {
        input.seq_len()
    }

    fn embed_prompts(&self, batch: &[&VlmInput]) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        self.embed_batch(batch)
    }

    fn step_angles(&self, rows: &[&VlmInput], step: usize) -> Result<RopeAngles> {
        self.angles(&self.inv_freq, rows, Some(step))
    }

    fn sliding_angles(
        &self,
        rows: &[&VlmInput],
        step: Option<usize>,
    ) -> Result<Option<RopeAngles>> {
        self.sliding_freq
            .as_ref()
            .map(|f| self.angles(f, rows, step))
            .transpose()
    }

    fn ends_answer(&self, answer: &[u32]) -> bool {
        if answer.last().is_some_and(|t| self.lm.eos.contains(t)) {
            return true;
        }
        if self.stop_words.is_empty() {
            return false;
        }
        // Ids the tokenizer lacks decode to nothing, as a stop word never
        // ends them.
        let Ok(text) = self.prompter.decode(answer) else {
            return false;
        };
        let text = text.replace(['\r', '\n'], "");
        self.stop_words.iter().any(|w| text.ends_with(w.as_str()))
    }

    fn attention_blocks(&self, rows: &[&VlmInput]) -> Vec<Vec<std::ops::Range<usize>>> {
        let image = self.path.common().image_token_id;
        rows.iter()
            .map(|r| {
                if self.path.bidirectional_images() {
                    token_runs(&r.input_ids, image)
                } else {
                    Vec::new()
                }
            })
            .collect()
    }
}

/// The maximal runs of `token` in `ids`.
fn token_runs(ids: &[u32], token: u32) -> Vec<std::ops::Range<usize>> {
    let mut runs = Vec::new();
    let mut start = None;
    for (i, &id) in ids.iter().chain(std::iter::once(&!token)).enumerate() {
        match (id == token, start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                runs.push(s..i);
                start = None;
            }
            _ => {}
        }
    }
    runs
}
