//! SAIL's `config.json`: a plain `mistral` config (`MistralConfig`'s keys,
//! which `SailForCausalLM.from_pretrained` reads) plus `vision_patch_size`.
//! `modeling_sail.py` takes from it only what its Mistral blocks read, so
//! what they hard-wire is checked here: the head is `hidden / heads` wide
//! and M-RoPE's sections are 0/32/32, so a head is 128 wide; q/k/v/o carry
//! no bias; the rotary frequencies come from `rope_theta` alone.

use serde_json::Value;

use crate::models::text::{CausalLmConfig, RopeScaling};

/// `apply_multimodal_rotary_pos_emb`'s default `mrope_section` (temporal,
/// height, width), which SAIL's attention never overrides.
pub const MROPE_SECTION: [usize; 3] = [0, 32, 32];

/// The head width those sections cover (both halves of `rotate_half`).
pub const HEAD_DIM: usize = 2 * (MROPE_SECTION[0] + MROPE_SECTION[1] + MROPE_SECTION[2]);

/// `SailConfig`'s default `vision_patch_size`.
const DEFAULT_PATCH_SIZE: usize = 32;

/// A SAIL checkpoint's config, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct SailConfig {
    pub model_type: String,
    /// The Mistral decoder (`MistralConfig`'s defaults).
    pub text: CausalLmConfig,
    /// Side of the square raw patches `vis_embed` reads.
    pub vision_patch_size: usize,
}

impl SailConfig {
    pub fn from_value(value: &Value) -> Result<Self, String> {
        let text = CausalLmConfig::resolve(value, "mistral", None)?;
        if text.model_type != "mistral" {
            return Err(format!(
                "model_type `{}`: SAIL's config is a `mistral` one",
                text.model_type
            ));
        }
        let d = &text.decoder;
        if d.hidden_size != d.num_attention_heads * HEAD_DIM || d.head_dim != HEAD_DIM {
            return Err(format!(
                "SAIL's M-RoPE sections {MROPE_SECTION:?} take heads of {HEAD_DIM} (hidden_size / num_attention_heads); this config has hidden_size {}, {} heads, head_dim {}",
                d.hidden_size, d.num_attention_heads, d.head_dim
            ));
        }
        if d.qkv_bias {
            return Err("attention_bias: SAIL's attention has no biases".into());
        }
        if text.rope_scaling != RopeScaling::Default
            || text.rotary_dim != d.head_dim
            || text.mrope_section.is_some()
        {
            return Err(
                "SAIL's rotary embedding reads rope_theta only: rope scaling, partial rotary and mrope_section are not served".into(),
            );
        }
        let vision_patch_size = match value.get("vision_patch_size") {
            None | Some(Value::Null) => DEFAULT_PATCH_SIZE,
            Some(v) => v
                .as_u64()
                .filter(|&p| p > 0)
                .ok_or_else(|| format!("vision_patch_size {v} is not a positive integer"))?
                as usize,
        };
        Ok(Self {
            model_type: text.model_type.clone(),
            text,
            vision_patch_size,
        })
    }

    /// Values per patch (`3 * p * p`): `vis_embed`'s input width.
    pub fn patch_values(&self) -> usize {
        3 * self.vision_patch_size * self.vision_patch_size
    }

    /// Parameters of the checkpoint: the decoder and `vis_embed`.
    pub fn parameter_count(&self) -> usize {
        self.text.decoder.parameter_count() + self.patch_values() * self.text.decoder.hidden_size
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mistral_defaults_and_what_sail_hard_wires() {
        // SAIL-7B as MistralConfig's defaults give it (the hub config is not
        // reachable here), with SAIL's six vision tokens in the vocabulary.
        let c = SailConfig::from_value(&serde_json::json!({
            "model_type": "mistral", "architectures": ["MistralForCausalLM"], "vocab_size": 32006,
        }))
        .unwrap();
        assert_eq!(c.vision_patch_size, 32);
        assert_eq!(c.text.decoder.num_key_value_heads, 8);
        assert_eq!(c.text.decoder.sliding_windows[0], Some(4096));
        assert_eq!(c.text.rope_theta, 10000.0);
        // 7.24 billion parameters: 14.5 GB in bfloat16.
        assert_eq!(c.parameter_count(), 7_254_364_160);
        let refused = |v: Value, what: &str| {
            let e = SailConfig::from_value(&v).unwrap_err();
            assert!(e.contains(what), "{e}");
        };
        refused(
            serde_json::json!({"model_type": "mistral", "hidden_size": 512, "num_attention_heads": 8}),
            "heads of 128",
        );
        refused(
            serde_json::json!({"model_type": "mistral", "head_dim": 64}),
            "heads of 128",
        );
        refused(
            serde_json::json!({"model_type": "mistral", "rope_scaling": {"type": "linear", "factor": 2.0}}),
            "rope_theta only",
        );
        refused(
            serde_json::json!({"model_type": "mistral", "attention_bias": true}),
            "no biases",
        );
        refused(
            serde_json::json!({"model_type": "mistral", "vision_patch_size": 0}),
            "vision_patch_size",
        );
        refused(serde_json::json!({"model_type": "llama"}), "`mistral`");
    }
}
