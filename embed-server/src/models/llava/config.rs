//! `config.json` of `llava_next`, `llava_onevision`, `llava` (Pixtral) and
//! `aya_vision` checkpoints: a vision tower (`clip_vision_model`,
//! `siglip_vision_model` or `pixtral`), a causal LM `text_config` (see
//! [`crate::models::text`]) and the keys that compose them, with
//! transformers' defaults (`LlavaNextConfig`, `LlavaOnevisionConfig`,
//! `LlavaConfig`, `AyaVisionConfig`). The hub and transformers 5 write the same nested layout;
//! they differ in the rotary keys, which are read both ways.

use serde::Deserialize;

use crate::models::Activation;
use crate::models::clip::ClipVisionConfig;
use crate::models::pixtral::PixtralVisionConfig;
use crate::models::siglip::SiglipVisionConfig;
use crate::models::text::CausalLmConfig;

/// Which vision tower.
#[derive(Debug, Clone, PartialEq)]
pub enum VisionConfig {
    Clip(ClipVisionConfig),
    Siglip(SiglipVisionConfig),
    /// Images at their own size (`llava`'s Pixtral).
    Pixtral(PixtralVisionConfig),
}

impl VisionConfig {
    pub fn hidden_size(&self) -> usize {
        match self {
            Self::Clip(c) => c.hidden_size,
            Self::Siglip(c) => c.hidden_size,
            Self::Pixtral(c) => c.hidden_size,
        }
    }

    pub fn num_hidden_layers(&self) -> usize {
        match self {
            Self::Clip(c) => c.num_hidden_layers,
            Self::Siglip(c) => c.num_hidden_layers,
            Self::Pixtral(c) => c.num_hidden_layers,
        }
    }

    /// The square input of the tower, in pixels (Pixtral: the largest).
    pub fn image_size(&self) -> usize {
        match self {
            Self::Clip(c) => c.image_size,
            Self::Siglip(c) => c.image_size,
            Self::Pixtral(c) => c.image_size,
        }
    }

    pub fn patch_size(&self) -> usize {
        match self {
            Self::Clip(c) => c.patch_size,
            Self::Siglip(c) => c.patch_size,
            Self::Pixtral(c) => c.patch_size,
        }
    }

    /// Patches per side (the convolution drops what is left over).
    pub fn grid(&self) -> usize {
        self.image_size() / self.patch_size().max(1)
    }

    /// Tokens the tower gives per tile (CLIP adds a class token).
    fn tokens(&self) -> usize {
        let g = self.grid();
        match self {
            Self::Clip(_) => g * g + 1,
            Self::Siglip(_) | Self::Pixtral(_) => g * g,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
enum OneOrManyLayers {
    One(i64),
    Many(Vec<i64>),
}

#[derive(Debug, Clone, Deserialize)]
struct RawTop {
    model_type: String,
    text_config: Option<serde_json::Value>,
    vision_config: Option<serde_json::Value>,
    image_token_index: Option<u32>,
    image_token_id: Option<u32>,
    projector_hidden_act: Option<Activation>,
    vision_feature_select_strategy: Option<String>,
    vision_feature_layer: Option<OneOrManyLayers>,
    multimodal_projector_bias: Option<bool>,
    tie_word_embeddings: Option<bool>,
    image_grid_pinpoints: Option<Vec<[u32; 2]>>,
    vision_aspect_ratio: Option<String>,
    downsample_factor: Option<usize>,
    alignment_intermediate_size: Option<usize>,
    adapter_layer_norm_eps: Option<f64>,
}

/// Aya-Vision's projector (`AyaVisionMultiModalProjector`): each
/// `factor x factor` block of a tile's patch features concatenated
/// ("pixel shuffle"), LayerNorm, `linear_1` to `intermediate` features
/// split into value and gate halves (SwiGLU), `linear_2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelShuffle {
    pub factor: usize,
    /// `alignment_intermediate_size` (the text width when absent).
    pub intermediate: usize,
    /// `adapter_layer_norm_eps`.
    pub eps: f64,
}

/// A `llava_next` / `llava_onevision` / `llava` checkpoint, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct LlavaConfig {
    pub model_type: String,
    pub vision: VisionConfig,
    pub text: CausalLmConfig,
    pub image_token_id: u32,
    pub projector_act: Activation,
    pub projector_bias: bool,
    /// Indices into the tower's `hidden_states` (resolved, in config
    /// order): their features are concatenated.
    pub feature_layers: Vec<usize>,
    /// `vision_feature_select_strategy == "default"`: drop the class token.
    pub drop_cls: bool,
    /// `(height, width)` resolutions the image may be tiled to (none for
    /// Pixtral, which takes an image at its own size).
    pub pinpoints: Vec<(u32, u32)>,
    /// OneVision's `anyres_max_N`: the tile grid's features are scaled down
    /// to about `N` tiles' worth when larger.
    pub max_tiles: Option<usize>,
    /// SigLIP's `vision_use_head`: the checkpoint holds the attention
    /// pooling head (unused here: it pools `last_hidden_state` only).
    pub vision_head: bool,
    /// `aya_vision`: the tiles' features are shuffled, not laid on a grid.
    pub pixel_shuffle: Option<PixelShuffle>,
}

impl LlavaConfig {
    /// Parameters of the checkpoint this config describes: vision tower
    /// (every layer and norm it stores, used or not), projector,
    /// `image_newline` (anyres) and the decoder.
    pub fn parameter_count(&self) -> usize {
        // A pre-norm CLIP/SigLIP encoder layer: two LayerNorms, attention
        // and a two-layer MLP, all with biases.
        let encoder_layer = |d: usize, i: usize| 4 * d + 4 * (d * d + d) + 2 * d * i + i + d;
        let vision = match &self.vision {
            VisionConfig::Clip(c) => {
                let (d, g) = (c.hidden_size, c.image_size / c.patch_size);
                d * c.num_channels * c.patch_size * c.patch_size
                    + d
                    + (g * g + 1) * d
                    + 2 * d
                    + c.num_hidden_layers * encoder_layer(d, c.intermediate_size)
                    + 2 * d
            }
            VisionConfig::Siglip(c) => {
                let (d, i, g) = (
                    c.hidden_size,
                    c.intermediate_size,
                    c.image_size / c.patch_size,
                );
                let head = if self.vision_head {
                    d + 3 * (d * d + d) + (d * d + d) + 2 * d + 2 * d * i + i + d
                } else {
                    0
                };
                d * c.num_channels * c.patch_size * c.patch_size
                    + d
                    + g * g * d
                    + c.num_hidden_layers * encoder_layer(d, i)
                    + 2 * d
                    + head
            }
            VisionConfig::Pixtral(c) => {
                let (d, i) = (c.hidden_size, c.intermediate_size);
                d * c.num_channels * c.patch_size * c.patch_size
                    + d
                    + c.num_hidden_layers * (2 * d + 4 * d * d + 3 * d * i)
            }
        };
        let d = self.text.decoder.hidden_size;
        let dv = self.vision.hidden_size() * self.feature_layers.len();
        let projector = match self.pixel_shuffle {
            Some(p) => {
                let f = dv * p.factor * p.factor;
                2 * f + f * p.intermediate + p.intermediate + p.intermediate / 2 * d + d
            }
            None => dv * d + d * d + if self.projector_bias { 2 * d } else { 0 },
        };
        let newline = if self.pinpoints.is_empty() { 0 } else { d };
        vision + projector + newline + self.text.decoder.parameter_count()
    }
}

impl LlavaConfig {
    /// Parses `config.json`; `Err` says what is unsupported or inconsistent.
    pub fn from_value(value: &serde_json::Value) -> Result<Self, String> {
        let top: RawTop = serde_json::from_value(value.clone()).map_err(|e| e.to_string())?;
        let (onevision, plain, aya) = match top.model_type.as_str() {
            "llava_next" => (false, false, false),
            "llava_onevision" => (true, false, false),
            "llava" => (false, true, false),
            "aya_vision" => (false, false, true),
            other => return Err(format!("model_type `{other}` is not a LLaVA model")),
        };
        let vision_value = match top.vision_config.clone() {
            Some(v) => v,
            // AyaVisionConfig's default tower.
            None if aya => serde_json::json!({"model_type": "siglip_vision_model",
                "hidden_size": 1152, "intermediate_size": 4304, "patch_size": 14, "image_size": 384,
                "num_hidden_layers": 26, "num_attention_heads": 14, "vision_use_head": false}),
            None => return Err("no vision_config: the vision tower is unknown".into()),
        };
        let vision_value_head = vision_value
            .get("vision_use_head")
            .and_then(|v| v.as_bool());
        let parse = |what: &str| format!("vision_config ({what}): ");
        let vision = match vision_value.get("model_type").and_then(|t| t.as_str()) {
            Some("siglip_vision_model") => VisionConfig::Siglip(
                serde_json::from_value(vision_value)
                    .map_err(|e| parse("siglip") + &e.to_string())?,
            ),
            Some("pixtral") if plain => {
                VisionConfig::Pixtral(PixtralVisionConfig::from_value(&vision_value)?)
            }
            Some("clip_vision_model") | None if plain => {
                return Err(
                    "`llava` is implemented with a `pixtral` vision tower (Pixtral); LLaVA-1.5's CLIP tower is not"
                        .into(),
                );
            }
            Some("clip_vision_model") if aya => {
                return Err(
                    "`aya_vision` is implemented with a `siglip_vision_model` tower".into(),
                );
            }
            Some("clip_vision_model") => VisionConfig::Clip(
                serde_json::from_value(vision_value).map_err(|e| parse("clip") + &e.to_string())?,
            ),
            // transformers' sub-config default.
            None if !onevision && !aya => VisionConfig::Clip(
                serde_json::from_value(vision_value).map_err(|e| parse("clip") + &e.to_string())?,
            ),
            None => VisionConfig::Siglip(
                serde_json::from_value(vision_value)
                    .map_err(|e| parse("siglip") + &e.to_string())?,
            ),
            Some(other) => {
                return Err(format!(
                    "vision tower `{other}` is not implemented for `{}` (clip_vision_model, siglip_vision_model; pixtral for llava)",
                    top.model_type
                ));
            }
        };
        let (patch, image) = (vision.patch_size(), vision.image_size());
        if patch == 0 || image < patch {
            return Err(format!(
                "vision image_size {image} must hold at least one patch of {patch}"
            ));
        }
        let default_text = match (onevision, aya) {
            (true, _) => "qwen2",
            (_, true) => "cohere2",
            _ => "llama",
        };
        let text = CausalLmConfig::from_value(
            top.text_config.as_ref().unwrap_or(&serde_json::json!({})),
            default_text,
            top.tie_word_embeddings,
        )?;
        let strategy = top
            .vision_feature_select_strategy
            .clone()
            .unwrap_or_else(|| if onevision || aya { "full" } else { "default" }.into());
        let drop_cls = match strategy.as_str() {
            "default" => true,
            "full" => false,
            other => return Err(format!("vision_feature_select_strategy `{other}`")),
        };
        if drop_cls && plain {
            // transformers drops the first patch of the batch's one sequence
            // and then cannot split the features back into images.
            return Err(
                "vision_feature_select_strategy `default` drops a patch of Pixtral's features; Pixtral needs `full`"
                    .into(),
            );
        }
        let count = vision.num_hidden_layers() as i64 + 1;
        let layers = match top
            .vision_feature_layer
            .clone()
            .unwrap_or(OneOrManyLayers::One(if onevision || aya { -1 } else { -2 }))
        {
            OneOrManyLayers::One(l) => vec![l],
            OneOrManyLayers::Many(v) => v,
        };
        let feature_layers = layers
            .iter()
            .map(|&l| {
                let i = if l < 0 { l + count } else { l };
                if (0..count).contains(&i) {
                    Ok(i as usize)
                } else {
                    Err(format!(
                        "vision_feature_layer {l} is outside the tower's {count} hidden states"
                    ))
                }
            })
            .collect::<Result<Vec<_>, _>>()?;
        if feature_layers.is_empty() {
            return Err("vision_feature_layer is an empty list".into());
        }
        // The tiles' features are laid out on the patch grid, which needs
        // exactly one feature per patch.
        let per_tile = vision.tokens() - usize::from(drop_cls);
        let g = vision.grid();
        if per_tile != g * g {
            return Err(format!(
                "vision_feature_select_strategy `{strategy}` leaves {per_tile} features per tile for a {g}x{g} patch grid"
            ));
        }
        let pixel_shuffle = if aya {
            let factor = top.downsample_factor.unwrap_or(2);
            if factor == 0 || !g.is_multiple_of(factor) {
                return Err(format!(
                    "downsample_factor {factor} must divide the {g}x{g} patch grid"
                ));
            }
            let intermediate = top
                .alignment_intermediate_size
                .unwrap_or(text.decoder.hidden_size);
            if intermediate == 0 || !intermediate.is_multiple_of(2) {
                return Err(format!(
                    "alignment_intermediate_size {intermediate} must be even (SwiGLU halves it)"
                ));
            }
            Some(PixelShuffle {
                factor,
                intermediate,
                eps: top.adapter_layer_norm_eps.unwrap_or(1e-6),
            })
        } else {
            None
        };
        let pinpoints: Vec<(u32, u32)> = if plain || aya {
            Vec::new()
        } else {
            top.image_grid_pinpoints
                .clone()
                .map(|p| p.into_iter().map(|[h, w]| (h, w)).collect())
                .unwrap_or_else(|| default_pinpoints(onevision))
        };
        let side = vision.image_size() as u32;
        if !plain
            && !aya
            && (pinpoints.is_empty()
                || pinpoints
                    .iter()
                    .any(|&(h, w)| h == 0 || w == 0 || h % side != 0 || w % side != 0))
        {
            return Err(format!(
                "image_grid_pinpoints {pinpoints:?} must be non-empty multiples of the vision image_size {side}"
            ));
        }
        let max_tiles = if onevision {
            let aspect = top
                .vision_aspect_ratio
                .clone()
                .unwrap_or_else(|| "anyres_max_9".into());
            // Python's `str.strip("anyres_max_")` strips those characters.
            let digits = aspect.trim_matches(|c| "anyres_max_".contains(c));
            Some(
                digits
                    .parse::<usize>()
                    .ok()
                    .filter(|&n| n > 0)
                    .ok_or_else(|| format!("vision_aspect_ratio `{aspect}` is not anyres_max_N"))?,
            )
        } else {
            None
        };
        let vision_head =
            matches!(vision, VisionConfig::Siglip(_)) && vision_value_head.unwrap_or(true);
        Ok(Self {
            vision_head,
            model_type: top.model_type,
            vision,
            text,
            image_token_id: top.image_token_index.or(top.image_token_id).unwrap_or(
                match (onevision, aya) {
                    (true, _) => 151646,
                    (_, true) => 255036,
                    _ => 32000,
                },
            ),
            projector_act: top.projector_hidden_act.unwrap_or(Activation::Gelu),
            projector_bias: top.multimodal_projector_bias.unwrap_or(true),
            feature_layers,
            drop_cls,
            pinpoints,
            max_tiles,
            pixel_shuffle,
        })
    }
}

fn default_pinpoints(onevision: bool) -> Vec<(u32, u32)> {
    if onevision {
        let sides = [384, 768, 1152, 1536, 1920, 2304];
        sides
            .iter()
            .flat_map(|&h| sides.iter().map(move |&w| (h, w)))
            .collect()
    } else {
        vec![(336, 672), (672, 336), (672, 672), (1008, 336), (336, 1008)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_transformers_and_bad_configs_say_why() {
        let next = serde_json::json!({
            "model_type": "llava_next",
            "vision_config": {"model_type": "clip_vision_model", "hidden_size": 1024, "image_size": 336,
                "patch_size": 14, "num_hidden_layers": 24, "num_attention_heads": 16, "intermediate_size": 4096},
            "text_config": {"model_type": "mistral"}
        });
        let c = LlavaConfig::from_value(&next).unwrap();
        assert_eq!(c.feature_layers, vec![23]);
        assert!(c.drop_cls);
        assert_eq!(c.image_token_id, 32000);
        assert_eq!(c.pinpoints.len(), 5);
        assert_eq!(c.max_tiles, None);
        assert_eq!(c.vision.grid(), 24);
        let ov = serde_json::json!({
            "model_type": "llava_onevision",
            "vision_config": {"model_type": "siglip_vision_model", "hidden_size": 1152, "image_size": 384,
                "patch_size": 14, "num_hidden_layers": 26, "num_attention_heads": 16, "intermediate_size": 4304},
            "text_config": {"model_type": "qwen2"}
        });
        let c = LlavaConfig::from_value(&ov).unwrap();
        assert_eq!(c.feature_layers, vec![26]);
        assert!(!c.drop_cls);
        assert_eq!(c.max_tiles, Some(9));
        assert_eq!(c.pinpoints.len(), 36);
        assert_eq!(c.vision.grid(), 27);
        let mut bad = ov.clone();
        bad["vision_feature_select_strategy"] = "default".into();
        assert!(
            LlavaConfig::from_value(&bad)
                .unwrap_err()
                .contains("features per tile")
        );
        let mut bad = next.clone();
        bad["image_grid_pinpoints"] = serde_json::json!([[336, 500]]);
        assert!(
            LlavaConfig::from_value(&bad)
                .unwrap_err()
                .contains("multiples")
        );
        let mut bad = next.clone();
        bad["vision_feature_layer"] = serde_json::json!(-30);
        assert!(LlavaConfig::from_value(&bad).is_err());
    }

    #[test]
    fn llava_takes_a_pixtral_tower_with_full_features() {
        let pixtral = serde_json::json!({
            "model_type": "llava",
            "vision_config": {"model_type": "pixtral", "hidden_size": 64, "num_attention_heads": 4,
                "num_hidden_layers": 3, "image_size": 64, "patch_size": 8, "rope_theta": 10000.0},
            "text_config": {"model_type": "mistral", "sliding_window": null},
            "vision_feature_select_strategy": "full",
            "vision_feature_layer": [-1, 0],
            "image_token_index": 10
        });
        let c = LlavaConfig::from_value(&pixtral).unwrap();
        assert!(matches!(c.vision, VisionConfig::Pixtral(_)));
        assert_eq!(c.feature_layers, vec![3, 0]);
        assert!(c.pinpoints.is_empty() && c.max_tiles.is_none() && !c.drop_cls);
        assert_eq!(c.image_token_id, 10);
        assert_eq!(c.text.decoder.sliding_windows, vec![None; 32]);
        // transformers' LlavaConfig defaults to `default`, which Pixtral cannot use.
        let mut bad = pixtral.clone();
        bad.as_object_mut()
            .unwrap()
            .remove("vision_feature_select_strategy");
        assert!(LlavaConfig::from_value(&bad).unwrap_err().contains("full"));
        let mut clip = pixtral.clone();
        clip["vision_config"]["model_type"] = "clip_vision_model".into();
        assert!(
            LlavaConfig::from_value(&clip)
                .unwrap_err()
                .contains("pixtral")
        );
        let mut next = pixtral.clone();
        next["model_type"] = "llava_next".into();
        assert!(LlavaConfig::from_value(&next).is_err());
    }

    /// CohereLabs/aya-vision-8b's published config (as transformers 5
    /// counts it on the meta device: 8,631,842,032), and the defaults.
    #[test]
    fn parameter_count_of_aya_vision_8b_and_defaults() {
        let config = serde_json::json!({
            "model_type": "aya_vision", "image_token_index": 255036, "downsample_factor": 2,
            "alignment_intermediate_size": 28672, "adapter_layer_norm_eps": 1e-6,
            "vision_feature_layer": -1, "vision_feature_select_strategy": "full",
            "text_config": {"model_type": "cohere2", "hidden_size": 4096, "intermediate_size": 14336,
                "logit_scale": 0.25, "num_attention_heads": 32, "num_hidden_layers": 32,
                "num_key_value_heads": 8, "vocab_size": 256000, "rope_theta": 50000,
                "sliding_window": 4096, "max_position_embeddings": 16384},
            "vision_config": {"model_type": "siglip_vision_model", "hidden_size": 1152, "image_size": 364,
                "intermediate_size": 4304, "num_attention_heads": 16, "num_hidden_layers": 27,
                "patch_size": 14, "vision_use_head": false}
        });
        let c = LlavaConfig::from_value(&config).unwrap();
        assert_eq!(c.parameter_count(), 8_631_842_032);
        let p = c.pixel_shuffle.unwrap();
        assert_eq!((p.factor, p.intermediate), (2, 28672));
        assert!(c.text.decoder.tie_word_embeddings && c.pinpoints.is_empty());
        // AyaVisionConfig's default tower (384 px in 14-px patches: 27 per
        // side) cannot be shuffled by its default factor 2; transformers
        // fails in the reshape.
        let bare = serde_json::json!({"model_type": "aya_vision"});
        let e = LlavaConfig::from_value(&bare).unwrap_err();
        assert!(
            e.contains("downsample_factor 2") && e.contains("27x27"),
            "{e}"
        );
        let mut bare = bare;
        bare["downsample_factor"] = 3.into();
        let c = LlavaConfig::from_value(&bare).unwrap();
        assert_eq!(c.image_token_id, 255036);
        assert_eq!(c.text.model_type, "cohere2");
        assert_eq!(c.feature_layers, vec![26]);
        assert!(!c.vision_head);
    }

    /// mistral-community/pixtral-12b's published config gives its model
    /// card's 12.7B parameters (transformers counts 12,682,739,712).
    #[test]
    fn parameter_count_of_pixtral_12b() {
        let config = serde_json::json!({
            "model_type": "llava", "image_token_index": 10, "projector_hidden_act": "gelu",
            "vision_feature_layer": -1, "vision_feature_select_strategy": "full",
            "vision_config": {"model_type": "pixtral", "hidden_size": 1024, "intermediate_size": 4096,
                "num_hidden_layers": 24, "num_attention_heads": 16, "image_size": 1024, "patch_size": 16,
                "hidden_act": "silu", "rope_theta": 10000.0},
            "text_config": {"model_type": "mistral", "hidden_size": 5120, "head_dim": 128,
                "intermediate_size": 14336, "num_hidden_layers": 40, "num_attention_heads": 32,
                "num_key_value_heads": 8, "vocab_size": 131072, "rope_theta": 1000000000.0,
                "sliding_window": null, "max_position_embeddings": 1024000}
        });
        let c = LlavaConfig::from_value(&config).unwrap();
        assert_eq!(c.parameter_count(), 12_682_739_712);
    }
}
