//! The LLaVA family: `llava_next` (LLaVA-NeXT, UniME, E5-V),
//! `llava_onevision` (LLaVA-OneVision) and `llava` with a Pixtral tower
//! (Pixtral): a vision tower, a two-layer projector and a causal LM composed
//! the LLaVA way.
//!
//! An item is an image and a prompt: the prompt is the checkpoint's chat
//! template around one user turn (image, then text); the image is tiled
//! "anyres" ([`processor`]): the whole image resized to one tile, then the
//! tiles of its best grid resolution. The tower's `vision_feature_layer`
//! features (class token dropped under the `default` strategy) are
//! projected, the tiles' features laid back on the grid, the padding cut
//! off to the image's aspect ("unpad"), OneVision's `anyres_max_N` scaling
//! applied (bilinear, when the grid holds more than about `N` tiles), and an
//! `image_newline` vector appended to every row; the whole image's features
//! come first. They replace the `<image>` tokens, expanded to that count,
//! and the decoder (Llama, Mistral or Qwen2: the shared
//! [`crate::models::decoder`]) runs with 1-D rotary positions. The
//! `hidden_states` are the decoder's, as transformers returns them.
//!
//! Aya-Vision (`aya_vision`, [`got_ocr2`]) tiles the image GotOcr2's way
//! (the grid of tiles closest to its aspect, then a thumbnail) through a
//! SigLIP tower; each tile's features are pixel-shuffled
//! ([`PixelShuffle`]) and projected through a SwiGLU, one feature per
//! `<|IMG_PATCH|>`, and the decoder is Cohere2.
//!
//! Pixtral ([`pixtral`]) instead takes the image at its own size (shrunk to
//! fit `longest_edge`, in whole patches) through the Pixtral encoder
//! ([`crate::models::pixtral`]); every patch's projected feature replaces
//! one `[IMG]`, the prompt carrying an `[IMG_BREAK]` after each patch row
//! and `[IMG_END]` for the last.
//!
//! Not candle-transformers' `llava`: it implements LLaVA-1.5/NeXT over its
//! own `llama` only, without the unpad of the tiles or OneVision's scaling,
//! and returns only the logits, never a per-layer state.
//!
//! Weights load lazily in any of the namings checkpoints carry: the hub's
//! (`vision_tower.vision_model.*` — Pixtral's `vision_tower.*` —,
//! `multi_modal_projector.*`,
//! `language_model.model.*`, `language_model.lm_head.*`, `image_newline`),
//! transformers 5's module paths (`model.vision_tower.*`,
//! `model.language_model.*`, `lm_head.*`, ...) and what transformers 5.23
//! writes (`vision_tower.*` without `vision_model.`).

mod config;
mod got_ocr2;
mod pixtral;
mod processor;

use std::path::Path;

use candle_core::{D, DType, Device, IndexOp, Module, Tensor};
use candle_nn::{Linear, VarBuilder};
use image::DynamicImage;

pub use config::{LlavaConfig, PixelShuffle, VisionConfig};
pub use got_ocr2::GotOcr2Processor;
pub use pixtral::PixtralProcessor;
pub use processor::{AnyresProcessor, Tiles, select_best_resolution};

use super::chat::{ImagePrompter, ImageSlot, ImageText};
use super::chat_vlm::{ChatLm, ChatVlm};
use super::decoder::{Decoder, RopeAngles};
use super::text::generation_eos;
use super::towers::VisionTower;
use super::weights::LazySafetensors;
use super::{
    Activation, ImageMarkers, ImageSize, ModelError, ModelInfo, Result, Taps, clip, read_json,
    siglip,
};

/// One item, processed.
#[derive(Debug, Clone)]
pub struct LlavaInput {
    /// The prompt's ids with the image token expanded.
    pub input_ids: Vec<u32>,
    pub tiles: Tiles,
}

impl LlavaInput {
    pub fn seq_len(&self) -> usize {
        self.input_ids.len()
    }
}

/// The tile encoder of the anyres families.
enum VisionEncoder {
    Clip(clip::Tower),
    Siglip(siglip::Tower),
}

/// How an image becomes decoder features.
enum ImagePath {
    /// LLaVA-NeXT / OneVision: anyres tiles through CLIP or SigLIP, the
    /// tile features unpadded, `newline` `[D]` after every row.
    Anyres {
        processor: AnyresProcessor,
        tower: VisionEncoder,
        newline: Tensor,
    },
    /// Pixtral: the image at its own size, one feature per patch.
    Pixtral {
        processor: PixtralProcessor,
        tower: super::pixtral::Tower,
    },
    /// Aya-Vision: GotOcr2 tiles through SigLIP, each tile's features
    /// pixel-shuffled; the tiles' features one after the other.
    Shuffled {
        processor: GotOcr2Processor,
        tower: siglip::Tower,
    },
}

impl VisionEncoder {
    fn forward(&self, pixels: &Tensor, taps: &Taps) -> candle_core::Result<Vec<Tensor>> {
        match self {
            Self::Clip(t) => t.forward(pixels, taps),
            Self::Siglip(t) => t.forward(pixels, taps),
        }
    }
}

enum Projector {
    /// LLaVA's `linear_2(act(linear_1(x)))`.
    Mlp {
        linear_1: Linear,
        act: Activation,
        linear_2: Linear,
    },
    /// Aya-Vision's (see [`PixelShuffle`]).
    Shuffle {
        factor: usize,
        layernorm: candle_nn::LayerNorm,
        linear_1: Linear,
        linear_2: Linear,
    },
}

impl Projector {
    /// `x` `[N, tokens, C]` (Aya: a square grid of tokens per tile).
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Self::Mlp {
                linear_1,
                act,
                linear_2,
            } => linear_2.forward(&act.forward(&linear_1.forward(x)?)?),
            Self::Shuffle {
                factor,
                layernorm,
                linear_1,
                linear_2,
            } => {
                let x = pixel_shuffle(x, *factor)?;
                let h = linear_1.forward(&layernorm.forward(&x)?)?;
                let half = h.dim(D::Minus1)? / 2;
                let value = h.narrow(D::Minus1, 0, half)?;
                let gate = h.narrow(D::Minus1, half, half)?;
                linear_2.forward(&(candle_nn::ops::silu(&gate)? * value)?)
            }
        }
    }
}

/// `AyaVisionMultiModalProjector.pixel_shuffle`, flattened: `x`
/// `[N, g*g, C]` (patches row-major) to `[N, (g/f)^2, f*f*C]`, the features
/// of each `f x f` block of patches side by side — row offset major, then
/// column offset, then channel — and the blocks row-major.
fn pixel_shuffle(x: &Tensor, f: usize) -> candle_core::Result<Tensor> {
    let (n, s, c) = x.dims3()?;
    let g = (s as f64).sqrt() as usize;
    if g * g != s || !g.is_multiple_of(f) {
        candle_core::bail!("{s} features are no square grid divisible by {f}");
    }
    let b = g / f;
    x.reshape((n, g, b, f * c))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((n, b, b, f * f * c))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((n, b * b, f * f * c))
}

/// Where an image's tile features go: the grid of tiles, the part of the
/// feature map that is image (not padding), and its size after scaling.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureLayout {
    /// Tiles `(rows, cols)`.
    pub tiles: (usize, usize),
    /// First row and first column kept by the unpad, and how many.
    pub top: usize,
    pub left: usize,
    pub kept: (usize, usize),
    /// `(rows, cols)` of the feature map that gets the newlines.
    pub out: (usize, usize),
}

impl FeatureLayout {
    /// Features of the tiles, newlines included.
    pub fn tile_tokens(&self) -> usize {
        self.out.0 * (self.out.1 + 1)
    }
}

/// Python's `int(round(x, 7))`.
fn round7_int(x: f64) -> i64 {
    ((x * 1e7).round() / 1e7).trunc() as i64
}

/// The weight names a checkpoint uses for each part, probed from its files.
struct Naming {
    /// (module path of transformers 5, the file's prefix)
    prefixes: Vec<(&'static str, String)>,
}

impl Naming {
    /// `vision_probe`: a weight of the vision tower under its prefix.
    fn probe(lazy: &LazySafetensors, vision_probe: &str) -> Self {
        let names: std::collections::HashSet<&str> = lazy.names().collect();
        let pick = |candidates: &[&str], probe: &str| {
            candidates
                .iter()
                .find(|c| names.contains(format!("{c}{probe}").as_str()))
                .or(candidates.first())
                .map(|c| c.to_string())
                .unwrap_or_default()
        };
        let prefixes = vec![
            (
                "model.vision_tower.",
                pick(
                    &[
                        "model.vision_tower.",
                        "model.vision_tower.vision_model.",
                        "vision_tower.vision_model.",
                        "vision_tower.",
                    ],
                    vision_probe,
                ),
            ),
            (
                "model.multi_modal_projector.",
                pick(
                    &["model.multi_modal_projector.", "multi_modal_projector."],
                    "linear_1.weight",
                ),
            ),
            (
                "model.image_newline",
                pick(&["model.image_newline", "image_newline"], ""),
            ),
            (
                "model.language_model.",
                pick(
                    &["model.language_model.", "language_model.model."],
                    "embed_tokens.weight",
                ),
            ),
            (
                "lm_head.",
                pick(&["lm_head.", "language_model.lm_head."], "weight"),
            ),
        ];
        Self { prefixes }
    }

    fn file_name(&self, module: &str) -> String {
        for (path, file) in &self.prefixes {
            if let Some(rest) = module.strip_prefix(path) {
                return format!("{file}{rest}");
            }
        }
        module.to_string()
    }
}

pub struct Llava {
    config: LlavaConfig,
    prompter: ImagePrompter,
    images: ImagePath,
    projector: Projector,
    lm: ChatLm,
    inv_freq: Vec<f32>,
    info: ModelInfo,
}

impl Llava {
    pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        let config_path = dir.join("config.json");
        let config = LlavaConfig::from_value(&read_json(&config_path)?).map_err(|message| {
            ModelError::Config {
                path: config_path.clone(),
                message,
            }
        })?;
        let shuffle_processor = match config.pixel_shuffle {
            Some(_) => Some(GotOcr2Processor::load(dir)?),
            None => None,
        };
        let mut prompter = match &shuffle_processor {
            Some(p) => ImagePrompter::load(
                dir,
                config.image_token_id,
                ImageSlot::Marker(&p.image_marker),
            )?,
            None => ImagePrompter::load(dir, config.image_token_id, ImageSlot::Token)?,
        };
        let lazy = LazySafetensors::open(dir)?;
        let vision_probe = match config.vision {
            VisionConfig::Pixtral(_) => "patch_conv.weight",
            _ => "embeddings.patch_embedding.weight",
        };
        let naming = Naming::probe(&lazy, vision_probe);
        let vb = VarBuilder::from_backend(Box::new(lazy), dtype, device.clone())
            .rename_f(move |name| naming.file_name(name));
        let d = config.text.decoder.hidden_size;
        let tower_vb = vb.pp("model.vision_tower");
        let anyres = |tower: VisionEncoder| -> Result<ImagePath> {
            Ok(ImagePath::Anyres {
                processor: Self::anyres_processor(dir, &config)?,
                tower,
                newline: vb.get(d, "model.image_newline")?,
            })
        };
        let images = match &config.vision {
            VisionConfig::Pixtral(c) => {
                let processor = PixtralProcessor::load(dir, &prompter, config.image_token_id)?;
                if processor.patch as usize != c.patch_size {
                    return Err(ModelError::Config {
                        path: dir.to_path_buf(),
                        message: format!(
                            "the processor cuts {}-px patches (patch_size x spatial_merge_size); the vision tower's are {} px",
                            processor.patch, c.patch_size
                        ),
                    });
                }
                ImagePath::Pixtral {
                    processor,
                    tower: super::pixtral::Tower::load(tower_vb, c)?,
                }
            }
            VisionConfig::Clip(c) => anyres(VisionEncoder::Clip(clip::Tower::load(tower_vb, c)?))?,
            VisionConfig::Siglip(c) => match shuffle_processor {
                Some(processor) => {
                    Self::check_shuffled(dir, &config, &processor, &prompter)?;
                    ImagePath::Shuffled {
                        processor,
                        tower: siglip::Tower::load(tower_vb, c)?,
                    }
                }
                None => anyres(VisionEncoder::Siglip(siglip::Tower::load(tower_vb, c)?))?,
            },
        };
        // The tokens each image path lays out around its features.
        match &images {
            ImagePath::Pixtral { processor, .. } => prompter.reserve_ids(processor.layout_ids()),
            ImagePath::Shuffled { processor, .. } => prompter.reserve(processor.layout_text()),
            ImagePath::Anyres { .. } => {}
        }
        let dv = config.vision.hidden_size() * config.feature_layers.len();
        let proj = vb.pp("model.multi_modal_projector");
        let linear = |i, o, vb| {
            if config.projector_bias {
                candle_nn::linear(i, o, vb)
            } else {
                candle_nn::linear_no_bias(i, o, vb)
            }
        };
        let projector = match config.pixel_shuffle {
            Some(p) => {
                let f = dv * p.factor * p.factor;
                Projector::Shuffle {
                    factor: p.factor,
                    layernorm: candle_nn::layer_norm(f, p.eps, proj.pp("layernorm"))?,
                    linear_1: candle_nn::linear(f, p.intermediate, proj.pp("linear_1"))?,
                    linear_2: candle_nn::linear(p.intermediate / 2, d, proj.pp("linear_2"))?,
                }
            }
            None => Projector::Mlp {
                linear_1: linear(dv, d, proj.pp("linear_1"))?,
                act: config.projector_act,
                linear_2: linear(d, d, proj.pp("linear_2"))?,
            },
        };
        let decoder = Decoder::load(
            &config.text.decoder,
            vb.pp("model.language_model"),
            vb.clone(),
        )?;
        let eos = generation_eos(dir)?.unwrap_or_else(|| config.text.eos_token_ids.clone());
        let parameters = config.parameter_count();
        tracing::info!(
            parameters,
            gib = (parameters * dtype.size_in_bytes()) as f64 / (1u64 << 30) as f64,
            "LLaVA weights"
        );
        // One crop's size and tokens; for Pixtral the largest image's.
        let (side, crop) = match &images {
            ImagePath::Pixtral { processor, .. } => {
                let side = config.vision.image_size() as u32;
                let (h, w) = processor.output_size(processor.max_size().unwrap_or((side, side)));
                let (gh, gw) = processor.grid((h as usize, w as usize));
                ((h as usize, w as usize), gh * gw)
            }
            ImagePath::Anyres { .. } => {
                let (s, g) = (config.vision.image_size(), config.vision.grid());
                ((s, s), g * g)
            }
            ImagePath::Shuffled { processor, .. } => {
                let s = config.vision.image_size();
                ((s, s), processor.tokens_per_tile)
            }
        };
        let info = ModelInfo {
            model_type: config.model_type.clone(),
            hidden_size: d,
            num_hidden_states: decoder.num_layers() + 1,
            image_size: ImageSize {
                height: side.0,
                width: side.1,
            },
            num_image_tokens: crop,
            promptable: true,
            text_only: false,
            has_text_tower: false,
            text: None,
            can_generate: true,
            otter: None,
            lora: None,
        };
        let max_positions = config.text.max_position_embeddings;
        Ok(Self {
            inv_freq: config.text.inverse_frequencies(),
            config,
            prompter,
            images,
            projector,
            lm: ChatLm {
                decoder,
                eos,
                max_positions,
                device: device.clone(),
                dtype,
            },
            info,
        })
    }

    /// Aya-Vision's processor must cut the tower's tiles and place one
    /// `img_patch_token` (the model's image token) per shuffled feature.
    fn check_shuffled(
        dir: &Path,
        config: &LlavaConfig,
        processor: &GotOcr2Processor,
        prompter: &ImagePrompter,
    ) -> Result<()> {
        let side = config.vision.image_size();
        let factor = config.pixel_shuffle.map_or(1, |p| p.factor);
        let per_tile = (config.vision.grid() / factor).pow(2);
        let message = if processor.tile != (side as u32, side as u32) {
            format!(
                "the processor makes {:?}-px tiles; the vision tower takes {side}",
                processor.tile
            )
        } else if processor.tokens_per_tile != per_tile {
            format!(
                "the processor places {} image tokens per tile; the projector gives {per_tile}",
                processor.tokens_per_tile
            )
        } else if prompter.token_id(processor.patch_token()) != Some(config.image_token_id) {
            format!(
                "the tokenizer's `{}` is not the image token {}",
                processor.patch_token(),
                config.image_token_id
            )
        } else {
            return Ok(());
        };
        Err(ModelError::Config {
            path: dir.to_path_buf(),
            message,
        })
    }

    /// The anyres processor of `dir`, checked against the model's tiles.
    fn anyres_processor(dir: &Path, config: &LlavaConfig) -> Result<AnyresProcessor> {
        let onevision = config.max_tiles.is_some();
        let mut images = AnyresProcessor::load(dir, onevision)?;
        let side = config.vision.image_size();
        if images.tile as usize != side || images.tile_output() != Some((side as u32, side as u32))
        {
            return Err(ModelError::Config {
                path: dir.to_path_buf(),
                message: format!(
                    "the processor makes {}-px tiles ({:?} after its steps); the vision tower takes {side}",
                    images.tile,
                    images.tile_output()
                ),
            });
        }
        // The model's pinpoints place the features; the processor's must
        // tile the same way.
        if images.pinpoints.is_empty() {
            images.pinpoints = config.pinpoints.clone();
        } else if images.pinpoints != config.pinpoints {
            return Err(ModelError::Config {
                path: dir.to_path_buf(),
                message: "the processor's image_grid_pinpoints differ from the model's".into(),
            });
        }
        Ok(images)
    }

    pub fn config(&self) -> &LlavaConfig {
        &self.config
    }

    /// Where the tile features of an image of `(height, width)` go, as
    /// `pack_image_features` (and the processor's token count) lays them.
    pub fn feature_layout(&self, (h, w): (usize, usize)) -> Result<FeatureLayout> {
        let side = self.config.vision.image_size();
        let g = self.config.vision.grid();
        let (bh, bw) = select_best_resolution((h as u32, w as u32), &self.config.pinpoints)
            .ok_or_else(|| ModelError::InvalidInput("no image_grid_pinpoints".into()))?;
        let tiles = (bh as usize / side, bw as usize / side);
        let (ch, cw) = (tiles.0 * g, tiles.1 * g);
        let (hf, wf) = (h as f64, w as f64);
        let (mut top, mut left, mut kept) = (0, 0, (ch, cw));
        if wf / hf > cw as f64 / ch as f64 {
            let new_h = round7_int(hf * (cw as f64 / wf));
            let pad = (ch as i64 - new_h).div_euclid(2).max(0) as usize;
            top = pad;
            kept.0 = ch.saturating_sub(2 * pad);
        } else {
            let new_w = round7_int(wf * (ch as f64 / hf));
            let pad = (cw as i64 - new_w).div_euclid(2).max(0) as usize;
            left = pad;
            kept.1 = cw.saturating_sub(2 * pad);
        }
        let mut out = kept;
        if let Some(max) = self.config.max_tiles {
            let ratio = ((kept.0 * kept.1) as f64 / (max * g * g) as f64).sqrt();
            if ratio > 1.1 {
                out = (
                    (kept.0 as f64 / ratio).floor() as usize,
                    (kept.1 as f64 / ratio).floor() as usize,
                );
            }
        }
        if kept.0 == 0 || kept.1 == 0 || out.0 == 0 || out.1 == 0 {
            return Err(ModelError::UnservableImage(format!(
                "a {w}x{h} image is too thin for this model's tiles"
            )));
        }
        Ok(FeatureLayout {
            tiles,
            top,
            left,
            kept,
            out,
        })
    }

    /// Tokens an image of `(height, width)` gives the decoder (anyres).
    pub fn image_tokens(&self, size: (usize, usize)) -> Result<usize> {
        let g = self.config.vision.grid();
        Ok(g * g + self.feature_layout(size)?.tile_tokens())
    }

    /// The processor's outputs for one image and prompt (CPU only).
    pub fn process(&self, image: &DynamicImage, prompt: &str) -> Result<LlavaInput> {
        let (tiles, input_ids) = match &self.images {
            ImagePath::Anyres { processor, .. } => {
                let tiles = processor.process(image)?;
                let tokens = self.image_tokens(tiles.image_size)?;
                let ids = self.prompter.ids(prompt, &ImageText::Repeated(tokens))?;
                (tiles, ids)
            }
            ImagePath::Pixtral { processor, .. } => {
                let tiles = processor.process(image)?;
                let placeholder = processor.placeholder(tiles.image_size);
                let ids = self.prompter.ids(prompt, &ImageText::Ids(placeholder))?;
                (tiles, ids)
            }
            ImagePath::Shuffled { processor, .. } => {
                let tiles = processor.process(image)?;
                let text = processor.image_text(tiles.pixel_values.dim(0)?);
                let ids = self.prompter.ids(prompt, &ImageText::Text(text))?;
                (tiles, ids)
            }
        };
        Ok(LlavaInput { input_ids, tiles })
    }

    fn check_ids(&self, item: &LlavaInput) -> Result<()> {
        let vocab = self.lm.decoder.vocab_size();
        match item.input_ids.iter().find(|&&i| i as usize >= vocab) {
            Some(id) => Err(ModelError::InvalidInput(format!(
                "token id {id} outside the vocabulary of {vocab}"
            ))),
            None => Ok(()),
        }
    }

    fn check_tiles(&self, item: &LlavaInput) -> Result<FeatureLayout> {
        self.check_ids(item)?;
        let layout = self.feature_layout(item.tiles.image_size)?;
        let side = self.config.vision.image_size();
        let n = 1 + layout.tiles.0 * layout.tiles.1;
        if item.tiles.pixel_values.dims() != [n, 3, side, side] {
            return Err(ModelError::InvalidInput(format!(
                "pixel values {:?} for {n} tiles of {side} px",
                item.tiles.pixel_values.dims()
            )));
        }
        Ok(layout)
    }

    /// `vision_feature_layer`'s states of the tapped `states`, concatenated
    /// along the features (class token dropped under `default`), projected.
    fn project(&self, states: &[Tensor], taps: &Taps) -> Result<Tensor> {
        let picked = self
            .config
            .feature_layers
            .iter()
            .map(|l| {
                let at = taps.indices().binary_search(l).map_err(|_| {
                    ModelError::InvalidInput(format!("vision hidden state {l} was not computed"))
                })?;
                Ok(states[at].clone())
            })
            .collect::<Result<Vec<_>>>()?;
        let mut selected = Tensor::cat(&picked, D::Minus1)?;
        if self.config.drop_cls {
            let t = selected.dim(1)?;
            selected = selected.narrow(1, 1, t - 1)?;
        }
        Ok(self.projector.forward(&selected)?)
    }

    /// The image features of each item (`[tokens, D]`).
    fn image_features(&self, batch: &[&LlavaInput]) -> Result<Vec<Tensor>> {
        let taps = Taps::new(self.config.feature_layers.iter().copied());
        match &self.images {
            ImagePath::Anyres { tower, newline, .. } => {
                self.anyres_features(batch, tower, newline, &taps)
            }
            ImagePath::Pixtral { processor, tower } => {
                self.pixtral_features(batch, processor, tower, &taps)
            }
            ImagePath::Shuffled { processor, tower } => {
                self.shuffled_features(batch, processor, tower, &taps)
            }
        }
    }

    /// Aya-Vision: the tower run once over every tile of the batch; an
    /// item's features are its tiles' in order (the thumbnail last).
    fn shuffled_features(
        &self,
        batch: &[&LlavaInput],
        processor: &GotOcr2Processor,
        tower: &siglip::Tower,
        taps: &Taps,
    ) -> Result<Vec<Tensor>> {
        let side = self.config.vision.image_size();
        let mut counts = Vec::with_capacity(batch.len());
        for item in batch {
            self.check_ids(item)?;
            let (h, w) = item.tiles.image_size;
            let n = processor.num_tiles((h as u32, w as u32));
            if item.tiles.pixel_values.dims() != [n, 3, side, side] {
                return Err(ModelError::InvalidInput(format!(
                    "pixel values {:?} for {n} tiles of {side} px",
                    item.tiles.pixel_values.dims()
                )));
            }
            counts.push(n);
        }
        let pixels: Vec<&Tensor> = batch.iter().map(|i| &i.tiles.pixel_values).collect();
        let pixels = Tensor::cat(&pixels, 0)?
            .to_device(&self.lm.device)?
            .to_dtype(self.lm.dtype)?;
        let features = self.project(&tower.forward(&pixels, taps)?, taps)?;
        let mut out = Vec::with_capacity(batch.len());
        let mut at = 0;
        for n in counts {
            out.push(features.narrow(0, at, n)?.flatten_to(1)?);
            at += n;
        }
        Ok(out)
    }

    /// Anyres: the vision tower run once over every tile of the batch.
    fn anyres_features(
        &self,
        batch: &[&LlavaInput],
        tower: &VisionEncoder,
        newline: &Tensor,
        taps: &Taps,
    ) -> Result<Vec<Tensor>> {
        let layouts = batch
            .iter()
            .map(|i| self.check_tiles(i))
            .collect::<Result<Vec<_>>>()?;
        let pixels: Vec<&Tensor> = batch.iter().map(|i| &i.tiles.pixel_values).collect();
        let pixels = Tensor::cat(&pixels, 0)?
            .to_device(&self.lm.device)?
            .to_dtype(self.lm.dtype)?;
        let features = self.project(&tower.forward(&pixels, taps)?, taps)?;
        let mut out = Vec::with_capacity(batch.len());
        let mut at = 0;
        for layout in &layouts {
            let n = 1 + layout.tiles.0 * layout.tiles.1;
            out.push(self.pack(&features.narrow(0, at, n)?, layout, newline)?);
            at += n;
        }
        Ok(out)
    }

    /// Pixtral: the images of one size batched through the encoder, each
    /// attending only to itself; one feature per patch, row-major.
    fn pixtral_features(
        &self,
        batch: &[&LlavaInput],
        processor: &PixtralProcessor,
        tower: &super::pixtral::Tower,
        taps: &Taps,
    ) -> Result<Vec<Tensor>> {
        let mut sizes = Vec::with_capacity(batch.len());
        for item in batch {
            self.check_ids(item)?;
            let (h, w) = item.tiles.image_size;
            let (rows, cols) = processor.grid((h, w));
            if item.tiles.pixel_values.dims() != [1, 3, h, w] || rows * cols == 0 {
                return Err(ModelError::InvalidInput(format!(
                    "pixel values {:?} for one {h}x{w} image",
                    item.tiles.pixel_values.dims()
                )));
            }
            sizes.push((h, w));
        }
        let mut out: Vec<Option<Tensor>> = vec![None; batch.len()];
        let mut groups: Vec<(usize, usize)> = sizes.clone();
        groups.sort_unstable();
        groups.dedup();
        for size in groups {
            let members: Vec<usize> = (0..batch.len()).filter(|&i| sizes[i] == size).collect();
            let pixels: Vec<&Tensor> = members
                .iter()
                .map(|&i| &batch[i].tiles.pixel_values)
                .collect();
            let pixels = Tensor::cat(&pixels, 0)?
                .to_device(&self.lm.device)?
                .to_dtype(self.lm.dtype)?;
            let features = self.project(&tower.forward(&pixels, taps)?, taps)?;
            for (row, &i) in members.iter().enumerate() {
                out[i] = Some(features.get(row)?);
            }
        }
        out.into_iter()
            .map(|f| f.ok_or_else(|| ModelError::InvalidInput("an image got no features".into())))
            .collect()
    }

    /// `pack_image_features` for one image: `features` `[1 + tiles, g*g, D]`.
    fn pack(&self, features: &Tensor, layout: &FeatureLayout, newline: &Tensor) -> Result<Tensor> {
        let g = self.config.vision.grid();
        let (th, tw) = layout.tiles;
        let d = features.dim(2)?;
        let base = features.i(0)?;
        let map = features
            .narrow(0, 1, th * tw)?
            .reshape((th, tw, g, g, d))?
            .permute((4, 0, 2, 1, 3))?
            .reshape((d, th * g, tw * g))?
            .narrow(1, layout.top, layout.kept.0)?
            .narrow(2, layout.left, layout.kept.1)?;
        let map = if layout.out != layout.kept {
            bilinear(&map, layout.out)?
        } else {
            map
        };
        let (oh, ow) = layout.out;
        let newline = newline
            .to_dtype(map.dtype())?
            .reshape((d, 1, 1))?
            .broadcast_as((d, oh, 1))?;
        let rows = Tensor::cat(&[&map, &newline], 2)?
            .reshape((d, oh * (ow + 1)))?
            .t()?;
        Ok(Tensor::cat(&[&base, &rows], 0)?)
    }

    /// Embeddings (hidden state 0) of a right-padded batch, the image
    /// features in place of the image tokens, and its rotary angles.
    fn embed_batch(&self, batch: &[&LlavaInput]) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        if batch.is_empty() {
            return Err(ModelError::InvalidInput("empty batch".into()));
        }
        let features = self.image_features(batch)?;
        let s = batch.iter().map(|i| i.seq_len()).max().unwrap_or(0);
        let ids = batch.iter().map(|i| i.input_ids.as_slice());
        let x = self
            .lm
            .merge_image_features(ids.zip(&features), self.config.image_token_id)?;
        let positions: Vec<u32> = batch.iter().flat_map(|_| 0..s as u32).collect();
        let rope = RopeAngles::from_positions(
            &self.inv_freq,
            &positions,
            batch.len(),
            s,
            &self.lm.device,
        )?;
        let lengths = batch.iter().map(|i| i.seq_len()).collect();
        Ok((x, rope, lengths))
    }
}

/// `F.interpolate(x[None], size, mode="bilinear", align_corners=False)[0]`
/// of `x` `[C, H, W]`, as two matmuls with the interpolation weights.
fn bilinear(x: &Tensor, (oh, ow): (usize, usize)) -> candle_core::Result<Tensor> {
    let (c, h, w) = x.dims3()?;
    // `[out, in]`: the weights of each output index on the input indices.
    let weights = |input: usize, output: usize| {
        let scale = input as f32 / output as f32;
        let mut m = vec![0f32; output * input];
        for o in 0..output {
            let src = (scale * (o as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src as usize).min(input - 1);
            let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
            let l1 = src - i0 as f32;
            m[o * input + i0] += 1.0 - l1;
            m[o * input + i1] += l1;
        }
        Tensor::from_vec(m, (output, input), x.device())?.to_dtype(x.dtype())
    };
    let rx = weights(w, ow)?;
    let ry = weights(h, oh)?;
    // Along the width, then along the height.
    let y = x
        .reshape((c * h, w))?
        .matmul(&rx.t()?)?
        .reshape((c, h, ow))?;
    let y = y
        .transpose(1, 2)?
        .contiguous()?
        .reshape((c * ow, h))?
        .matmul(&ry.t()?)?
        .reshape((c, ow, oh))?;
    y.transpose(1, 2)?.contiguous()
}

impl ChatVlm for Llava {
    type Input = LlavaInput;

    fn markers(&self) -> &ImageMarkers {
        self.prompter.markers()
    }

    fn lm(&self) -> &ChatLm {
        &self.lm
    }

    fn model_info(&self) -> &ModelInfo {
        &self.info
    }

    fn process(&self, image: &DynamicImage, prompt: &str) -> Result<LlavaInput> {
        Llava::process(self, image, prompt)
    }

    fn seq_len(input: &LlavaInput) -> usize {
        input.seq_len()
    }

    fn embed_prompts(&self, batch: &[&LlavaInput]) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        self.embed_batch(batch)
    }

    fn step_angles(&self, rows: &[&LlavaInput], step: usize) -> Result<RopeAngles> {
        let positions: Vec<u32> = rows.iter().map(|r| (r.seq_len() + step) as u32).collect();
        Ok(RopeAngles::from_positions(
            &self.inv_freq,
            &positions,
            rows.len(),
            1,
            &self.lm.device,
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_matches_torch() {
        // torch: F.interpolate(arange(12.).view(1, 1, 3, 4), [2, 3],
        // mode="bilinear", align_corners=False)
        let x = Tensor::arange(0f32, 12.0, &Device::Cpu)
            .unwrap()
            .reshape((1, 3, 4))
            .unwrap();
        let y = bilinear(&x, (2, 3)).unwrap().flatten_all().unwrap();
        let want = [1.1666666f32, 2.5, 3.8333333, 7.1666665, 8.5, 9.833333];
        for (g, w) in y.to_vec1::<f32>().unwrap().iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{g} vs {w}");
        }
    }

    #[test]
    fn python_round_to_seven_places_then_int() {
        assert_eq!(round7_int(23.999_999_99), 24);
        assert_eq!(round7_int(23.7), 23);
    }
}
