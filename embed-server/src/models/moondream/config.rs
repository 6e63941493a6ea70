//! `config.json` of the hub's 2025 Moondream-2 revisions: transformers'
//! `HfConfig` (`model_type` `moondream1`, `architectures` `HfMoondream`)
//! holding Moondream's own `MoondreamConfig` dict under `config`
//! (`moondream/torch/config.py`: `text`, `vision`, `region`, `tokenizer`).
//! The released files leave `config` empty and so run on the dataclasses'
//! defaults, which are the defaults here (those of the 2025-06 code);
//! unknown keys are refused as the dataclasses refuse them.

use std::collections::HashMap;

use serde::Deserialize;

use crate::models::decoder::{
    BlockLayout, DecoderConfig, NormKind, Projections, Residual, inverse_frequencies,
};
use crate::models::layers::EncoderDims;
use crate::models::{Activation, ImageSize};

/// `TextConfig`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TextConfig {
    pub dim: usize,
    pub ff_dim: usize,
    pub n_layers: usize,
    pub vocab_size: usize,
    pub max_context: usize,
    pub n_heads: usize,
    pub n_kv_heads: usize,
    /// Unused by the code: the bidirectional prefix is BOS plus one crop's
    /// patches, from the vision geometry.
    pub prefix_attn: usize,
    /// int4 weights (`QuantizedLinear`): not served.
    pub group_size: Option<usize>,
}

impl Default for TextConfig {
    fn default() -> Self {
        Self {
            dim: 2048,
            ff_dim: 8192,
            n_layers: 24,
            vocab_size: 51200,
            max_context: 2048,
            n_heads: 32,
            n_kv_heads: 32,
            prefix_attn: 730,
            group_size: None,
        }
    }
}

/// `VisionConfig`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisionConfig {
    pub enc_dim: usize,
    pub enc_patch_size: usize,
    pub enc_n_layers: usize,
    pub enc_ff_dim: usize,
    pub enc_n_heads: usize,
    pub proj_out_dim: usize,
    pub crop_size: usize,
    pub in_channels: usize,
    pub max_crops: usize,
    pub overlap_margin: usize,
    pub proj_inner_dim: usize,
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            enc_dim: 1152,
            enc_patch_size: 14,
            enc_n_layers: 27,
            enc_ff_dim: 4304,
            enc_n_heads: 16,
            proj_out_dim: 2048,
            crop_size: 378,
            in_channels: 3,
            max_crops: 12,
            overlap_margin: 4,
            proj_inner_dim: 8192,
        }
    }
}

impl VisionConfig {
    /// Patches per side of a crop.
    pub fn grid(&self) -> usize {
        self.crop_size / self.enc_patch_size
    }

    pub(crate) fn encoder_dims(&self) -> EncoderDims {
        EncoderDims {
            hidden_size: self.enc_dim,
            intermediate_size: self.enc_ff_dim,
            num_attention_heads: self.enc_n_heads,
            // `F.layer_norm`'s default.
            layer_norm_eps: 1e-5,
            hidden_act: Activation::GeluTanh,
        }
    }
}

/// `RegionConfig`: the detection/pointing heads, never read here; kept so
/// that the config parses as the code parses it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegionConfig {
    pub dim: usize,
    pub coord_feat_dim: usize,
    pub coord_out_dim: usize,
    pub size_feat_dim: usize,
    pub size_out_dim: usize,
    pub inner_dim: usize,
    pub group_size: Option<usize>,
}

impl Default for RegionConfig {
    fn default() -> Self {
        Self {
            dim: 2048,
            coord_feat_dim: 256,
            coord_out_dim: 1024,
            size_feat_dim: 512,
            size_out_dim: 2048,
            inner_dim: 8192,
            group_size: None,
        }
    }
}

/// A task's token ids around the user's text.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QueryTemplate {
    pub prefix: Vec<u32>,
    pub suffix: Vec<u32>,
}

/// `TokenizerConfig`: the prompt format as token ids.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TokenizerConfig {
    pub bos_id: u32,
    pub eos_id: u32,
    pub answer_id: u32,
    pub thinking_id: u32,
    pub coord_id: u32,
    pub size_id: u32,
    pub start_ground_points_id: u32,
    pub end_ground_id: u32,
    /// Per task (`caption`, `query`, `detect`, `point`) its ids, `null`
    /// where the model does not do it; only `query` is served.
    pub templates: HashMap<String, Option<serde_json::Value>>,
}

impl Default for TokenizerConfig {
    fn default() -> Self {
        let task = |prefix: &[u32], suffix: &[u32]| {
            Some(serde_json::json!({ "prefix": prefix, "suffix": suffix }))
        };
        let templates = HashMap::from([
            (
                "caption".to_string(),
                Some(serde_json::json!({
                    "short": [1, 32708, 2, 12492, 3],
                    "normal": [1, 32708, 2, 6382, 3],
                    "long": [1, 32708, 2, 4059, 3],
                })),
            ),
            ("query".to_string(), task(&[1, 15381, 2], &[3])),
            ("detect".to_string(), task(&[1, 7235, 476, 2], &[3])),
            ("point".to_string(), task(&[1, 2581, 2], &[3])),
        ]);
        Self {
            bos_id: 0,
            eos_id: 0,
            answer_id: 3,
            thinking_id: 4,
            coord_id: 5,
            size_id: 6,
            start_ground_points_id: 7,
            end_ground_id: 9,
            templates,
        }
    }
}

/// `MoondreamConfig`.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MoondreamConfig {
    pub text: TextConfig,
    pub vision: VisionConfig,
    pub region: RegionConfig,
    pub tokenizer: TokenizerConfig,
}

/// What the port reads of a checkpoint's `config.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct Moondream2Config {
    pub model_type: String,
    pub config: MoondreamConfig,
    /// `tokenizer.templates["query"]`.
    pub query: QueryTemplate,
}

/// The code rotates the first 32 dims of each head (`apply_rotary_emb`'s
/// `rot_dim`) and asserts they are half of it.
const ROTARY_DIMS: usize = 32;
/// `overlap_crop_image` crops at 378 px in 14 px patches whatever the
/// config says.
const CROP: (usize, usize) = (378, 14);

impl Moondream2Config {
    pub fn from_value(v: &serde_json::Value) -> Result<Self, String> {
        let model_type = v
            .get("model_type")
            .and_then(|t| t.as_str())
            .unwrap_or_default()
            .to_string();
        let architectures: Vec<&str> = v
            .get("architectures")
            .and_then(|a| a.as_array())
            .map(|a| a.iter().filter_map(|s| s.as_str()).collect())
            .unwrap_or_default();
        if !architectures.contains(&"HfMoondream") {
            return Err(format!(
                "architectures {architectures:?}: only the 2025 revisions' `HfMoondream` layout is served (the 2024 `Moondream` one has other modules and names)"
            ));
        }
        let config: MoondreamConfig =
            serde_json::from_value(v.get("config").cloned().unwrap_or(serde_json::json!({})))
                .map_err(|e| format!("`config`: {e}"))?;
        let (t, vis) = (&config.text, &config.vision);
        if t.group_size.is_some() || config.region.group_size.is_some() {
            return Err("int4 weights (`group_size`) are not served".into());
        }
        if t.n_heads == 0 || t.n_kv_heads == 0 || !t.n_heads.is_multiple_of(t.n_kv_heads) {
            return Err(format!(
                "text n_heads {} must be a multiple of n_kv_heads {}",
                t.n_heads, t.n_kv_heads
            ));
        }
        if t.dim != t.n_heads * 2 * ROTARY_DIMS {
            return Err(format!(
                "text dim {} / n_heads {}: the code rotates {ROTARY_DIMS} dims, half of a head, so a head must be {}",
                t.dim,
                t.n_heads,
                2 * ROTARY_DIMS
            ));
        }
        if (vis.crop_size, vis.enc_patch_size) != CROP {
            return Err(format!(
                "crop_size {} / enc_patch_size {}: the code crops at {} px in {} px patches",
                vis.crop_size, vis.enc_patch_size, CROP.0, CROP.1
            ));
        }
        if vis.enc_n_layers != vis.grid() {
            return Err(format!(
                "enc_n_layers {}: the code pools the stitched local features to enc_n_layers² and views them as {} tokens, so only enc_n_layers = {} runs",
                vis.enc_n_layers,
                vis.grid() * vis.grid(),
                vis.grid()
            ));
        }
        if vis.in_channels != 3 {
            return Err(format!("in_channels {}: images are RGB", vis.in_channels));
        }
        if vis.enc_n_heads == 0 || !vis.enc_dim.is_multiple_of(vis.enc_n_heads) {
            return Err(format!(
                "enc_dim {} is not a multiple of enc_n_heads {}",
                vis.enc_dim, vis.enc_n_heads
            ));
        }
        if vis.max_crops == 0 || 2 * vis.overlap_margin >= vis.grid() {
            return Err(format!(
                "max_crops {} / overlap_margin {}: a crop keeps no patches",
                vis.max_crops, vis.overlap_margin
            ));
        }
        if vis.proj_out_dim != t.dim {
            return Err(format!(
                "proj_out_dim {} is not the text dim {}",
                vis.proj_out_dim, t.dim
            ));
        }
        let query = config
            .tokenizer
            .templates
            .get("query")
            .cloned()
            .flatten()
            .ok_or("the model does not support querying (`templates.query` is null)")?;
        let query: QueryTemplate =
            serde_json::from_value(query).map_err(|e| format!("`templates.query`: {e}"))?;
        Ok(Self {
            model_type,
            config,
            query,
        })
    }

    /// BOS plus one crop's patches: the prefix that attends to itself
    /// bidirectionally (`MoondreamModel.attn_mask`).
    pub fn prefix_len(&self) -> usize {
        1 + self.image_tokens()
    }

    /// Image features per image: one crop's patch grid.
    pub fn image_tokens(&self) -> usize {
        self.config.vision.grid().pow(2)
    }

    pub fn crop_size(&self) -> ImageSize {
        let s = self.config.vision.crop_size;
        ImageSize {
            height: s,
            width: s,
        }
    }

    /// The text model as the shared decoder: Phi-1.5's blocks (one biased
    /// LayerNorm feeding attention and an ungated GELU MLP in parallel,
    /// fused biased `qkv`, rotary on half of each head), a biased untied
    /// `lm_head`.
    pub fn decoder(&self) -> DecoderConfig {
        let t = &self.config.text;
        DecoderConfig {
            layout: BlockLayout {
                norm: NormKind::Layer,
                residual: Residual::Parallel,
                gated_mlp: false,
                lm_head_bias: true,
                ..BlockLayout::LLAMA
            },
            hidden_size: t.dim,
            intermediate_size: t.ff_dim,
            num_attention_heads: t.n_heads,
            num_key_value_heads: t.n_kv_heads,
            head_dim: t.dim / t.n_heads,
            // `F.layer_norm`'s default.
            rms_norm_eps: 1e-5,
            hidden_act: Activation::GeluTanh,
            qkv_bias: true,
            o_bias: true,
            mlp_bias: true,
            // q, k and v fused as `attn.qkv`; the MLP has no gate to fuse.
            projections: Projections::FusedGateUp,
            sliding_windows: vec![None; t.n_layers],
            vocab_size: t.vocab_size,
            tie_word_embeddings: false,
        }
    }

    /// `precompute_freqs_cis(dim // (2 * n_heads))`: theta 10000 over the
    /// rotated dims.
    pub fn inverse_frequencies(&self) -> Vec<f32> {
        inverse_frequencies(10000.0, ROTARY_DIMS)
    }

    /// Parameters served: the vision encoder and projection, the text model
    /// (the region heads are never read).
    pub fn parameter_count(&self) -> usize {
        let v = &self.config.vision;
        let (d, f) = (v.enc_dim, v.enc_ff_dim);
        let patch = v.in_channels * v.enc_patch_size.pow(2);
        let layer = 4 * d + (3 * d * d + 3 * d) + (d * d + d) + (d * f + f) + (f * d + d);
        let vision = patch * d + d + v.grid().pow(2) * d + v.enc_n_layers * layer + 2 * d;
        let proj = 2 * d * v.proj_inner_dim
            + v.proj_inner_dim
            + v.proj_inner_dim * v.proj_out_dim
            + v.proj_out_dim;
        vision + proj + self.decoder().parameter_count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hub() -> serde_json::Value {
        serde_json::json!({
            "architectures": ["HfMoondream"],
            "config": {},
            "model_type": "moondream1",
        })
    }

    #[test]
    fn the_released_config_runs_on_the_code_defaults() {
        let c = Moondream2Config::from_value(&hub()).unwrap();
        assert_eq!(c.config, MoondreamConfig::default());
        assert_eq!(c.query.prefix, vec![1, 15381, 2]);
        assert_eq!((c.prefix_len(), c.image_tokens()), (730, 729));
        let d = c.decoder();
        assert_eq!((d.head_dim, d.num_attention_heads), (64, 32));
        // Moondream 2B: about 1.93e9 parameters served.
        let p = c.parameter_count();
        assert!((1_850_000_000..2_000_000_000).contains(&p), "{p}");
    }

    #[test]
    fn what_the_code_cannot_run_is_refused() {
        let with = |path: &str, value: serde_json::Value| {
            let mut v = hub();
            v["config"][path.split('.').next().unwrap()][path.split('.').nth(1).unwrap()] = value;
            Moondream2Config::from_value(&v).unwrap_err()
        };
        assert!(with("text.dim", 1024.into()).contains("rotates 32"));
        assert!(with("vision.enc_n_layers", 12.into()).contains("enc_n_layers"));
        assert!(with("vision.crop_size", 336.into()).contains("378"));
        assert!(with("text.group_size", 128.into()).contains("int4"));
        assert!(with("text.unknown", 1.into()).contains("unknown field"));
        let mut v = hub();
        v["architectures"] = serde_json::json!(["Moondream"]);
        assert!(
            Moondream2Config::from_value(&v)
                .unwrap_err()
                .contains("HfMoondream")
        );
    }
}
