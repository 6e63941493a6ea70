//! The causal language models the VLMs put after their vision tower, keyed
//! by their text config's `model_type` as the families are by theirs: one
//! file per architecture ([`llama`], [`mistral`], [`qwen2`], [`qwen2_vl`],
//! [`cohere2`], [`phi3`], [`olmo`], [`gemma3`]) gives transformers' defaults for its config class and maps the
//! keys onto the shared decoder's [`DecoderConfig`]; [`ARCHITECTURES`] lists
//! them, so a VLM on a new text model adds a file and a line here and edits
//! no other family. A family whose config keeps the text keys at its top
//! level (Phi-4-multimodal, Qwen-VL's hub layout) is listed under its own
//! `model_type` too. The
//! rotary keys, every variant's, are read in [`rope`].

mod cohere2;
mod gemma3;
mod llama;
mod mistral;
mod mllama;
pub(crate) mod olmo;
mod phi3;
mod qwen2;
mod qwen2_vl;
pub(crate) mod rope;

use std::path::Path;

use serde::Deserialize;

use super::decoder::{BlockLayout, DecoderConfig, Projections};
use super::{Activation, Result, read_json};
use rope::{Beside, RawRope, RopeDefaults};
pub use rope::{LengthRope, RopeScaling};

/// Every text architecture, by `model_type`.
const ARCHITECTURES: &[Arch] = &[
    llama::ARCH,
    mistral::ARCH,
    qwen2::ARCH,
    qwen2_vl::ARCH,
    cohere2::ARCH,
    phi3::ARCH,
    phi3::PHI4_MULTIMODAL,
    gemma3::ARCH,
    mllama::ARCH,
];

/// One text architecture: its config class's defaults and how its keys map
/// onto the decoder.
struct Arch {
    /// The config class's `model_type`s.
    model_types: &'static [&'static str],
    defaults: Defaults,
    layout: fn(&RawText, &serde_json::Value, usize) -> std::result::Result<Layout, String>,
}

/// What a config class fills in for absent keys.
struct Defaults {
    vocab_size: usize,
    hidden_size: usize,
    intermediate_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    /// `None`: as many as the attention heads.
    num_key_value_heads: Option<usize>,
    max_position_embeddings: usize,
    eos_token_ids: &'static [u32],
    /// Whether `head_dim` is read (else it is `hidden / heads`).
    reads_head_dim: bool,
    /// `head_dim` when absent; `None`: `hidden / heads`.
    head_dim: Option<usize>,
    /// The MLP's activation when the config names none.
    hidden_act: Activation,
    rope: RopeDefaults,
    /// `Some(default theta)`: the sliding-window layers rotate by their own
    /// RoPE (Gemma-3's local `rope_local_base_freq`), see
    /// [`CausalLmConfig::sliding_rope`].
    sliding_rope_theta: Option<f64>,
}

impl Defaults {
    /// `LlamaConfig`'s, which the others start from.
    const LLAMA: Defaults = Defaults {
        vocab_size: 32000,
        hidden_size: 4096,
        intermediate_size: 11008,
        num_hidden_layers: 32,
        num_attention_heads: 32,
        num_key_value_heads: None,
        max_position_embeddings: 2048,
        eos_token_ids: &[2],
        reads_head_dim: true,
        head_dim: None,
        hidden_act: Activation::Silu,
        rope: RopeDefaults::PLAIN,
        sliding_rope_theta: None,
    };
}

/// What an architecture decides beyond the widths.
struct Layout {
    block: BlockLayout,
    norm_eps: f64,
    qkv_bias: bool,
    o_bias: bool,
    mlp_bias: bool,
    projections: Projections,
    sliding_windows: Vec<Option<usize>>,
    /// When neither the text config nor the top-level one says.
    tie_word_embeddings: bool,
}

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

/// Every key the architectures read; `None` takes the class's default.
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
    /// Gemma's name for `hidden_act`.
    hidden_activation: Option<Activation>,
    query_pre_attn_scalar: Option<f64>,
    final_logit_softcapping: Option<f64>,
    attn_logit_softcapping: Option<f64>,
    use_bidirectional_attention: Option<bool>,
    /// The hub layout's theta of Gemma-3's sliding-window layers.
    rope_local_base_freq: Option<f64>,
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
    partial_rotary_factor: Option<f64>,
    original_max_position_embeddings: Option<usize>,
    eos_token_id: Option<OneOrMany>,
    tie_word_embeddings: Option<bool>,
}

impl RawText {
    fn parse(value: &serde_json::Value) -> std::result::Result<Self, String> {
        serde_json::from_value(value.clone()).map_err(|e| format!("text_config: {e}"))
    }
}

/// A causal LM's `text_config`, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct CausalLmConfig {
    pub model_type: String,
    pub decoder: DecoderConfig,
    pub rope_theta: f64,
    pub rope_scaling: RopeScaling,
    /// Rotated dims of each head (`partial_rotary_factor` of `head_dim`).
    pub rotary_dim: usize,
    /// M-RoPE's frequencies per section (temporal, height, width).
    pub mrope_section: Option<[usize; 3]>,
    /// The sliding-window layers' own RoPE, where the architecture has one
    /// (Gemma-3); `None`: they rotate as the others.
    pub sliding_rope: Option<SlidingRope>,
    pub max_position_embeddings: usize,
    pub eos_token_ids: Vec<u32>,
}

/// The RoPE of the sliding-window layers when it differs from the others'.
#[derive(Debug, Clone, PartialEq)]
pub struct SlidingRope {
    pub theta: f64,
    pub scaling: RopeScaling,
}

impl CausalLmConfig {
    /// `text_config` of a family that rotates by [`Self::inverse_frequencies`]
    /// at 1-D positions alone (LLaVA); LongRoPE and M-RoPE, whose angles
    /// the family must build, are refused. See [`Self::resolve`].
    pub fn from_value(
        value: &serde_json::Value,
        default_type: &str,
        top_tie: Option<bool>,
    ) -> std::result::Result<Self, String> {
        let c = Self::resolve(value, default_type, top_tie)?;
        let long = |s: &RopeScaling| matches!(s, RopeScaling::LongRope { .. });
        if long(&c.rope_scaling)
            || c.sliding_rope.as_ref().is_some_and(|r| long(&r.scaling))
            || c.mrope_section.is_some()
        {
            return Err(format!(
                "text_config `{}`: this model rotates by 1-D positions only, not LongRoPE or M-RoPE",
                c.model_type
            ));
        }
        Ok(c)
    }

    /// Any text config: `default_type` when it names no `model_type`, and
    /// `tie_word_embeddings` from the top-level config when it has none.
    pub fn resolve(
        value: &serde_json::Value,
        default_type: &str,
        top_tie: Option<bool>,
    ) -> std::result::Result<Self, String> {
        let t = RawText::parse(value)?;
        let model_type = t.model_type.clone().unwrap_or_else(|| default_type.into());
        let arch = ARCHITECTURES
            .iter()
            .find(|a| a.model_types.contains(&model_type.as_str()))
            .ok_or_else(|| {
                let known: Vec<&str> = ARCHITECTURES
                    .iter()
                    .flat_map(|a| a.model_types)
                    .copied()
                    .collect();
                format!(
                    "text_config model_type `{model_type}` is not implemented (supported: {})",
                    known.join(", ")
                )
            })?;
        Self::build(arch, t, model_type, value, top_tie)
    }

    /// `t` (read from `value`) under `arch`'s defaults and layout.
    fn build(
        arch: &Arch,
        t: RawText,
        model_type: String,
        value: &serde_json::Value,
        top_tie: Option<bool>,
    ) -> std::result::Result<Self, String> {
        let d = &arch.defaults;
        let hidden_size = t.hidden_size.unwrap_or(d.hidden_size);
        let heads = t.num_attention_heads.unwrap_or(d.num_attention_heads);
        if heads == 0 {
            return Err("num_attention_heads is 0".into());
        }
        let head_dim = match t.head_dim.or(d.head_dim) {
            Some(h) if d.reads_head_dim => h,
            _ if !d.reads_head_dim && !hidden_size.is_multiple_of(heads) => {
                return Err(format!(
                    "hidden_size {hidden_size} is not a multiple of num_attention_heads {heads}"
                ));
            }
            _ => hidden_size / heads,
        };
        let kv_heads = t
            .num_key_value_heads
            .or(d.num_key_value_heads)
            .unwrap_or(heads);
        if kv_heads == 0 || !heads.is_multiple_of(kv_heads) || !head_dim.is_multiple_of(2) {
            return Err(format!(
                "num_attention_heads {heads} must be a multiple of num_key_value_heads {kv_heads}, and head_dim {head_dim} even"
            ));
        }
        let layers = t.num_hidden_layers.unwrap_or(d.num_hidden_layers);
        let layout = (arch.layout)(&t, value, layers)?;
        let decoder = DecoderConfig {
            layout: layout.block,
            hidden_size,
            intermediate_size: t.intermediate_size.unwrap_or(d.intermediate_size),
            num_attention_heads: heads,
            num_key_value_heads: kv_heads,
            head_dim,
            rms_norm_eps: layout.norm_eps,
            hidden_act: t.hidden_activation.or(t.hidden_act).unwrap_or(d.hidden_act),
            qkv_bias: layout.qkv_bias,
            o_bias: layout.o_bias,
            mlp_bias: layout.mlp_bias,
            projections: layout.projections,
            sliding_windows: layout.sliding_windows,
            vocab_size: t.vocab_size.unwrap_or(d.vocab_size),
            tie_word_embeddings: t
                .tie_word_embeddings
                .or(top_tie)
                .unwrap_or(layout.tie_word_embeddings),
        };
        // transformers 5 writes one rope dict per layer type where they
        // differ (Gemma-3); the hub's `rope_scaling` is the full layers'.
        let per_type = |key: &str| -> std::result::Result<Option<RawRope>, String> {
            value
                .get("rope_parameters")
                .and_then(|r| r.get(key))
                .filter(|v| v.is_object())
                .map(|v| serde_json::from_value(v.clone()).map_err(|e| format!("{key}: {e}")))
                .transpose()
        };
        let rope = per_type("full_attention")?
            .or_else(|| t.rope_parameters.clone())
            .or_else(|| t.rope_scaling.clone())
            .unwrap_or_default();
        let max_position_embeddings = t
            .max_position_embeddings
            .unwrap_or(d.max_position_embeddings);
        let beside = Beside {
            rope_theta: t.rope_theta,
            partial_rotary_factor: t.partial_rotary_factor,
            original_max_position_embeddings: t.original_max_position_embeddings,
        };
        let rope = rope.resolve(beside, head_dim, max_position_embeddings, d.rope)?;
        let sliding_rope = match d.sliding_rope_theta {
            Some(theta) => {
                let local = Beside {
                    rope_theta: t.rope_local_base_freq,
                    ..beside
                };
                let defaults = RopeDefaults { theta, ..d.rope };
                let r = per_type("sliding_attention")?.unwrap_or_default().resolve(
                    local,
                    head_dim,
                    max_position_embeddings,
                    defaults,
                )?;
                Some(SlidingRope {
                    theta: r.theta,
                    scaling: r.scaling,
                })
            }
            None => None,
        };
        Ok(Self {
            model_type,
            decoder,
            rope_theta: rope.theta,
            rope_scaling: rope.scaling,
            rotary_dim: rope.dim,
            mrope_section: rope.mrope_section,
            sliding_rope,
            max_position_embeddings,
            eos_token_ids: t
                .eos_token_id
                .map_or_else(|| d.eos_token_ids.to_vec(), |e| e.to_vec()),
        })
    }

    /// The rotary frequencies (`rotary_dim / 2`); LongRoPE's below its
    /// switch ([`Self::by_length`] has both and the attention factor).
    pub fn inverse_frequencies(&self) -> Vec<f32> {
        rope::frequencies(self.rope_theta, self.rotary_dim, &self.rope_scaling)
    }

    /// The sliding-window layers' rotary frequencies (the others' when they
    /// have no RoPE of their own).
    pub fn sliding_inverse_frequencies(&self) -> Vec<f32> {
        match &self.sliding_rope {
            Some(r) => rope::frequencies(r.theta, self.rotary_dim, &r.scaling),
            None => self.inverse_frequencies(),
        }
    }

    /// The rotary frequencies by sequence length (LongRoPE's two sets).
    pub fn by_length(&self) -> LengthRope {
        rope::by_length(self.rope_theta, self.rotary_dim, &self.rope_scaling)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::decoder::{NormKind, Residual};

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
        assert_eq!(c.decoder.layout.residual, Residual::Parallel);
        assert_eq!(c.decoder.layout.norm, NormKind::BiasFreeLayer);
        assert_eq!(c.decoder.layout.logit_scale, Some(0.0625));
        assert_eq!(l.decoder.layout, BlockLayout::LLAMA);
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
