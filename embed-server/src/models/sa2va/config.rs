//! `config.json` of a Sa2VA checkpoint (`sa2va_chat`: `Sa2VAChatConfig` of
//! bytedance/Sa2VA's `projects/llava_sam2/hf/models/`, as its
//! `convert_to_hf.py` writes it: InternVL's `internvl_chat` keys, the
//! xtuner `template` the model was trained with, `llm_config.vocab_size`
//! the tokenizer's length). The architecture is InternVL's original layout,
//! so the keys are read by [`InternVlConfig`]; what Sa2VA's
//! `predict_forward` fixes whatever the file says is set here.

use serde_json::Value;

use crate::models::internvl::InternVlConfig;

/// `preparing_for_generation`'s tiling, which `predict_forward` uses in
/// place of `min_dynamic_patch`, `max_dynamic_patch` and `use_thumbnail`.
const MIN_TILES: u64 = 1;
const MAX_TILES: u64 = 12;

/// `templates.py`'s `PROMPT_TEMPLATE` entries of the Qwen2 checkpoints
/// (Sa2VA-1B's `qwen_chat`, Sa2VA-4B's `phi3_chat` in `configs/`): the
/// `INSTRUCTION` format as a one-turn template (its `{input}` the turn's
/// content; one expression, as a template's own trailing newline is
/// dropped) and its `STOP_WORDS`.
const TEMPLATES: [(&str, &str, &[&str]); 2] = [
    (
        "qwen_chat",
        r"{{ '<|im_start|>user\n' + messages[0]['content'] + '<|im_end|>\n<|im_start|>assistant\n' }}",
        &["<|im_end|>", "<|endoftext|>"],
    ),
    (
        "phi3_chat",
        r"{{ '<|user|>\n' + messages[0]['content'] + '<|end|>\n<|assistant|>\n' }}",
        &["<|end|>"],
    ),
];

/// A Sa2VA checkpoint, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct Sa2vaConfig {
    /// The model as InternVL's original layout, tiled as `predict_forward`
    /// tiles.
    pub internvl: InternVlConfig,
    /// The prompt template's name (`template`, `-` read as `_` as the code
    /// does).
    pub template: &'static str,
    /// Its user turn, as a Jinja template of one string-content message.
    pub instruction: &'static str,
    /// The texts whose decoding ends an answer.
    pub stop_words: &'static [&'static str],
}

impl Sa2vaConfig {
    /// Parses `config.json`; `Err` says what is unsupported.
    pub fn from_value(value: &Value) -> Result<Self, String> {
        match value.get("model_type").and_then(|t| t.as_str()) {
            Some("sa2va_chat") => {}
            other => return Err(format!("model_type {other:?} is not sa2va_chat")),
        }
        let architecture = value
            .pointer("/llm_config/architectures/0")
            .and_then(|a| a.as_str());
        if architecture != Some("Qwen2ForCausalLM") {
            return Err(format!(
                "llm_config architecture {architecture:?}: only Qwen2ForCausalLM is supported"
            ));
        }
        for key in ["use_backbone_lora", "use_llm_lora"] {
            if value.get(key).and_then(|v| v.as_u64()).unwrap_or(0) != 0 {
                return Err(format!(
                    "{key}: unmerged LoRA weights are not supported (convert_to_hf.py merges them)"
                ));
            }
        }
        // `preparing_for_generation` sets the shuffle's ratio to 0.5 while
        // `mlp1` is built from the config's: other ratios cannot run.
        let ratio = value
            .get("downsample_ratio")
            .and_then(|v| v.as_f64())
            .unwrap_or(0.5);
        if ratio != 0.5 {
            return Err(format!(
                "downsample_ratio {ratio}: Sa2VA's predict_forward shuffles by 0.5"
            ));
        }
        let name = value
            .get("template")
            .and_then(|t| t.as_str())
            .ok_or("no `template`: Sa2VA's code formats its prompt by it")?
            .replace('-', "_");
        let (template, instruction, stop_words) = TEMPLATES
            .iter()
            .find(|(n, ..)| *n == name)
            .copied()
            .ok_or_else(|| {
                format!("template {name:?}: only qwen_chat and phi3_chat (the Qwen2 checkpoints') are supported")
            })?;
        let mut original = value.clone();
        let object = original
            .as_object_mut()
            .ok_or("config.json is not an object")?;
        object.insert("model_type".into(), "internvl_chat".into());
        object.insert("dynamic_image_size".into(), true.into());
        object.insert("use_thumbnail".into(), true.into());
        object.insert("min_dynamic_patch".into(), MIN_TILES.into());
        object.insert("max_dynamic_patch".into(), MAX_TILES.into());
        let mut internvl = InternVlConfig::from_value(&original)?;
        internvl.common.model_type = "sa2va_chat".into();
        Ok(Self {
            internvl,
            template,
            instruction,
            stop_words,
        })
    }
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;
    use crate::models::internvl::{Layout, OriginalTiling};

    /// ByteDance/Sa2VA-4B's config as `convert_to_hf.py` writes it from
    /// `configs/sa2va_4b.py` (InternVL2.5-4B: InternViT-300M at 448 px and
    /// Qwen2.5-3B-Instruct; `template` `phi3_chat`), the sizes from memory
    /// of the published InternVL2.5-4B config: the hub could not be read.
    fn sa2va_4b() -> Value {
        json!({
            "model_type": "sa2va_chat", "downsample_ratio": 0.5, "force_image_size": 448,
            "select_layer": -1, "ps_version": "v2", "template": "phi3_chat",
            "dynamic_image_size": true, "use_thumbnail": true,
            "min_dynamic_patch": 1, "max_dynamic_patch": 6,
            "use_backbone_lora": 0, "use_llm_lora": 0,
            "vision_config": {"model_type": "intern_vit_6b", "hidden_size": 1024,
                "intermediate_size": 4096, "num_attention_heads": 16, "num_hidden_layers": 24,
                "image_size": 448, "patch_size": 14, "qkv_bias": true, "qk_normalization": false,
                "norm_type": "layer_norm", "layer_norm_eps": 1e-6, "hidden_act": "gelu"},
            "llm_config": {"model_type": "qwen2", "architectures": ["Qwen2ForCausalLM"],
                "hidden_size": 2048, "intermediate_size": 11008, "num_hidden_layers": 36,
                "num_attention_heads": 16, "num_key_value_heads": 2, "vocab_size": 151679,
                "rope_theta": 1000000.0, "max_position_embeddings": 32768,
                "rms_norm_eps": 1e-6, "tie_word_embeddings": false}
        })
    }

    #[test]
    fn sa2va_4b_is_internvl_tiled_as_predict_forward_tiles() {
        let c = Sa2vaConfig::from_value(&sa2va_4b()).unwrap();
        assert_eq!(c.template, "phi3_chat");
        assert_eq!(c.stop_words, ["<|end|>"]);
        assert_eq!(c.internvl.common.model_type, "sa2va_chat");
        assert_eq!(c.internvl.tokens_per_tile(), 256);
        // The config's 6 tiles are not what the code uses.
        assert_eq!(
            c.internvl.layout,
            Layout::Original(OriginalTiling {
                min_patches: 1,
                max_patches: 12
            })
        );
        assert_eq!(c.internvl.parameter_count(), 3_712_658_432);
    }

    #[test]
    fn what_predict_forward_cannot_run_is_refused() {
        let refused = |edit: &dyn Fn(&mut Value), want: &str| {
            let mut v = sa2va_4b();
            edit(&mut v);
            let e = Sa2vaConfig::from_value(&v).unwrap_err();
            assert!(e.contains(want), "{e}");
        };
        refused(
            &|v| v["template"] = "internlm2_chat".into(),
            "internlm2_chat",
        );
        refused(&|v| v["downsample_ratio"] = 0.25.into(), "0.5");
        refused(&|v| v["use_llm_lora"] = 128.into(), "LoRA");
        refused(
            &|v| v["llm_config"]["architectures"] = json!(["InternLM2ForCausalLM"]),
            "Qwen2ForCausalLM",
        );
        refused(
            &|v| {
                v.as_object_mut().unwrap().remove("ps_version");
            },
            "ps_version",
        );
        let mut v = sa2va_4b();
        v["template"] = "qwen-chat".into();
        let c = Sa2vaConfig::from_value(&v).unwrap();
        assert_eq!(c.stop_words, ["<|im_end|>", "<|endoftext|>"]);
    }
}
