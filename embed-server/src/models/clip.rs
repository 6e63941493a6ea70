//! CLIP (`model_type` `clip`, and the vision-only `clip_vision_model`), as
//! `transformers.models.clip.modeling_clip`.
//!
//! Vision: patch conv (no bias) + class token + position embeddings, then
//! `pre_layrnorm`; that is hidden state 0. Each pre-norm encoder layer adds
//! one; `post_layernorm` (applied by transformers to the pooled class token
//! only) is not part of the hidden states and not loaded.
//! Text: token + position embeddings (hidden state 0), then the encoder with
//! a causal mask combined with the padding mask; `final_layer_norm` is not
//! part of the hidden states.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Embedding, LayerNorm, VarBuilder};
use image::DynamicImage;
use serde::Deserialize;

use super::layers::{
    EncoderDims, EncoderLayer, PatchEmbed, additive_mask, load_encoder, run_encoder,
};
use super::tokenizer::{TextTokenizer, text_inputs};
use super::{
    EmbedModel, ImageSize, ModelError, ModelInfo, Result, TextBatch, TextPadding, TextTowerInfo,
    load_processor, load_weights, no_text_tower, parse_config, prepare_pixels,
};
use crate::models::Activation;
use crate::preprocess::{ImageProcessor, ProcessorKind};

/// `CLIPVisionConfig`, with transformers' defaults.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct ClipVisionConfig {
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

impl Default for ClipVisionConfig {
    fn default() -> Self {
        Self {
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            num_channels: 3,
            image_size: 224,
            patch_size: 32,
            hidden_act: Activation::QuickGelu,
            layer_norm_eps: 1e-5,
        }
    }
}

/// `CLIPTextConfig`, with transformers' defaults.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct ClipTextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub max_position_embeddings: usize,
    pub hidden_act: Activation,
    pub layer_norm_eps: f64,
}

impl Default for ClipTextConfig {
    fn default() -> Self {
        Self {
            vocab_size: 49408,
            hidden_size: 512,
            intermediate_size: 2048,
            num_hidden_layers: 12,
            num_attention_heads: 8,
            max_position_embeddings: 77,
            hidden_act: Activation::QuickGelu,
            layer_norm_eps: 1e-5,
        }
    }
}

/// `config[key]`, unless `config[key + "_dict"]` is present: then
/// `CLIPConfig.__post_init__` rebuilds the sub-config from that dict alone
/// (with defaults for what it leaves out).
fn sub_config(config: &serde_json::Value, key: &str) -> serde_json::Value {
    let pick = |k: &str| config.get(k).filter(|v| v.is_object()).cloned();
    pick(&format!("{key}_dict"))
        .or_else(|| pick(key))
        .unwrap_or_else(|| serde_json::json!({}))
}

struct VisionTower {
    patch_embedding: PatchEmbed,
    class_embedding: Tensor,
    position_embedding: Tensor,
    pre_layrnorm: LayerNorm,
    layers: Vec<EncoderLayer>,
}

impl VisionTower {
    fn load(vb: VarBuilder, c: &ClipVisionConfig) -> candle_core::Result<Self> {
        let d = c.hidden_size;
        let emb = vb.pp("embeddings");
        let grid = c.image_size / c.patch_size.max(1);
        let dims = EncoderDims {
            hidden_size: d,
            intermediate_size: c.intermediate_size,
            num_attention_heads: c.num_attention_heads,
            layer_norm_eps: c.layer_norm_eps,
            hidden_act: c.hidden_act,
        };
        Ok(Self {
            patch_embedding: PatchEmbed::load(
                emb.pp("patch_embedding"),
                c.num_channels,
                d,
                (c.patch_size, c.patch_size),
                false,
            )?,
            class_embedding: emb.get(d, "class_embedding")?,
            position_embedding: emb.get((grid * grid + 1, d), "position_embedding.weight")?,
            pre_layrnorm: candle_nn::layer_norm(d, c.layer_norm_eps, vb.pp("pre_layrnorm"))?,
            layers: load_encoder(vb, c.num_hidden_layers, dims)?,
        })
    }

    fn forward(&self, pixels: &Tensor) -> candle_core::Result<Vec<Tensor>> {
        let patches = self.patch_embedding.forward(pixels)?;
        let (b, _, d) = patches.dims3()?;
        let cls = self
            .class_embedding
            .reshape((1, 1, d))?
            .broadcast_as((b, 1, d))?;
        let x = Tensor::cat(&[&cls, &patches], 1)?.broadcast_add(&self.position_embedding)?;
        let x = self.pre_layrnorm.forward(&x)?;
        run_encoder(&self.layers, x, None)
    }
}

struct TextTower {
    token_embedding: Embedding,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    config: ClipTextConfig,
    tokenizer: TextTokenizer,
}

impl TextTower {
    fn load(vb: VarBuilder, c: &ClipTextConfig, dir: &Path) -> Result<Self> {
        let d = c.hidden_size;
        let emb = vb.pp("embeddings");
        let dims = EncoderDims {
            hidden_size: d,
            intermediate_size: c.intermediate_size,
            num_attention_heads: c.num_attention_heads,
            layer_norm_eps: c.layer_norm_eps,
            hidden_act: c.hidden_act,
        };
        Ok(Self {
            token_embedding: candle_nn::embedding(c.vocab_size, d, emb.pp("token_embedding"))?,
            position_embedding: emb
                .get((c.max_position_embeddings, d), "position_embedding.weight")?,
            layers: load_encoder(vb, c.num_hidden_layers, dims)?,
            config: c.clone(),
            tokenizer: TextTokenizer::load(dir, TextPadding::Longest, c.max_position_embeddings)?,
        })
    }

    fn forward(&self, ids: &Tensor, keep: &Tensor) -> candle_core::Result<Vec<Tensor>> {
        let (_, l) = ids.dims2()?;
        let x = self
            .token_embedding
            .forward(ids)?
            .broadcast_add(&self.position_embedding.narrow(0, 0, l)?)?;
        let mask = additive_mask(keep, true)?;
        run_encoder(&self.layers, x, Some(&mask))
    }
}

/// A loaded CLIP model (vision tower, and the text tower for `clip`).
pub struct Clip {
    info: ModelInfo,
    processor: ImageProcessor,
    vision: VisionTower,
    text: Option<TextTower>,
    device: Device,
    dtype: DType,
}

impl Clip {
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
            .unwrap_or("clip");
        let full = model_type == "clip";
        let vision_config: ClipVisionConfig = if full {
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
        let (processor, image_size) = load_processor(dir, ProcessorKind::Clip)?;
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
        // CLIPModel and checkpoints of CLIPVisionModel saved by transformers 4
        // prefix the vision tower with `vision_model.`; transformers 5 saves a
        // bare CLIPVisionModel without it.
        let vision_vb =
            if full || vb.contains_tensor("vision_model.embeddings.patch_embedding.weight") {
                vb.pp("vision_model")
            } else {
                vb.clone()
            };
        let vision = VisionTower::load(vision_vb, &vision_config)?;
        let text = if full {
            let text_config: ClipTextConfig =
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
            num_image_tokens: grid * grid + 1,
            has_text_tower: text.is_some(),
            text: text.as_ref().map(|t| TextTowerInfo {
                hidden_size: t.config.hidden_size,
                num_hidden_states: t.config.num_hidden_layers + 1,
                max_length: t.config.max_position_embeddings,
                padding: TextPadding::Longest,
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

impl EmbedModel for Clip {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_use_hf_defaults_and_the_dict_overrides() {
        let config = serde_json::json!({
            "model_type": "clip",
            "vision_config": {"hidden_size": 64, "patch_size": 16},
            "vision_config_dict": {"hidden_size": 48},
            "text_config": {"hidden_act": "gelu", "max_position_embeddings": 32}
        });
        let path = Path::new("config.json");
        let vision: ClipVisionConfig =
            parse_config(sub_config(&config, "vision_config"), path).unwrap();
        // As CLIPConfig.__post_init__: the _dict alone, defaults for the rest.
        assert_eq!(
            vision,
            ClipVisionConfig {
                hidden_size: 48,
                ..Default::default()
            }
        );
        let text: ClipTextConfig = parse_config(sub_config(&config, "text_config"), path).unwrap();
        assert_eq!(text.hidden_act, Activation::Gelu);
        assert_eq!(text.max_position_embeddings, 32);
        assert_eq!(text.vocab_size, 49408);
        let bad = serde_json::json!({"hidden_act": "swoosh"});
        assert!(parse_config::<ClipTextConfig>(bad, path).is_err());
    }
}
