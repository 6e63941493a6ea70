//! The `text_config` of the causal language models the composed VLMs put
//! after their vision tower (`llama`, `mistral`, `qwen2`, `cohere2`),
//! resolved to a [`DecoderConfig`] and its rotary frequencies with
//! transformers' defaults (`LlamaConfig`, `MistralConfig`, `Qwen2Config`,
//! `Cohere2Config`). Both spellings of the
//! rotary keys are read: transformers 5's `rope_parameters` and the hub's
//! `rope_theta` + `rope_scaling`.

use std::path::Path;

use serde::Deserialize;

use super::decoder::{DecoderConfig, DecoderKind, RopeScaling, scaled_inverse_frequencies};
use super::{Activation, Result, read_json};

/// The `text_config` model types this module reads.
pub const CAUSAL_LM_TYPES: &[&str] = &["llama", "mistral", "qwen2", "cohere2"];

/// An int, or a list of ints (`eos_token_id`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(untagged)]
pub(crate) enum OneOrMany {
    One(u32),
    Many(Vec<u32>),
}

impl OneOrMany {
    pub fn to_vec(&self) -> Vec<u32> {
        match self {
            Self::One(i) => vec![*i],
            Self::Many(v) => v.clone(),
        }
    }
}

#[derive(Debug, Clone, Default, Deserialize)]
struct RawRope {
    rope_type: Option<String>,
    #[serde(rename = "type")]
    kind: Option<String>,
    rope_theta: Option<f64>,
    factor: Option<f32>,
    low_freq_factor: Option<f32>,
    high_freq_factor: Option<f32>,
    original_max_position_embeddings: Option<f32>,
}

/// Every key of the four configs; `None` takes the model type's default.
#[derive(Debug, Clone, Default, Deserialize)]
struct RawText {
    model_type: Option<String>,
    vocab_size: Option<usize>,
    hidden_size: Option<usize>,
    intermediate_size: Option<usize>,
    num_hidden_layers: Option<usize>,
    num_attention_heads: Option<usize>,
    num_key_value_heads: Option<usize>,
    head_dim: Option<usize>,
    hidden_act: Option<Activation>,
    max_position_embeddings: Option<usize>,
    rms_norm_eps: Option<f64>,
    layer_norm_eps: Option<f64>,
    logit_scale: Option<f64>,
    sliding_window_pattern: Option<usize>,
    attention_bias: Option<bool>,
    mlp_bias: Option<bool>,
    sliding_window: Option<usize>,
    use_sliding_window: Option<bool>,
    max_window_layers: Option<usize>,
    layer_types: Option<Vec<String>>,
    rope_parameters: Option<RawRope>,
    rope_scaling: Option<RawRope>,
    rope_theta: Option<f64>,
    eos_token_id: Option<OneOrMany>,
    tie_word_embeddings: Option<bool>,
}

/// A causal LM's `text_config`, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct CausalLmConfig {
    pub model_type: String,
    pub decoder: DecoderConfig,
    pub rope_theta: f64,
    pub rope_scaling: RopeScaling,
    pub max_position_embeddings: usize,
    pub eos_token_ids: Vec<u32>,
}

impl CausalLmConfig {
    /// `text_config`; `default_type` when it names no `model_type`, and
    /// `tie_word_embeddings` from the top-level config when it has none.
    pub fn from_value(
        value: &serde_json::Value,
        default_type: &str,
        top_tie: Option<bool>,
    ) -> std::result::Result<Self, String> {
        let t: RawText =
            serde_json::from_value(value.clone()).map_err(|e| format!("text_config: {e}"))?;
        let model_type = t.model_type.clone().unwrap_or_else(|| default_type.into());
        // (vocab, hidden, intermediate, layers, kv heads, max positions)
        let (vocab, hidden, inter, layers, kv, max_pos) = match model_type.as_str() {
            "llama" => (32000, 4096, 11008, 32, None, 2048),
            "mistral" => (32000, 4096, 14336, 32, Some(8), 4096 * 32),
            "qwen2" => (151936, 4096, 22016, 32, Some(32), 32768),
            "cohere2" => (256000, 8192, 22528, 40, None, 8192),
            other => {
                return Err(format!(
                    "text_config model_type `{other}` is not implemented (supported: {})",
                    CAUSAL_LM_TYPES.join(", ")
                ));
            }
        };
        let hidden_size = t.hidden_size.unwrap_or(hidden);
        let cohere2 = model_type == "cohere2";
        let heads = t
            .num_attention_heads
            .unwrap_or(if cohere2 { 64 } else { 32 });
        if heads == 0 {
            return Err("num_attention_heads is 0".into());
        }
        // Cohere2Config sets `head_dim` from the widths, whatever it reads.
        let head_dim = match t.head_dim {
            Some(h) if !cohere2 => h,
            _ => hidden_size / heads,
        };
        let kv_heads = t.num_key_value_heads.or(kv).unwrap_or(heads);
        if kv_heads == 0 || !heads.is_multiple_of(kv_heads) || !head_dim.is_multiple_of(2) {
            return Err(format!(
                "num_attention_heads {heads} must be a multiple of num_key_value_heads {kv_heads}, and head_dim {head_dim} even"
            ));
        }
        let n = t.num_hidden_layers.unwrap_or(layers);
        let sliding_windows = match model_type.as_str() {
            // Mistral: every layer, unless `sliding_window` is null.
            "mistral" => {
                let window = match value.get("sliding_window") {
                    Some(serde_json::Value::Null) => None,
                    _ => Some(t.sliding_window.unwrap_or(4096)),
                };
                vec![window; n]
            }
            "qwen2" => {
                let window = if t.use_sliding_window.unwrap_or(false) {
                    t.sliding_window
                } else {
                    None
                };
                qwen2_sliding_windows(
                    n,
                    window,
                    t.max_window_layers.unwrap_or(28),
                    t.layer_types.as_deref(),
                )?
            }
            "cohere2" => {
                // transformers builds the sliding mask even when no layer
                // slides, and cannot without a window.
                let window = match value.get("sliding_window") {
                    Some(serde_json::Value::Null) => {
                        return Err("cohere2 needs a sliding_window (transformers cannot build its masks without one)".into());
                    }
                    _ => t.sliding_window.unwrap_or(4096),
                };
                cohere2_sliding_windows(
                    n,
                    window,
                    t.sliding_window_pattern.unwrap_or(4),
                    t.layer_types.as_deref(),
                )?
            }
            _ => vec![None; n],
        };
        let attention_bias = t.attention_bias.unwrap_or(false);
        let decoder = DecoderConfig {
            kind: if cohere2 {
                DecoderKind::Cohere2 {
                    logit_scale: t.logit_scale.unwrap_or(0.0625),
                }
            } else {
                DecoderKind::Llama
            },
            hidden_size,
            intermediate_size: t.intermediate_size.unwrap_or(inter),
            num_attention_heads: heads,
            num_key_value_heads: kv_heads,
            head_dim,
            rms_norm_eps: if cohere2 {
                t.layer_norm_eps.unwrap_or(1e-5)
            } else {
                t.rms_norm_eps.unwrap_or(1e-6)
            },
            hidden_act: t.hidden_act.unwrap_or(Activation::Silu),
            qkv_bias: model_type == "qwen2" || attention_bias,
            o_bias: (model_type == "llama" || cohere2) && attention_bias,
            mlp_bias: model_type == "llama" && t.mlp_bias.unwrap_or(false),
            fused_projections: false,
            sliding_windows,
            vocab_size: t.vocab_size.unwrap_or(vocab),
            tie_word_embeddings: t.tie_word_embeddings.or(top_tie).unwrap_or(cohere2),
        };
        let rope = t
            .rope_parameters
            .clone()
            .or_else(|| t.rope_scaling.clone())
            .unwrap_or_default();
        let rope_theta = rope.rope_theta.or(t.rope_theta).unwrap_or(10000.0);
        let max_position_embeddings = t.max_position_embeddings.unwrap_or(max_pos);
        let rope_scaling = rope_scaling(&rope, max_position_embeddings)?;
        let eos_default = match model_type.as_str() {
            "qwen2" => None,
            "cohere2" => Some(OneOrMany::One(255001)),
            _ => Some(OneOrMany::One(2)),
        };
        Ok(Self {
            model_type,
            decoder,
            rope_theta,
            rope_scaling,
            max_position_embeddings,
            eos_token_ids: t
                .eos_token_id
                .or(eos_default)
                .map(|e| e.to_vec())
                .unwrap_or_default(),
        })
    }

    /// The rotary frequencies (`head_dim / 2`).
    pub fn inverse_frequencies(&self) -> Vec<f32> {
        scaled_inverse_frequencies(self.rope_theta, self.decoder.head_dim, self.rope_scaling)
    }
}

/// `eos_token_id` of `generation_config.json`, which transformers' generate
/// stops at (it may list several).
pub(crate) fn generation_eos(dir: &Path) -> Result<Option<Vec<u32>>> {
    let path = dir.join("generation_config.json");
    if !path.is_file() {
        return Ok(None);
    }
    let value = read_json(&path)?;
    Ok(value
        .get("eos_token_id")
        .and_then(|v| serde_json::from_value::<OneOrMany>(v.clone()).ok())
        .map(|e| e.to_vec()))
}

fn rope_scaling(rope: &RawRope, max_positions: usize) -> std::result::Result<RopeScaling, String> {
    let kind = rope
        .rope_type
        .clone()
        .or_else(|| rope.kind.clone())
        .unwrap_or_else(|| "default".into());
    let need = |v: Option<f32>, key: &str| v.ok_or_else(|| format!("rope `{kind}` needs `{key}`"));
    Ok(match kind.as_str() {
        "default" => RopeScaling::Default,
        "linear" => RopeScaling::Linear {
            factor: need(rope.factor, "factor")?,
        },
        "llama3" => RopeScaling::Llama3 {
            factor: need(rope.factor, "factor")?,
            low_freq_factor: need(rope.low_freq_factor, "low_freq_factor")?,
            high_freq_factor: need(rope.high_freq_factor, "high_freq_factor")?,
            original_max_position_embeddings: rope
                .original_max_position_embeddings
                .unwrap_or(max_positions as f32),
        },
        other => {
            return Err(format!(
                "rope type `{other}` is not implemented (default, linear, llama3)"
            ));
        }
    })
}

/// Cohere2's per-layer windows: `layer_types` when given, else every
/// `pattern`-th layer (1-based) is global and the others slide.
fn cohere2_sliding_windows(
    n: usize,
    window: usize,
    pattern: usize,
    layer_types: Option<&[String]>,
) -> std::result::Result<Vec<Option<usize>>, String> {
    if layer_types.is_some() {
        return qwen2_sliding_windows(n, Some(window), 0, layer_types);
    }
    if pattern == 0 {
        return Err("sliding_window_pattern is 0".into());
    }
    Ok((0..n)
        .map(|i| ((i + 1) % pattern != 0).then_some(window))
        .collect())
}

/// Qwen2's per-layer windows: `layer_types` when given, else the layers from
/// `max_window_layers` on slide (when a window is on at all).
pub(crate) fn qwen2_sliding_windows(
    n: usize,
    window: Option<usize>,
    max_window_layers: usize,
    layer_types: Option<&[String]>,
) -> std::result::Result<Vec<Option<usize>>, String> {
    match layer_types {
        Some(types) if types.len() != n => Err(format!(
            "layer_types has {} entries for {n} layers",
            types.len()
        )),
        Some(types) => types
            .iter()
            .map(|t| match t.as_str() {
                "full_attention" => Ok(None),
                "sliding_attention" => Ok(window),
                other => Err(format!("layer type `{other}` is not implemented")),
            })
            .collect(),
        None => Ok((0..n)
            .map(|i| window.filter(|_| i >= max_window_layers))
            .collect()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_follow_each_model_type() {
        let m = CausalLmConfig::from_value(
            &serde_json::json!({"model_type": "mistral"}),
            "llama",
            None,
        )
        .unwrap();
        assert_eq!(m.decoder.num_key_value_heads, 8);
        assert_eq!(m.decoder.sliding_windows[0], Some(4096));
        assert!(!m.decoder.qkv_bias);
        let m = CausalLmConfig::from_value(
            &serde_json::json!({"model_type": "mistral", "sliding_window": null}),
            "llama",
            None,
        )
        .unwrap();
        assert_eq!(m.decoder.sliding_windows[0], None);
        let q = CausalLmConfig::from_value(
            &serde_json::json!({"model_type": "qwen2"}),
            "llama",
            Some(true),
        )
        .unwrap();
        assert!(q.decoder.qkv_bias && !q.decoder.o_bias);
        assert!(q.decoder.tie_word_embeddings);
        assert!(q.eos_token_ids.is_empty());
        let l = CausalLmConfig::from_value(
            &serde_json::json!({"attention_bias": true, "rope_theta": 500000.0,
                "rope_scaling": {"type": "llama3", "factor": 8.0, "low_freq_factor": 1.0, "high_freq_factor": 4.0}}),
            "llama",
            None,
        )
        .unwrap();
        assert_eq!(l.model_type, "llama");
        assert!(l.decoder.qkv_bias && l.decoder.o_bias && !l.decoder.mlp_bias);
        assert_eq!(l.rope_theta, 500000.0);
        assert!(matches!(
            l.rope_scaling,
            RopeScaling::Llama3 { original_max_position_embeddings, .. } if original_max_position_embeddings == 2048.0
        ));
        let yarn = serde_json::json!({"rope_parameters": {"rope_type": "yarn", "factor": 4.0}});
        assert!(
            CausalLmConfig::from_value(&yarn, "llama", None)
                .unwrap_err()
                .contains("yarn")
        );
        let c = CausalLmConfig::from_value(
            &serde_json::json!({"model_type": "cohere2", "num_hidden_layers": 5, "sliding_window_pattern": 2,
                "hidden_size": 64, "num_attention_heads": 4, "head_dim": 99, "attention_bias": true}),
            "llama",
            None,
        )
        .unwrap();
        let w = Some(4096);
        assert_eq!(c.decoder.sliding_windows, vec![w, None, w, None, w]);
        assert_eq!(c.decoder.head_dim, 16);
        assert!(c.decoder.qkv_bias && c.decoder.o_bias && !c.decoder.mlp_bias);
        assert!(c.decoder.tie_word_embeddings);
        assert_eq!(
            c.decoder.kind,
            DecoderKind::Cohere2 {
                logit_scale: 0.0625
            }
        );
        assert_eq!(
            (c.decoder.rms_norm_eps, c.eos_token_ids.clone()),
            (1e-5, vec![255001])
        );
        let null = serde_json::json!({"model_type": "cohere2", "sliding_window": null});
        assert!(CausalLmConfig::from_value(&null, "llama", None).is_err());
        let gemma = serde_json::json!({"model_type": "gemma"});
        assert!(CausalLmConfig::from_value(&gemma, "llama", None).is_err());
    }
}
