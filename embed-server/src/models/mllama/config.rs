//! `config.json` of `mllama` checkpoints (`MllamaConfig`): the
//! `mllama_vision_model` tower's keys and the `mllama_text_model` decoder's
//! (read by [`crate::models::text`]) with transformers' defaults, and the
//! text config's `cross_attention_layers`. The hub and transformers 5 write
//! the same nested layout; they differ in the rotary keys, read both ways.

use serde::Deserialize;

use crate::models::Activation;
use crate::models::decoder::DecoderExtras;
use crate::models::text::CausalLmConfig;

/// `MllamaVisionConfig` as written (absent keys take its defaults).
#[derive(Debug, Clone, Default, Deserialize)]
struct RawVision {
    hidden_size: Option<usize>,
    hidden_act: Option<Activation>,
    num_hidden_layers: Option<usize>,
    num_global_layers: Option<usize>,
    attention_heads: Option<usize>,
    /// transformers' `attribute_map` name of `attention_heads`.
    num_attention_heads: Option<usize>,
    num_channels: Option<usize>,
    intermediate_size: Option<usize>,
    vision_output_dim: Option<usize>,
    image_size: Option<usize>,
    patch_size: Option<usize>,
    norm_eps: Option<f64>,
    max_num_tiles: Option<usize>,
    intermediate_layers_indices: Option<Vec<usize>>,
    supported_aspect_ratios: Option<Vec<[usize; 2]>>,
}

/// The vision tower's shape, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct MllamaVisionConfig {
    pub hidden_size: usize,
    pub hidden_act: Activation,
    /// Layers of the local transformer.
    pub num_hidden_layers: usize,
    /// Layers of the gated global transformer.
    pub num_global_layers: usize,
    pub attention_heads: usize,
    pub num_channels: usize,
    pub intermediate_size: usize,
    /// `hidden_size × (1 + intermediate layers)`: the projector's input.
    pub vision_output_dim: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub norm_eps: f64,
    pub max_num_tiles: usize,
    /// Local layers whose outputs join the final state (0-based: the
    /// output of layer `i`).
    pub intermediate_layers_indices: Vec<usize>,
    /// Its length sets the aspect-ratio embeddings' rows (one more: id 0
    /// is padding).
    pub supported_aspect_ratios: Vec<[usize; 2]>,
}

impl MllamaVisionConfig {
    /// Patches per tile plus the class token (`num_patches`).
    pub fn tokens_per_tile(&self) -> usize {
        (self.image_size / self.patch_size).pow(2) + 1
    }

    /// Every parameter of the tower.
    fn parameter_count(&self) -> usize {
        let (d, i, n) = (
            self.hidden_size,
            self.intermediate_size,
            self.tokens_per_tile(),
        );
        let ids = self.supported_aspect_ratios.len() + 1;
        let tiles = self.max_num_tiles;
        let layer = 4 * d * d + 2 * d * i + i + d + 4 * d;
        d * self.num_channels * self.patch_size.pow(2)
            + d
            + n * d
            + 1
            + ids * tiles * n * d
            + 2 * (ids * tiles * d + 1)
            + 4 * d
            + self.num_hidden_layers * layer
            + self.num_global_layers * (layer + 2)
    }
}

/// An `mllama` checkpoint, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct MllamaConfig {
    pub vision: MllamaVisionConfig,
    pub text: CausalLmConfig,
    /// The cross-attention layers and the embedding table's rows
    /// (`vocab_size + 8`).
    pub extras: DecoderExtras,
    /// `<|image|>` (`image_token_index`).
    pub image_token_id: u32,
    /// `<|begin_of_text|>` (`text_config.bos_token_id`).
    pub bos_token_id: u32,
}

impl MllamaConfig {
    /// Parses `config.json`; `Err` says what is unsupported or inconsistent.
    pub fn from_value(value: &serde_json::Value) -> Result<Self, String> {
        match value.get("model_type").and_then(|t| t.as_str()) {
            Some("mllama") => {}
            other => return Err(format!("model_type {other:?} is not mllama")),
        }
        let vision = parse_vision(value.get("vision_config"))?;
        let text_value = value
            .get("text_config")
            .cloned()
            .unwrap_or_else(|| serde_json::json!({}));
        let text = CausalLmConfig::from_value(&text_value, "mllama_text_model", None)?;
        let layers = text.decoder.sliding_windows.len();
        let cross_attention_layers: Vec<usize> = match text_value.get("cross_attention_layers") {
            None | Some(serde_json::Value::Null) => vec![3, 8, 13, 18, 23, 28, 33, 38],
            Some(v) => serde_json::from_value(v.clone())
                .map_err(|e| format!("text_config.cross_attention_layers: {e}"))?,
        };
        if let Some(i) = cross_attention_layers.iter().find(|&&i| i >= layers) {
            return Err(format!(
                "cross-attention layer {i} is past the {layers} text layers"
            ));
        }
        if text.decoder.tie_word_embeddings {
            return Err("tie_word_embeddings is not supported: the embedding table (vocab_size + 8 rows) is larger than the head".into());
        }
        let vocab = text.decoder.vocab_size;
        let image_token_id = value
            .get("image_token_index")
            .or_else(|| value.get("image_token_id"))
            .map(|v| serde_json::from_value::<u32>(v.clone()))
            .transpose()
            .map_err(|e| format!("image_token_index: {e}"))?
            .unwrap_or(128256);
        // `MllamaTextModel` embeds 8 ids past the vocabulary, the image token
        // among them.
        let embed_rows = vocab + 8;
        if image_token_id as usize >= embed_rows {
            return Err(format!(
                "image_token_index {image_token_id} is outside the {embed_rows}-row embedding table"
            ));
        }
        let bos_token_id = text_value
            .get("bos_token_id")
            .filter(|v| !v.is_null())
            .map(|v| serde_json::from_value::<u32>(v.clone()))
            .transpose()
            .map_err(|e| format!("text_config.bos_token_id: {e}"))?
            .unwrap_or(128000);
        Ok(Self {
            vision,
            text,
            bos_token_id,
            extras: DecoderExtras {
                cross_attention_layers,
                embed_rows: Some(embed_rows),
            },
            image_token_id,
        })
    }

    /// Every parameter of the checkpoint: tower, projector, decoder (its
    /// cross-attention layers' q/k norms and gates instead of nothing, the
    /// larger embedding table).
    pub fn parameter_count(&self) -> usize {
        let d = &self.text.decoder;
        let cross = self.extras.cross_attention_layers.len();
        let extra_rows = self.extras.embed_rows.unwrap_or(d.vocab_size) - d.vocab_size;
        self.vision.parameter_count()
            + self.vision.vision_output_dim * d.hidden_size
            + d.hidden_size
            + d.parameter_count()
            + cross * (2 * d.head_dim + 2)
            + extra_rows * d.hidden_size
    }
}

fn parse_vision(value: Option<&serde_json::Value>) -> Result<MllamaVisionConfig, String> {
    let raw: RawVision = match value {
        None | Some(serde_json::Value::Null) => RawVision::default(),
        Some(v) => serde_json::from_value(v.clone()).map_err(|e| format!("vision_config: {e}"))?,
    };
    let hidden_size = raw.hidden_size.unwrap_or(1280);
    let heads = raw
        .attention_heads
        .or(raw.num_attention_heads)
        .unwrap_or(16);
    let max_num_tiles = raw.max_num_tiles.unwrap_or(4);
    let intermediate_layers_indices = raw
        .intermediate_layers_indices
        .unwrap_or_else(|| vec![3, 7, 15, 23, 30]);
    let supported_aspect_ratios = raw.supported_aspect_ratios.unwrap_or_else(|| {
        vec![
            [1, 1],
            [1, 2],
            [1, 3],
            [1, 4],
            [2, 1],
            [2, 2],
            [3, 1],
            [4, 1],
        ]
    });
    let c = MllamaVisionConfig {
        hidden_size,
        hidden_act: raw.hidden_act.unwrap_or(Activation::Gelu),
        num_hidden_layers: raw.num_hidden_layers.unwrap_or(32),
        num_global_layers: raw.num_global_layers.unwrap_or(8),
        attention_heads: heads,
        num_channels: raw.num_channels.unwrap_or(3),
        intermediate_size: raw.intermediate_size.unwrap_or(5120),
        vision_output_dim: raw.vision_output_dim.unwrap_or(7680),
        image_size: raw.image_size.unwrap_or(448),
        patch_size: raw.patch_size.unwrap_or(14),
        norm_eps: raw.norm_eps.unwrap_or(1e-5),
        max_num_tiles,
        intermediate_layers_indices,
        supported_aspect_ratios,
    };
    if heads == 0 || !hidden_size.is_multiple_of(heads) {
        return Err(format!(
            "vision hidden_size {hidden_size} is not a multiple of attention_heads {heads}"
        ));
    }
    if c.patch_size == 0 || c.image_size < c.patch_size || c.max_num_tiles == 0 {
        return Err("vision image_size, patch_size and max_num_tiles must be positive, the image at least one patch".into());
    }
    if c.intermediate_layers_indices.is_empty() {
        return Err(
            "intermediate_layers_indices is empty: the tower's output stacks at least one".into(),
        );
    }
    if let Some(i) = c
        .intermediate_layers_indices
        .iter()
        .find(|&&i| i >= c.num_hidden_layers)
    {
        return Err(format!(
            "intermediate layer {i} is past the {} local vision layers",
            c.num_hidden_layers
        ));
    }
    let want = hidden_size * (c.intermediate_layers_indices.len() + 1);
    if c.vision_output_dim != want {
        return Err(format!(
            "vision_output_dim {} is not hidden_size x (1 + intermediate layers) = {want}",
            c.vision_output_dim
        ));
    }
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Llama-3.2-11B-Vision-Instruct's sizes (transformers' defaults but
    /// the 560-px tiles and the llama3 rotary keys).
    #[test]
    fn released_sizes_count_as_transformers_does() {
        let c = MllamaConfig::from_value(&serde_json::json!({
            "model_type": "mllama",
            "vision_config": {"image_size": 560},
            "text_config": {"rope_scaling": {"rope_type": "llama3", "factor": 8.0,
                "low_freq_factor": 1.0, "high_freq_factor": 4.0,
                "original_max_position_embeddings": 8192}},
        }))
        .unwrap();
        assert_eq!(c.vision.tokens_per_tile(), 1601);
        assert_eq!(
            c.extras.cross_attention_layers,
            [3, 8, 13, 18, 23, 28, 33, 38]
        );
        assert_eq!(
            (c.image_token_id, c.extras.embed_rows),
            (128256, Some(128264))
        );
        // transformers' meta-device count of MllamaForConditionalGeneration.
        assert_eq!(c.parameter_count(), 10_670_220_835);
        let bad = serde_json::json!({"model_type": "mllama",
            "vision_config": {"vision_output_dim": 1280}});
        assert!(MllamaConfig::from_value(&bad).is_err());
    }
}
