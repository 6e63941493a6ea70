//! SigLIP (`model_type` `siglip`, and the vision-only `siglip_vision_model`),
//! as `transformers.models.siglip.modeling_siglip`.
//!
//! Vision: patch conv (with bias) + position embeddings, no class token and
//! no pre-norm; that is hidden state 0. `post_layernorm` and the attention
//! pooling head act on `last_hidden_state` only and are not loaded.
//! Text: token + position embeddings (hidden state 0), then the encoder with
//! a bidirectional padding mask (SigLIP's text tower is not causal);
//! `final_layer_norm` and `head` are not part of the hidden states.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Embedding, VarBuilder};
use image::DynamicImage;
use serde::Deserialize;

use super::layers::{
    EncoderDims, EncoderLayer, PatchEmbed, additive_mask, load_encoder, run_encoder,
};
use super::tokenizer::{TextTokenizer, text_inputs};
use super::{
    Activation, EmbedModel, ImageSize, ModelError, ModelInfo, Result, TextBatch, TextPadding,
    TextTowerInfo, load_processor, load_weights, no_text_tower, parse_config, prepare_pixels,
};
use crate::preprocess::{ImageProcessor, ProcessorKind};

/// `SiglipVisionConfig`, with transformers' defaults.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct SiglipVisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_channels: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub hidden_act: Activation,
    pub layer_norm_eps: f64,
}

impl Default for SiglipVisionConfig {
    fn default() -> Self {
        Self {
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            num_channels: 3,
            image_size: 224,
            patch_size: 16,
            hidden_act: Activation::GeluTanh,
            layer_norm_eps: 1e-6,
        }
    }
}

/// `SiglipTextConfig`, with transformers' defaults.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct SiglipTextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub max_position_embeddings: usize,
    pub hidden_act: Activation,
    pub layer_norm_eps: f64,
}

impl Default for SiglipTextConfig {
    fn default() -> Self {
        Self {
            vocab_size: 32000,
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            max_position_embeddings: 64,
            hidden_act: Activation::GeluTanh,
            layer_norm_eps: 1e-6,
        }
    }
}

fn sub_config(config: &serde_json::Value, key: &str) -> serde_json::Value {
    config
        .get(key)
        .filter(|v| v.is_object())
        .cloned()
        .unwrap_or_else(|| serde_json::json!({}))
}

fn encoder_dims(
    hidden_size: usize,
    intermediate_size: usize,
    heads: usize,
    eps: f64,
    act: Activation,
) -> EncoderDims {
    EncoderDims {
        hidden_size,
        intermediate_size,
        num_attention_heads: heads,
        layer_norm_eps: eps,
        hidden_act: act,
    }
}

struct VisionTower {
    patch_embedding: PatchEmbed,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
}

impl VisionTower {
    fn load(vb: VarBuilder, c: &SiglipVisionConfig) -> candle_core::Result<Self> {
        let d = c.hidden_size;
        let emb = vb.pp("embeddings");
        let grid = c.image_size / c.patch_size.max(1);
        let dims = encoder_dims(
            d,
            c.intermediate_size,
            c.num_attention_heads,
            c.layer_norm_eps,
            c.hidden_act,
        );
        Ok(Self {
            patch_embedding: PatchEmbed::load(
                emb.pp("patch_embedding"),
                c.num_channels,
                d,
                (c.patch_size, c.patch_size),
                true,
            )?,
            position_embedding: emb.get((grid * grid, d), "position_embedding.weight")?,
            layers: load_encoder(vb, c.num_hidden_layers, dims)?,
        })
    }

    fn forward(&self, pixels: &Tensor) -> candle_core::Result<Vec<Tensor>> {
        let x = self
            .patch_embedding
            .forward(pixels)?
            .broadcast_add(&self.position_embedding)?;
        run_encoder(&self.layers, x, None)
    }
}

struct TextTower {
    token_embedding: Embedding,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    config: SiglipTextConfig,
    tokenizer: TextTokenizer,
}

impl TextTower {
    fn load(vb: VarBuilder, c: &SiglipTextConfig, dir: &Path) -> Result<Self> {
        let d = c.hidden_size;
        let emb = vb.pp("embeddings");
        let dims = encoder_dims(
            d,
            c.intermediate_size,
            c.num_attention_heads,
            c.layer_norm_eps,
            c.hidden_act,
        );
        Ok(Self {
            token_embedding: candle_nn::embedding(c.vocab_size, d, emb.pp("token_embedding"))?,
            position_embedding: emb
                .get((c.max_position_embeddings, d), "position_embedding.weight")?,
            layers: load_encoder(vb, c.num_hidden_layers, dims)?,
            config: c.clone(),
            tokenizer: TextTokenizer::load(dir, TextPadding::MaxLength, c.max_position_embeddings)?,
        })
    }

    fn forward(&self, ids: &Tensor, keep: &Tensor) -> candle_core::Result<Vec<Tensor>> {
        let (_, l) = ids.dims2()?;
        let x = self
            .token_embedding
            .forward(ids)?
            .broadcast_add(&self.position_embedding.narrow(0, 0, l)?)?;
        let mask = additive_mask(keep, false)?;
        run_encoder(&self.layers, x, Some(&mask))
    }
}

/// A loaded SigLIP model (vision tower, and the text tower for `siglip`).
pub struct Siglip {
    info: ModelInfo,
    processor: ImageProcessor,
    vision: VisionTower,
    text: Option<TextTower>,
    device: Device,
    dtype: DType,
}

impl Siglip {
    pub fn load(
        dir: &Path,
        config: &serde_json::Value,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        let config_path = dir.join("config.json");
        let model_type = config
            .get("model_type")
            .and_then(|v| v.as_str())
            .unwrap_or("siglip");
        let full = model_type == "siglip";
        let vision_config: SiglipVisionConfig = if full {
            parse_config(sub_config(config, "vision_config"), &config_path)?
        } else {
            parse_config(config.clone(), &config_path)?
        };
        let config_error = |message: String| ModelError::Config {
            path: config_path.clone(),
            message,
        };
        if vision_config.patch_size == 0
            || !vision_config
                .image_size
                .is_multiple_of(vision_config.patch_size)
        {
            return Err(config_error(format!(
                "image_size {} is not a multiple of patch_size {}",
                vision_config.image_size, vision_config.patch_size
            )));
        }
        let (processor, image_size) = load_processor(dir, ProcessorKind::Siglip)?;
        let expected = ImageSize {
            height: vision_config.image_size,
            width: vision_config.image_size,
        };
        if image_size != expected {
            return Err(config_error(format!(
                "the image processor makes {}x{} images, the model takes {}x{}",
                image_size.height, image_size.width, expected.height, expected.width
            )));
        }

        let vb = load_weights(dir, device, dtype)?;
        // As for CLIP: transformers 5 saves a bare SiglipVisionModel without
        // the `vision_model.` prefix that SiglipModel and older saves have.
        let vision_vb =
            if full || vb.contains_tensor("vision_model.embeddings.patch_embedding.weight") {
                vb.pp("vision_model")
            } else {
                vb.clone()
            };
        let vision = VisionTower::load(vision_vb, &vision_config)?;
        let text = if full {
            let text_config: SiglipTextConfig =
                parse_config(sub_config(config, "text_config"), &config_path)?;
            Some(TextTower::load(vb.pp("text_model"), &text_config, dir)?)
        } else {
            None
        };
        let grid = vision_config.image_size / vision_config.patch_size;
        let info = ModelInfo {
            model_type: model_type.to_string(),
            hidden_size: vision_config.hidden_size,
            num_hidden_states: vision_config.num_hidden_layers + 1,
            image_size,
            num_image_tokens: grid * grid,
            has_text_tower: text.is_some(),
            text: text.as_ref().map(|t| TextTowerInfo {
                hidden_size: t.config.hidden_size,
                num_hidden_states: t.config.num_hidden_layers + 1,
                max_length: t.config.max_position_embeddings,
                padding: TextPadding::MaxLength,
            }),
            can_generate: false,
        };
        Ok(Self {
            info,
            processor,
            vision,
            text,
            device: device.clone(),
            dtype,
        })
    }
}

impl EmbedModel for Siglip {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn preprocess(&self, image: &DynamicImage) -> Result<Tensor> {
        Ok(self.processor.preprocess(image)?)
    }

    fn vision_hidden_states(&self, pixel_values: &Tensor) -> Result<Vec<Tensor>> {
        let px = prepare_pixels(pixel_values, self.info.image_size, &self.device, self.dtype)?;
        Ok(self.vision.forward(&px)?)
    }

    fn tokenize(&self, prompts: &[&str]) -> Result<TextBatch> {
        match &self.text {
            Some(text) => text.tokenizer.encode(prompts),
            None => Err(no_text_tower(&self.info)),
        }
    }

    fn text_hidden_states(
        &self,
        input_ids: &Tensor,
        attention_mask: &Tensor,
    ) -> Result<Vec<Tensor>> {
        let text = self
            .text
            .as_ref()
            .ok_or_else(|| no_text_tower(&self.info))?;
        let (ids, keep) = text_inputs(
            input_ids,
            attention_mask,
            text.config.max_position_embeddings,
            text.config.vocab_size,
            &self.device,
        )?;
        Ok(text.forward(&ids, &keep)?)
    }
}
