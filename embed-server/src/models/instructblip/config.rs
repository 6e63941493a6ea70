//! `config.json` of an `instructblip` checkpoint (transformers'
//! `InstructBlipConfig`, with its defaults): the `instructblip_vision_model`
//! tower, the `instructblip_qformer`, `num_query_tokens`, the image token,
//! and a causal `text_config` (Vicuna's Llama). The class's default text
//! model (OPT) and the Flan-T5 checkpoints' encoder-decoder are refused by
//! [`CausalLmConfig`], which names the supported ones.

use serde::Deserialize;

use crate::models::Activation;
use crate::models::text::CausalLmConfig;
use crate::models::vlm::encoder_layer_parameters;

/// `InstructBlipVisionConfig` with its defaults (EVA ViT-g's).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct BlipVisionConfig {
    pub model_type: Option<String>,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub hidden_act: Activation,
    pub layer_norm_eps: f64,
    /// Whether the fused `qkv` has a bias (stored whole, `[q | k | v]`).
    pub qkv_bias: bool,
}

impl Default for BlipVisionConfig {
    fn default() -> Self {
        Self {
            model_type: None,
            hidden_size: 1408,
            intermediate_size: 6144,
            num_hidden_layers: 39,
            num_attention_heads: 16,
            image_size: 224,
            patch_size: 14,
            hidden_act: Activation::Gelu,
            layer_norm_eps: 1e-6,
            qkv_bias: true,
        }
    }
}

impl BlipVisionConfig {
    /// Patches per side (the convolution drops what is left over).
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size.max(1)
    }

    /// Parameters of the tower: patch conv, class token, positions, the
    /// layers and `post_layernorm`.
    pub fn parameter_count(&self) -> usize {
        let (d, g, p) = (self.hidden_size, self.grid(), self.patch_size);
        let no_bias = if self.qkv_bias { 0 } else { 3 * d };
        d * 3 * p * p
            + d
            + d
            + (g * g + 1) * d
            + self.num_hidden_layers
                * (encoder_layer_parameters(d, self.intermediate_size) - no_bias)
            + 2 * d
    }
}

/// `InstructBlipQFormerConfig` with its defaults.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct QFormerConfig {
    pub model_type: Option<String>,
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub intermediate_size: usize,
    pub hidden_act: Activation,
    pub max_position_embeddings: usize,
    pub layer_norm_eps: f64,
    /// Layer `i` cross-attends to the image when `i % frequency == 0`.
    pub cross_attention_frequency: usize,
    /// The width of the image features the cross-attention reads; set to
    /// the vision tower's by `InstructBlipConfig.__post_init__`.
    pub encoder_hidden_size: usize,
    /// transformers 4's key; 5 only has absolute positions.
    pub position_embedding_type: Option<String>,
}

impl Default for QFormerConfig {
    fn default() -> Self {
        Self {
            model_type: None,
            vocab_size: 30522,
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            intermediate_size: 3072,
            hidden_act: Activation::Gelu,
            max_position_embeddings: 512,
            layer_norm_eps: 1e-12,
            cross_attention_frequency: 2,
            encoder_hidden_size: 1408,
            position_embedding_type: None,
        }
    }
}

impl QFormerConfig {
    pub fn has_cross_attention(&self, layer: usize) -> bool {
        layer.is_multiple_of(self.cross_attention_frequency)
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads.max(1)
    }

    /// Parameters of the Q-Former: embeddings and their LayerNorm, then per
    /// layer the self-attention, the cross-attention where it has one, and
    /// the two feed-forwards (text and query).
    pub fn parameter_count(&self) -> usize {
        let (h, i, e) = (
            self.hidden_size,
            self.intermediate_size,
            self.encoder_hidden_size,
        );
        let linear = |a: usize, b: usize| a * b + b;
        let output = linear(h, h) + 2 * h;
        let self_attention = 3 * linear(h, h) + output;
        let cross_attention = linear(h, h) + 2 * linear(e, h) + output;
        let feed_forward = linear(h, i) + linear(i, h) + 2 * h;
        let layers: usize = (0..self.num_hidden_layers)
            .map(|l| {
                self_attention
                    + 2 * feed_forward
                    + if self.has_cross_attention(l) {
                        cross_attention
                    } else {
                        0
                    }
            })
            .sum();
        (self.vocab_size + self.max_position_embeddings) * h + 2 * h + layers
    }
}

/// The keys of `InstructBlipConfig` read here.
#[derive(Debug, Deserialize)]
struct RawTop {
    model_type: String,
    vision_config: Option<serde_json::Value>,
    qformer_config: Option<serde_json::Value>,
    text_config: Option<serde_json::Value>,
    num_query_tokens: Option<usize>,
    image_token_index: Option<u32>,
    image_token_id: Option<u32>,
    tie_word_embeddings: Option<bool>,
}

/// An `instructblip` checkpoint, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct InstructBlipConfig {
    pub model_type: String,
    pub vision: BlipVisionConfig,
    pub qformer: QFormerConfig,
    pub text: CausalLmConfig,
    /// Learned queries, each one image feature in the LM's prompt.
    pub num_query_tokens: usize,
    /// The LM token the query outputs replace.
    pub image_token_id: u32,
}

/// `value` (a sub-config or absent) read with its class's defaults.
fn sub<T: serde::de::DeserializeOwned + Default>(
    value: Option<&serde_json::Value>,
    what: &str,
) -> Result<T, String> {
    match value {
        Some(v) if !v.is_null() => {
            serde_json::from_value(v.clone()).map_err(|e| format!("{what}: {e}"))
        }
        _ => Ok(T::default()),
    }
}

impl InstructBlipConfig {
    /// Parses `config.json`; `Err` says what is unsupported or inconsistent.
    pub fn from_value(value: &serde_json::Value) -> Result<Self, String> {
        let top: RawTop = serde_json::from_value(value.clone()).map_err(|e| e.to_string())?;
        if top.model_type != "instructblip" {
            return Err(format!(
                "model_type `{}` is not instructblip",
                top.model_type
            ));
        }
        let vision: BlipVisionConfig = sub(top.vision_config.as_ref(), "vision_config")?;
        let mut qformer: QFormerConfig = sub(top.qformer_config.as_ref(), "qformer_config")?;
        for (what, found, want) in [
            (
                "vision_config",
                vision.model_type.as_deref(),
                "instructblip_vision_model",
            ),
            (
                "qformer_config",
                qformer.model_type.as_deref(),
                "instructblip_qformer",
            ),
        ] {
            if let Some(other) = found.filter(|t| *t != want) {
                return Err(format!(
                    "{what} model_type `{other}`: instructblip takes `{want}`"
                ));
            }
        }
        let (d, heads) = (vision.hidden_size, vision.num_attention_heads);
        if heads == 0 || !d.is_multiple_of(heads) {
            return Err(format!(
                "vision_config hidden_size {d} is not a multiple of num_attention_heads {heads}"
            ));
        }
        if vision.patch_size == 0 || vision.image_size < vision.patch_size {
            return Err(format!(
                "vision_config image_size {} must hold at least one patch of {}",
                vision.image_size, vision.patch_size
            ));
        }
        let (h, qheads) = (qformer.hidden_size, qformer.num_attention_heads);
        if qheads == 0 || !h.is_multiple_of(qheads) {
            return Err(format!(
                "qformer_config hidden_size {h} is not a multiple of num_attention_heads {qheads}"
            ));
        }
        if qformer.cross_attention_frequency == 0 {
            return Err("qformer_config cross_attention_frequency must be at least 1".into());
        }
        if let Some(other) = qformer
            .position_embedding_type
            .as_deref()
            .filter(|t| *t != "absolute")
        {
            return Err(format!(
                "qformer_config position_embedding_type `{other}`: only absolute positions are supported"
            ));
        }
        // As InstructBlipConfig.__post_init__.
        qformer.encoder_hidden_size = vision.hidden_size;
        let num_query_tokens = top.num_query_tokens.unwrap_or(32);
        if num_query_tokens == 0 {
            return Err("num_query_tokens must be at least 1".into());
        }
        let image_token_id = top.image_token_index.or(top.image_token_id).ok_or(
            "no image_token_index: the query outputs go at the image tokens the processor \
             expands (a checkpoint from before transformers 4.47 must be updated)",
        )?;
        let text = CausalLmConfig::from_value(
            top.text_config.as_ref().unwrap_or(&serde_json::json!({})),
            "opt",
            top.tie_word_embeddings,
        )?;
        Ok(Self {
            model_type: top.model_type,
            vision,
            qformer,
            text,
            num_query_tokens,
            image_token_id,
        })
    }

    /// Parameters of the whole checkpoint: tower, query tokens, Q-Former,
    /// language projection and the language model.
    pub fn parameter_count(&self) -> usize {
        let (h, d) = (self.qformer.hidden_size, self.text.decoder.hidden_size);
        self.vision.parameter_count()
            + self.num_query_tokens * h
            + self.qformer.parameter_count()
            + h * d
            + d
            + self.text.decoder.parameter_count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Salesforce/instructblip-vicuna-7b's settings as its model card and
    /// the class defaults give them: EVA ViT-g/14 at 224 px, a 12-layer
    /// Q-Former cross-attending every other layer with 32 queries, Vicuna-7B.
    fn vicuna_7b() -> serde_json::Value {
        serde_json::json!({
            "model_type": "instructblip",
            "num_query_tokens": 32,
            "image_token_index": 32001,
            "vision_config": {"model_type": "instructblip_vision_model"},
            "qformer_config": {"model_type": "instructblip_qformer", "vocab_size": 30523,
                "position_embedding_type": "absolute"},
            "text_config": {"model_type": "llama", "vocab_size": 32002,
                "max_position_embeddings": 2048, "rms_norm_eps": 1e-6,
                "tie_word_embeddings": false}
        })
    }

    #[test]
    fn released_settings_resolve_and_count() {
        let c = InstructBlipConfig::from_value(&vicuna_7b()).unwrap();
        assert_eq!(
            (c.vision.hidden_size, c.vision.num_hidden_layers),
            (1408, 39)
        );
        assert_eq!(
            (c.vision.image_size, c.vision.patch_size, c.vision.grid()),
            (224, 14, 16)
        );
        assert_eq!(c.qformer.encoder_hidden_size, 1408);
        let cross: Vec<bool> = (0..12).map(|l| c.qformer.has_cross_attention(l)).collect();
        assert_eq!(cross.iter().filter(|&&x| x).count(), 6);
        assert!(cross[0] && !cross[1] && cross[10] && !cross[11]);
        assert_eq!(c.text.decoder.hidden_size, 4096);
        assert_eq!(c.text.decoder.sliding_windows.len(), 32);
        let p = c.parameter_count();
        eprintln!(
            "instructblip-vicuna-7b: {p} parameters, {:.2} GiB in bf16",
            (2 * p) as f64 / (1u64 << 30) as f64
        );
        assert!((7_800_000_000..8_000_000_000).contains(&p), "{p}");
    }

    #[test]
    fn what_is_not_served_is_refused_by_name() {
        let mut opt = vicuna_7b();
        opt.as_object_mut().unwrap().remove("text_config");
        let err = InstructBlipConfig::from_value(&opt).unwrap_err();
        assert!(err.contains("`opt`"), "{err}");
        let mut t5 = vicuna_7b();
        t5["text_config"] = serde_json::json!({"model_type": "t5"});
        assert!(InstructBlipConfig::from_value(&t5).is_err());
        let mut old = vicuna_7b();
        old.as_object_mut().unwrap().remove("image_token_index");
        let err = InstructBlipConfig::from_value(&old).unwrap_err();
        assert!(err.contains("image_token_index"), "{err}");
        let mut zero = vicuna_7b();
        zero["qformer_config"]["cross_attention_frequency"] = 0.into();
        assert!(InstructBlipConfig::from_value(&zero).is_err());
        let mut relative = vicuna_7b();
        relative["qformer_config"]["position_embedding_type"] = "relative_key".into();
        let err = InstructBlipConfig::from_value(&relative).unwrap_err();
        assert!(err.contains("relative_key"), "{err}");
    }
}
