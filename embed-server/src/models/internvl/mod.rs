//! InternVL (`internvl`, transformers' layout, and `internvl_chat`, the
//! original remote-code one): the image tiled GotOcr2's way
//! ([`GotOcr2Tiler`]: the grid closest to its aspect, then a thumbnail)
//! through InternViT ([`vision`]); each tile's patch features (the class
//! token dropped) pixel-shuffled by `1 / downsample_ratio`
//! ([`pixel_shuffle`], the same element order as transformers'
//! `InternVLModel.pixel_shuffle`), then LayerNorm and the MLP; one feature
//! per `<IMG_CONTEXT>` of `<img>...</img>`. The decoder (Qwen2) and the rest
//! are the composed VLMs' ([`crate::models::vlm`]).

mod config;
mod processor;
pub mod vision;

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{LayerNorm, VarBuilder};
use image::DynamicImage;

pub use config::{InternVlConfig, Layout, OriginalTiling};
pub use processor::InternVlProcessor;

use super::chat::{ImagePrompter, ImageSlot, ImageText};
use super::chat_vlm::ChatLm;
use super::vlm::{
    self, Assembly, Composed, ComposedConfig, FeatureSelect, GotOcr2Tiler, ImagePath, MlpProjector,
    Tiles, bad_tiles, encode, pixel_shuffle,
};
use super::weights::LazySafetensors;
use super::{ImageSize, ModelError, Result, Taps, read_config};
use vision::InternVisionTower;

/// A loaded InternVL checkpoint.
pub type InternVl = Composed<InternVlTiles>;

/// GotOcr2 tiles through InternViT, shuffled and projected; the tiles'
/// features one after the other.
pub struct InternVlTiles {
    config: InternVlConfig,
    processor: InternVlProcessor,
    tower: InternVisionTower,
    select: FeatureSelect,
    projector: Projector,
}

/// `InternVLMultiModalProjector` (the original's `mlp1`) after the shuffle.
struct Projector {
    factor: usize,
    layer_norm: LayerNorm,
    mlp: MlpProjector,
}

impl Module for Projector {
    /// `x` `[N, g*g, C]`: a square grid of patch features per tile.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = pixel_shuffle(x, self.factor)?;
        self.mlp.forward(&self.layer_norm.forward(&x)?)
    }
}

impl InternVl {
    pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        let config = read_config(dir, InternVlConfig::from_value)?;
        let layout = config.layout;
        // The template writes `<IMG_CONTEXT>` for an image, which the
        // processor expands as text; the original layout's string-content
        // template takes the remote code's `<image>\n` before the prompt,
        // its `<image>` expanded the same way.
        Self::load_with(dir, config, device, dtype, |image_token, processor| match (
            ImagePrompter::load(dir, image_token, ImageSlot::Marker(&processor.context)),
            layout,
        ) {
            (Ok(p), _) => Ok(p),
            (Err(_), Layout::Original(_)) => ImagePrompter::load(
                dir,
                image_token,
                ImageSlot::StringMarker {
                    content: "<image>\n",
                    marker: "<image>",
                },
            ),
            (Err(e), Layout::Native) => Err(e),
        })
    }

    /// A checkpoint of InternVL's architecture read as `config`, its text
    /// side from `prompter` (given the image token's id and the processor,
    /// whose `<IMG_CONTEXT>` the prompt must carry): InternVL's chat
    /// template, or Sa2VA's own prompt format.
    pub(crate) fn load_with(
        dir: &Path,
        mut config: InternVlConfig,
        device: &Device,
        dtype: DType,
        prompter: impl FnOnce(u32, &InternVlProcessor) -> Result<ImagePrompter>,
    ) -> Result<Self> {
        let fail = |message: String| ModelError::Config {
            path: dir.join("config.json"),
            message,
        };
        if config.common.feature_layers.len() != 1 {
            return Err(fail(
                "vision_feature_layer must be one layer: InternVL reads one hidden state".into(),
            ));
        }
        let processor = InternVlProcessor::load(
            dir,
            config.layout,
            config.vision.image_size,
            config.tokens_per_tile(),
        )?;
        if let Layout::Original(_) = config.layout {
            // The remote code takes the image token from its tokenizer.
            config.common.image_token_id = context_id(dir, &processor.context)?;
        }
        let image_token = config.common.image_token_id;
        let prompter = prompter(image_token, &processor)?;
        for t in processor.layout_text() {
            if prompter.token_id(t).is_none() {
                return Err(fail(format!("the tokenizer has no `{t}`")));
            }
        }
        let side = config.vision.image_size as u32;
        if processor.tiler.tile != (side, side) {
            return Err(fail(format!(
                "the processor makes {:?}-px tiles; the vision tower takes {side}",
                processor.tiler.tile
            )));
        }
        if processor.tokens_per_tile != config.tokens_per_tile() {
            return Err(fail(format!(
                "the processor places {} image tokens per tile; the projector gives {}",
                processor.tokens_per_tile,
                config.tokens_per_tile()
            )));
        }
        if prompter.token_id(&processor.context) != Some(image_token) {
            return Err(fail(format!(
                "the tokenizer's `{}` is not the image token {}",
                processor.context, config.common.image_token_id
            )));
        }
        let mut prompter = prompter;
        prompter.reserve(processor.layout_text());
        let vb = match config.layout {
            Layout::Native => vlm::weights(dir, "embeddings.cls_token", device, dtype)?,
            Layout::Original(_) => original_weights(dir, device, dtype)?,
        };
        let fused = matches!(config.layout, Layout::Original(_));
        let tower = InternVisionTower::load(&config.vision, vb.pp("model.vision_tower"), fused)?;
        let pvb = vb.pp("model.multi_modal_projector");
        let (f, d) = (
            config.projector_input(),
            config.common.text.decoder.hidden_size,
        );
        let projector = Projector {
            factor: config.shuffle,
            // nn.LayerNorm's default eps.
            layer_norm: candle_nn::layer_norm(f, 1e-5, pvb.pp("layer_norm"))?,
            mlp: MlpProjector::load(&config.common, f, d, pvb)?,
        };
        let s = config.vision.image_size;
        let parts = Assembly {
            dir,
            prompter,
            vb: &vb,
            image_size: ImageSize {
                height: s,
                width: s,
            },
            image_tokens: config.tokens_per_tile(),
            parameters: config.parameter_count(),
            device,
            dtype,
        };
        let path = InternVlTiles {
            select: FeatureSelect::new(&config.common),
            config,
            processor,
            tower,
            projector,
        };
        Composed::assemble(path, parts)
    }

    pub fn config(&self) -> &InternVlConfig {
        &self.path.config
    }

    pub fn tiler(&self) -> &GotOcr2Tiler {
        &self.path.processor.tiler
    }
}

/// The id of `<IMG_CONTEXT>` in `tokenizer.json`.
fn context_id(dir: &Path, token: &str) -> Result<u32> {
    let path = dir.join("tokenizer.json");
    let tokenizer = tokenizers::Tokenizer::from_file(&path).map_err(|e| ModelError::Tokenizer {
        dir: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    tokenizer
        .token_to_id(token)
        .ok_or_else(|| ModelError::Config {
            path,
            message: format!("the tokenizer has no `{token}`"),
        })
}

/// transformers' module names (what [`vlm::weights`] gives) onto the
/// original layout's, as `convert_internvl_weights_to_hf.py` maps them the
/// other way; the tower's q, k and v stay fused as `attention.qkv`.
fn original_name(module: &str) -> String {
    const PREFIXES: [(&str, &str); 8] = [
        (
            "model.vision_tower.embeddings.cls_token",
            "vision_model.embeddings.class_embedding",
        ),
        (
            "model.vision_tower.embeddings.position_embeddings",
            "vision_model.embeddings.position_embedding",
        ),
        (
            "model.vision_tower.embeddings.patch_embeddings.projection.",
            "vision_model.embeddings.patch_embedding.",
        ),
        ("model.multi_modal_projector.layer_norm.", "mlp1.0."),
        ("model.multi_modal_projector.linear_1.", "mlp1.1."),
        ("model.multi_modal_projector.linear_2.", "mlp1.3."),
        ("model.language_model.", "language_model.model."),
        ("lm_head.", "language_model.lm_head."),
    ];
    const LAYER: [(&str, &str); 9] = [
        ("attention.qkv.", "attn.qkv."),
        ("attention.projection_layer.", "attn.proj."),
        ("attention.q_norm.", "attn.q_norm."),
        ("attention.k_norm.", "attn.k_norm."),
        ("lambda_1", "ls1"),
        ("lambda_2", "ls2"),
        ("layernorm_before.", "norm1."),
        ("layernorm_after.", "norm2."),
        ("mlp.", "mlp."),
    ];
    if let Some(rest) = module.strip_prefix("model.vision_tower.encoder.layer.")
        && let Some((i, rest)) = rest.split_once('.')
    {
        for (new, old) in LAYER {
            if let Some(tail) = rest.strip_prefix(new) {
                return format!("vision_model.encoder.layers.{i}.{old}{tail}");
            }
        }
    }
    for (new, old) in PREFIXES {
        if let Some(tail) = module.strip_prefix(new) {
            return format!("{old}{tail}");
        }
    }
    module.to_string()
}

fn original_weights(dir: &Path, device: &Device, dtype: DType) -> Result<VarBuilder<'static>> {
    let lazy = LazySafetensors::open(dir)?;
    Ok(VarBuilder::from_backend(Box::new(lazy), dtype, device.clone()).rename_f(original_name))
}

impl ImagePath for InternVlTiles {
    fn common(&self) -> &ComposedConfig {
        &self.config.common
    }

    fn process(&self, image: &DynamicImage) -> Result<(Tiles, ImageText)> {
        let tiles = self.processor.tiler.process(image)?;
        let text = self.processor.image_text(tiles.pixel_values.dim(0)?);
        Ok((tiles, ImageText::Text(text)))
    }

    /// The tower run once over every tile of the batch; an item's features
    /// are its tiles' in order (the thumbnail last).
    fn features(&self, batch: &[&Tiles], lm: &ChatLm) -> Result<Vec<Tensor>> {
        let side = self.config.vision.image_size;
        let mut counts = Vec::with_capacity(batch.len());
        for tiles in batch {
            let (h, w) = tiles.image_size;
            let n = self.processor.tiler.num_tiles((h as u32, w as u32));
            if tiles.pixel_values.dims() != [n, 3, side, side] {
                return Err(bad_tiles(tiles, &format!("{n} tiles of {side} px")));
            }
            counts.push(n);
        }
        let pixels: Vec<&Tensor> = batch.iter().map(|t| &t.pixel_values).collect();
        // `vision_feature_layer` -1 reads `last_hidden_state`.
        let last = self.config.common.feature_layers == [self.tower.num_layers()];
        let tower = |px: &Tensor, taps: &Taps| self.tower.forward(px, taps, last);
        let features = encode(&pixels, lm, &self.select, tower, &self.projector)?;
        let mut out = Vec::with_capacity(batch.len());
        let mut at = 0;
        for n in counts {
            out.push(features.narrow(0, at, n)?.flatten_to(1)?);
            at += n;
        }
        Ok(out)
    }
}
