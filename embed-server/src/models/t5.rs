//! The T5 encoder (`model_type` `t5`, and `mt5`, the same network with other
//! defaults), as `transformers.models.t5.modeling_t5.T5EncoderModel`: a
//! text-only family. An item is a prompt; images are refused.
//!
//! Token embeddings (no positions, no scale) are hidden state 0. Each block
//! adds one: RMS-norm (`T5LayerNorm`) then self-attention with no query
//! scaling, under the padding mask plus the relative-position bias that the
//! first block computes (bidirectional buckets) and every block shares, with
//! a residual; then RMS-norm, the feed-forward (`wi`, activation, `wo`; or
//! gated, `act(wi_0) * wi_1`, per `feed_forward_proj`) and a residual. As
//! transformers reports `hidden_states`, the last entry is the last block's
//! output after `final_layer_norm` (it ties it to `last_hidden_state`).
//!
//! `umt5` (a bias per block) is not served.
//!
//! Not candle-transformers' `t5`: its blocks are private and run all at
//! once, its encoder takes no padding mask (a batch of prompts of different
//! lengths would differ from transformers), it maps `gelu` to the tanh
//! approximation, and its config has no HF defaults for most fields.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Embedding, Linear, RmsNorm, VarBuilder};
use image::DynamicImage;
use serde::{Deserialize, Serialize};

use super::Activation;
use super::layers::{Attention, additive_mask};
use super::tokenizer::{TextTokenizer, text_inputs};
use super::{
    BatchHiddenStates, EmbedModel, ImageSize, ModelError, ModelInfo, Prepared, Result, Taps,
    TextBatch, TextPadding, TextTowerInfo, Tower, load_weights, parse_config, read_json,
    run_tapped,
};

/// Prompts are cut at the tokenizer's `model_max_length`, or at T5's
/// pre-training length when it names none.
const DEFAULT_MAX_LENGTH: usize = 512;

/// `T5Config` (and `MT5Config` through [`T5Config::defaults`]), the fields
/// the encoder reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct T5Config {
    pub vocab_size: usize,
    pub d_model: usize,
    pub d_kv: usize,
    pub d_ff: usize,
    pub num_layers: usize,
    pub num_heads: usize,
    pub relative_attention_num_buckets: usize,
    pub relative_attention_max_distance: usize,
    pub layer_norm_epsilon: f64,
    /// `{act}` or `gated-{act}`; `gated-gelu` means `gelu_new`.
    pub feed_forward_proj: String,
}

impl Default for T5Config {
    fn default() -> Self {
        Self {
            vocab_size: 32128,
            d_model: 512,
            d_kv: 64,
            d_ff: 2048,
            num_layers: 6,
            num_heads: 8,
            relative_attention_num_buckets: 32,
            relative_attention_max_distance: 128,
            layer_norm_epsilon: 1e-6,
            feed_forward_proj: "relu".into(),
        }
    }
}

impl T5Config {
    /// transformers' defaults for `model_type`.
    pub fn defaults(model_type: &str) -> Self {
        match model_type {
            "mt5" => Self {
                vocab_size: 250112,
                d_ff: 1024,
                num_layers: 8,
                num_heads: 6,
                feed_forward_proj: "gated-gelu".into(),
                ..Self::default()
            },
            _ => Self::default(),
        }
    }

    /// `config.json` over the defaults of its `model_type`.
    pub fn from_json(config: &serde_json::Value, model_type: &str, path: &Path) -> Result<Self> {
        let mut merged = serde_json::to_value(Self::defaults(model_type)).map_err(|source| {
            ModelError::Json {
                path: path.to_path_buf(),
                source,
            }
        })?;
        if let (Some(base), Some(given)) = (merged.as_object_mut(), config.as_object()) {
            for (key, value) in given {
                if base.contains_key(key) {
                    base.insert(key.clone(), value.clone());
                }
            }
        }
        parse_config(merged, path)
    }

    /// `(is_gated_act, dense_act_fn)` as `T5Config.__post_init__` derives
    /// them, refusing what its validation refuses.
    pub fn feed_forward(&self) -> std::result::Result<(bool, Activation), String> {
        let proj = self.feed_forward_proj.as_str();
        let parts: Vec<&str> = proj.split('-').collect();
        let (gated, act) = match parts.as_slice() {
            [act] => (false, *act),
            ["gated", act] => (true, *act),
            _ => {
                return Err(format!(
                    "feed_forward_proj `{proj}` is not `{{ACT}}` or `gated-{{ACT}}`"
                ));
            }
        };
        let act = if proj == "gated-gelu" {
            "gelu_new"
        } else {
            act
        };
        let act = serde_json::from_value(serde_json::Value::String(act.into()))
            .map_err(|_| format!("feed_forward_proj `{proj}`: unsupported activation `{act}`"))?;
        Ok((gated, act))
    }
}

/// The feed-forward of a block, gated or not.
enum FeedForward {
    Dense {
        wi: Linear,
        wo: Linear,
        act: Activation,
    },
    Gated {
        wi_0: Linear,
        wi_1: Linear,
        wo: Linear,
        act: Activation,
    },
}

impl FeedForward {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Self::Dense { wi, wo, act } => wo.forward(&act.forward(&wi.forward(x)?)?),
            Self::Gated {
                wi_0,
                wi_1,
                wo,
                act,
            } => wo.forward(&(act.forward(&wi_0.forward(x)?)? * wi_1.forward(x)?)?),
        }
    }
}

/// `encoder.block.{i}`: `layer.0` attention, `layer.1` feed-forward.
struct Block {
    attention_norm: RmsNorm,
    attention: Attention,
    feed_forward_norm: RmsNorm,
    feed_forward: FeedForward,
}

impl Block {
    fn load(
        vb: VarBuilder,
        c: &T5Config,
        gated: bool,
        act: Activation,
    ) -> candle_core::Result<Self> {
        let (d, inner) = (c.d_model, c.num_heads * c.d_kv);
        let attn = vb.pp("layer.0.SelfAttention");
        let lin = |i: usize, o: usize, vb: VarBuilder| candle_nn::linear_no_bias(i, o, vb);
        let attention = Attention::new(
            lin(d, inner, attn.pp("q"))?,
            lin(d, inner, attn.pp("k"))?,
            lin(d, inner, attn.pp("v"))?,
            lin(inner, d, attn.pp("o"))?,
            c.num_heads,
            c.d_kv,
        )?
        .unscaled();
        let ff = vb.pp("layer.1.DenseReluDense");
        let feed_forward = if gated {
            FeedForward::Gated {
                wi_0: lin(d, c.d_ff, ff.pp("wi_0"))?,
                wi_1: lin(d, c.d_ff, ff.pp("wi_1"))?,
                wo: lin(c.d_ff, d, ff.pp("wo"))?,
                act,
            }
        } else {
            FeedForward::Dense {
                wi: lin(d, c.d_ff, ff.pp("wi"))?,
                wo: lin(c.d_ff, d, ff.pp("wo"))?,
                act,
            }
        };
        let eps = c.layer_norm_epsilon;
        Ok(Self {
            attention_norm: candle_nn::rms_norm(d, eps, vb.pp("layer.0.layer_norm"))?,
            attention,
            feed_forward_norm: candle_nn::rms_norm(d, eps, vb.pp("layer.1.layer_norm"))?,
            feed_forward,
        })
    }

    /// `bias`: the additive padding mask plus the position bias,
    /// `[B, heads, L, L]` `f32`.
    fn forward(&self, x: &Tensor, bias: &Tensor) -> candle_core::Result<Tensor> {
        let h = self
            .attention
            .forward(&self.attention_norm.forward(x)?, Some(bias))?;
        let x = (x + h)?;
        let h = self
            .feed_forward
            .forward(&self.feed_forward_norm.forward(&x)?)?;
        x + h
    }
}

/// T5's bidirectional relative-position bucket of `key - query`, as
/// `T5Attention._relative_position_bucket` computes it (the log in `f32`).
fn relative_position_bucket(relative: i64, num_buckets: usize, max_distance: usize) -> usize {
    let half = num_buckets / 2;
    let offset = if relative > 0 { half } else { 0 };
    let distance = relative.unsigned_abs() as usize;
    let max_exact = half / 2;
    if distance < max_exact {
        return offset + distance;
    }
    let log_ratio = (distance as f32 / max_exact as f32).ln();
    let log_range = (max_distance as f64 / max_exact as f64).ln() as f32;
    let large = max_exact + (log_ratio / log_range * (half - max_exact) as f32) as usize;
    offset + large.min(half.saturating_sub(1))
}

/// A loaded T5 encoder and its tokenizer.
pub struct T5 {
    info: ModelInfo,
    embed_tokens: Embedding,
    relative_attention_bias: Embedding,
    blocks: Vec<Block>,
    final_layer_norm: RmsNorm,
    num_buckets: usize,
    max_distance: usize,
    vocab_size: usize,
    max_length: usize,
    tokenizer: TextTokenizer,
    device: Device,
}

/// What a T5 item becomes: a prompt known to fit untruncated.
#[derive(Debug, Clone)]
pub struct T5Input(String);

impl T5 {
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
            .unwrap_or("t5");
        let c = T5Config::from_json(config, model_type, &config_path)?;
        let config_error = |message: String| ModelError::Config {
            path: config_path.clone(),
            message,
        };
        let (gated, act) = c.feed_forward().map_err(config_error)?;
        if c.num_heads == 0 || c.d_kv == 0 || c.relative_attention_num_buckets < 4 {
            return Err(config_error(format!(
                "num_heads {}, d_kv {} and relative_attention_num_buckets {} (at least 4) must be positive",
                c.num_heads, c.d_kv, c.relative_attention_num_buckets
            )));
        }
        let max_length = tokenizer_max_length(dir)?;
        let tokenizer = TextTokenizer::load(dir, TextPadding::Longest, max_length)?;

        let vb = load_weights(dir, device, dtype)?;
        // T5ForConditionalGeneration shares `shared`; an encoder-only
        // checkpoint may hold only the encoder's copy.
        let embed_vb = if vb.contains_tensor("shared.weight") {
            vb.pp("shared")
        } else {
            vb.pp("encoder.embed_tokens")
        };
        let encoder = vb.pp("encoder");
        let blocks = (0..c.num_layers)
            .map(|i| Block::load(encoder.pp(format!("block.{i}")), &c, gated, act))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let num_hidden_states = c.num_layers + 1;
        let text = TextTowerInfo {
            hidden_size: c.d_model,
            num_hidden_states,
            max_length,
            padding: TextPadding::Longest,
        };
        Ok(Self {
            info: ModelInfo {
                model_type: model_type.to_string(),
                hidden_size: c.d_model,
                num_hidden_states,
                image_size: ImageSize {
                    height: 0,
                    width: 0,
                },
                num_image_tokens: 0,
                promptable: false,
                text_only: true,
                has_text_tower: true,
                text: Some(text),
                can_generate: false,
                otter: None,
                lora: None,
            },
            embed_tokens: candle_nn::embedding(c.vocab_size, c.d_model, embed_vb)?,
            relative_attention_bias: candle_nn::embedding(
                c.relative_attention_num_buckets,
                c.num_heads,
                encoder.pp("block.0.layer.0.SelfAttention.relative_attention_bias"),
            )?,
            blocks,
            final_layer_norm: candle_nn::rms_norm(
                c.d_model,
                c.layer_norm_epsilon,
                encoder.pp("final_layer_norm"),
            )?,
            num_buckets: c.relative_attention_num_buckets,
            max_distance: c.relative_attention_max_distance,
            vocab_size: c.vocab_size,
            max_length,
            tokenizer,
            device: device.clone(),
        })
    }

    /// Tokenise prompts as transformers' tokenizer does with
    /// `padding=True` (an end token appended, padded on the right).
    pub fn tokenize(&self, prompts: &[&str]) -> Result<TextBatch> {
        self.tokenizer.encode(prompts)
    }

    /// The tapped `hidden_states` for `input_ids` and `attention_mask`
    /// `[B, L]` (mask 1 = token): `[B, L, d_model]` on the model's device.
    pub fn tapped(
        &self,
        input_ids: &Tensor,
        attention_mask: &Tensor,
        taps: &Taps,
    ) -> Result<Vec<Tensor>> {
        taps.check(self.info.num_hidden_states)?;
        let (ids, keep) = text_inputs(
            input_ids,
            attention_mask,
            self.max_length,
            self.vocab_size,
            &self.device,
        )?;
        Ok(self.run(&ids, &keep, taps)?)
    }

    /// Every entry of `hidden_states`.
    pub fn hidden_states(
        &self,
        input_ids: &Tensor,
        attention_mask: &Tensor,
    ) -> Result<Vec<Tensor>> {
        self.tapped(
            input_ids,
            attention_mask,
            &Taps::all(self.info.num_hidden_states),
        )
    }

    fn run(&self, ids: &Tensor, keep: &Tensor, taps: &Taps) -> candle_core::Result<Vec<Tensor>> {
        let (_, l) = ids.dims2()?;
        let x = self.embed_tokens.forward(ids)?;
        // [B, heads, L, L], shared by every block.
        let bias = self
            .position_bias(l)?
            .broadcast_add(&additive_mask(keep, false)?)?;
        let mut kept = run_tapped(&self.blocks, x, taps, |block, x| block.forward(x, &bias))?;
        let last = self.blocks.len();
        if taps.contains(last)
            && let Some(out) = kept.last_mut()
        {
            *out = self.final_layer_norm.forward(out)?;
        }
        Ok(kept)
    }

    /// `[1, heads, L, L]` `f32`: the first block's bias of each query/key
    /// offset.
    fn position_bias(&self, l: usize) -> candle_core::Result<Tensor> {
        let buckets: Vec<u32> = (0..l as i64)
            .flat_map(|q| {
                (0..l as i64).map(move |k| {
                    relative_position_bucket(k - q, self.num_buckets, self.max_distance) as u32
                })
            })
            .collect();
        let buckets = Tensor::from_vec(buckets, (l, l), &self.device)?;
        self.relative_attention_bias
            .forward(&buckets)?
            .permute((2, 0, 1))?
            .unsqueeze(0)?
            .to_dtype(DType::F32)
    }
}

/// `model_max_length` of `tokenizer_config.json` when it is a real limit
/// (transformers writes a huge number when there is none).
fn tokenizer_max_length(dir: &Path) -> Result<usize> {
    let config = read_json(&dir.join("tokenizer_config.json"))?;
    Ok(config
        .get("model_max_length")
        .and_then(|v| v.as_u64())
        .filter(|&n| n > 0 && n <= 1 << 20)
        .map_or(DEFAULT_MAX_LENGTH, |n| n as usize))
}

impl EmbedModel for T5 {
    type Input = T5Input;

    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn prepare(
        &self,
        image: Option<&DynamicImage>,
        prompt: Option<&str>,
    ) -> Result<Prepared<T5Input>> {
        match (image, prompt) {
            (None, Some(prompt)) => {
                let batch = self.tokenize(&[prompt])?;
                if batch.truncated.first().copied().unwrap_or(false) {
                    return Err(ModelError::PromptTooLong {
                        max_tokens: self.max_length,
                    });
                }
                Ok(Prepared {
                    input: T5Input(prompt.to_string()),
                    tower: Tower::Text,
                    tokens: batch.lengths.first().copied().unwrap_or(0),
                })
            }
            (Some(_), _) => Err(ModelError::TextOnly {
                model_type: self.info.model_type.clone(),
            }),
            (None, None) => Err(ModelError::InvalidInput("an item needs a prompt".into())),
        }
    }

    fn forward(&self, tower: Tower, batch: &[&T5Input], taps: &Taps) -> Result<BatchHiddenStates> {
        if tower != Tower::Text {
            return Err(ModelError::TextOnly {
                model_type: self.info.model_type.clone(),
            });
        }
        let prompts: Vec<&str> = batch.iter().map(|p| p.0.as_str()).collect();
        let tokens = self.tokenize(&prompts)?;
        let layers = self.tapped(&tokens.input_ids, &tokens.attention_mask, taps)?;
        let mask = tokens.attention_mask.to_device(&self.device)?;
        BatchHiddenStates::new(taps.clone(), layers, mask)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_follow_transformers() {
        // torch: T5Attention._relative_position_bucket(r, True, buckets, max_distance)
        let want = [
            10, 10, 10, 10, 10, 9, 9, 9, 9, 8, 8, 8, 8, 7, 6, 5, 4, 3, 2, 1, 0, 17, 18, 19, 20, 21,
            22, 23, 24, 24, 24, 24, 25, 25, 25, 25, 26, 26, 26, 26, 26,
        ];
        let got: Vec<usize> = (-20..=20)
            .map(|r| relative_position_bucket(r, 32, 128))
            .collect();
        assert_eq!(got, want);
        let far: Vec<usize> = [-1000, -127, -128, -64, 64, 127, 128, 1000]
            .iter()
            .map(|&r| relative_position_bucket(r, 32, 128))
            .collect();
        assert_eq!(far, [15, 15, 15, 14, 30, 31, 31, 31]);
        let small: Vec<usize> = (-9..=9)
            .map(|r| relative_position_bucket(r, 8, 20))
            .collect();
        assert_eq!(
            small,
            [3, 3, 3, 2, 2, 2, 2, 2, 1, 0, 5, 6, 6, 6, 6, 6, 7, 7, 7]
        );
    }

    #[test]
    fn feed_forward_proj_is_read_as_transformers_reads_it() {
        let c = |proj: &str| T5Config {
            feed_forward_proj: proj.into(),
            ..T5Config::default()
        };
        assert_eq!(c("relu").feed_forward(), Ok((false, Activation::Relu)));
        assert_eq!(
            c("gated-gelu").feed_forward(),
            Ok((true, Activation::GeluTanh))
        );
        assert_eq!(c("gelu").feed_forward(), Ok((false, Activation::Gelu)));
        assert_eq!(c("gated-silu").feed_forward(), Ok((true, Activation::Silu)));
        for bad in ["gated-gelu-x", "dense-relu", "gated-mish"] {
            assert!(c(bad).feed_forward().is_err(), "{bad}");
        }
        let path = Path::new("config.json");
        let mt5 = T5Config::from_json(&serde_json::json!({"d_model": 64}), "mt5", path).unwrap();
        assert_eq!((mt5.d_model, mt5.d_ff, mt5.num_heads), (64, 1024, 6));
        assert_eq!(mt5.feed_forward_proj, "gated-gelu");
        let t5 = T5Config::from_json(&serde_json::json!({"num_layers": 2}), "t5", path).unwrap();
        assert_eq!((t5.num_layers, t5.d_ff), (2, 2048));
    }
}
