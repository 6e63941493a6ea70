//! The Phi-3 decoder's configuration (`phi3`, and the language model of
//! `phi4_multimodal` / `phi4mm`), resolved to a [`DecoderConfig`] with fused
//! `qkv_proj` / `gate_up_proj` weights, and its rotary embedding: a
//! `partial_rotary_factor` of each head rotated, LongRoPE's `short_factor`
//! below `original_max_position_embeddings` positions and `long_factor`
//! above, both with the attention factor on cos/sin, as transformers'
//! `_compute_longrope_parameters` and `longrope_frequency_update` compute
//! them. Both spellings of the rotary keys are read: transformers 5's
//! `rope_parameters` and the hub's `rope_theta` + `rope_scaling` +
//! `partial_rotary_factor`.

use candle_core::Device;
use serde::Deserialize;

use super::Activation;
use super::decoder::{BlockLayout, DecoderConfig, RopeAngles};
use super::text::OneOrMany;

#[derive(Debug, Clone, Default, Deserialize)]
struct RawRope {
    rope_type: Option<String>,
    #[serde(rename = "type")]
    kind: Option<String>,
    rope_theta: Option<f64>,
    partial_rotary_factor: Option<f64>,
    short_factor: Option<Vec<f64>>,
    long_factor: Option<Vec<f64>>,
    factor: Option<f64>,
    attention_factor: Option<f64>,
    original_max_position_embeddings: Option<usize>,
}

/// Every key the Phi-3 decoders read; `None` takes the model type's default.
#[derive(Debug, Clone, Default, Deserialize)]
struct RawPhi3 {
    vocab_size: Option<usize>,
    hidden_size: Option<usize>,
    intermediate_size: Option<usize>,
    num_hidden_layers: Option<usize>,
    num_attention_heads: Option<usize>,
    num_key_value_heads: Option<usize>,
    head_dim: Option<usize>,
    hidden_act: Option<Activation>,
    max_position_embeddings: Option<usize>,
    original_max_position_embeddings: Option<usize>,
    rms_norm_eps: Option<f64>,
    tie_word_embeddings: Option<bool>,
    rope_theta: Option<f64>,
    partial_rotary_factor: Option<f64>,
    rope_parameters: Option<RawRope>,
    rope_scaling: Option<RawRope>,
    sliding_window: Option<usize>,
    eos_token_id: Option<OneOrMany>,
}

/// The `model_type`s whose decoder this module reads.
pub const PHI3_TYPES: &[&str] = &["phi3", "phi4_multimodal", "phi4mm"];

/// A Phi-3 decoder's rotary embedding.
#[derive(Debug, Clone, PartialEq)]
pub struct Phi3Rope {
    /// `rot / 2` frequencies below the switch (or always, without LongRoPE).
    short: Vec<f32>,
    /// LongRoPE's frequencies above `original_max_position_embeddings`.
    long: Option<Vec<f32>>,
    /// Multiplies cos and sin (LongRoPE's attention factor; 1 otherwise).
    pub scale: f32,
    pub original_max_position_embeddings: usize,
}

impl Phi3Rope {
    /// The frequencies a sequence of `len` positions uses (transformers picks
    /// them by the largest position of the forward + 1).
    pub fn frequencies(&self, len: usize) -> &[f32] {
        match &self.long {
            Some(long) if len > self.original_max_position_embeddings => long,
            _ => &self.short,
        }
    }

    /// Whether a sequence growing from `from` to `to` positions crosses the
    /// switch from the short to the long factors.
    pub fn crosses_switch(&self, from: usize, to: usize) -> bool {
        self.long.is_some()
            && from <= self.original_max_position_embeddings
            && to > self.original_max_position_embeddings
    }

    /// Angles of `positions` (row-major `B x T`), row `b` with the
    /// frequencies of a sequence of `lengths[b]` positions.
    pub(crate) fn angles(
        &self,
        positions: &[u32],
        lengths: &[usize],
        t: usize,
        device: &Device,
    ) -> candle_core::Result<RopeAngles> {
        let b = lengths.len();
        let half = self.short.len();
        let mut angles = Vec::with_capacity(b * t * half);
        for (row, &len) in lengths.iter().enumerate() {
            let f = self.frequencies(len);
            for &p in &positions[row * t..(row + 1) * t] {
                angles.extend(f.iter().map(|f| p as f32 * f));
            }
        }
        RopeAngles::scaled(&angles, self.scale, b, t, device)
    }
}

/// A Phi-3 decoder's config, resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct Phi3Config {
    pub decoder: DecoderConfig,
    pub rope: Phi3Rope,
    pub max_position_embeddings: usize,
    pub eos_token_ids: Vec<u32>,
}

impl Phi3Config {
    /// The decoder keys of `value` (a top-level config) with the defaults of
    /// `model_type`'s config class (`Phi3Config`, or `Phi4MultimodalConfig`
    /// for both Phi-4-multimodal layouts).
    pub fn from_value(
        value: &serde_json::Value,
        model_type: &str,
    ) -> std::result::Result<Self, String> {
        let t: RawPhi3 = serde_json::from_value(value.clone()).map_err(|e| e.to_string())?;
        // (vocab, kv heads, max positions, eos)
        let (vocab, kv, max_pos, eos) = match model_type {
            "phi3" => (32064, None, 4096, vec![32000]),
            "phi4_multimodal" | "phi4mm" => (200064, Some(8), 131072, vec![199999, 200020]),
            other => {
                return Err(format!(
                    "`{other}` has no Phi-3 decoder (supported: {})",
                    PHI3_TYPES.join(", ")
                ));
            }
        };
        let hidden_size = t.hidden_size.unwrap_or(3072);
        let heads = t.num_attention_heads.unwrap_or(32);
        if heads == 0 {
            return Err("num_attention_heads is 0".into());
        }
        let head_dim = t.head_dim.unwrap_or(hidden_size / heads);
        let kv_heads = t.num_key_value_heads.or(kv).unwrap_or(heads);
        if kv_heads == 0 || !heads.is_multiple_of(kv_heads) {
            return Err(format!(
                "num_attention_heads {heads} must be a multiple of num_key_value_heads {kv_heads}"
            ));
        }
        let n = t.num_hidden_layers.unwrap_or(32);
        let decoder = DecoderConfig {
            layout: BlockLayout::LLAMA,
            hidden_size,
            intermediate_size: t.intermediate_size.unwrap_or(8192),
            num_attention_heads: heads,
            num_key_value_heads: kv_heads,
            head_dim,
            rms_norm_eps: t.rms_norm_eps.unwrap_or(1e-5),
            hidden_act: t.hidden_act.unwrap_or(Activation::Silu),
            qkv_bias: false,
            o_bias: false,
            mlp_bias: false,
            fused_projections: true,
            sliding_windows: vec![t.sliding_window; n],
            vocab_size: t.vocab_size.unwrap_or(vocab),
            tie_word_embeddings: t.tie_word_embeddings.unwrap_or(false),
        };
        let max_position_embeddings = t.max_position_embeddings.unwrap_or(max_pos);
        let rope = rope(&t, head_dim, max_position_embeddings)?;
        Ok(Self {
            decoder,
            rope,
            max_position_embeddings,
            eos_token_ids: t.eos_token_id.map_or(eos, |e| e.to_vec()),
        })
    }
}

fn rope(
    t: &RawPhi3,
    head_dim: usize,
    max_positions: usize,
) -> std::result::Result<Phi3Rope, String> {
    let raw = t
        .rope_parameters
        .clone()
        .or_else(|| t.rope_scaling.clone())
        .unwrap_or_default();
    let theta = raw.rope_theta.or(t.rope_theta).unwrap_or(10000.0);
    let partial = raw
        .partial_rotary_factor
        .or(t.partial_rotary_factor)
        .unwrap_or(1.0);
    let dim = (head_dim as f64 * partial) as usize;
    if dim == 0 || !dim.is_multiple_of(2) || dim > head_dim {
        return Err(format!(
            "partial_rotary_factor {partial} of head_dim {head_dim} gives {dim} rotary dims (must be even, 2..=head_dim)"
        ));
    }
    let kind = raw
        .rope_type
        .clone()
        .or_else(|| raw.kind.clone())
        .unwrap_or_else(|| "default".into());
    let frequencies = |factors: Option<&[f64]>| -> std::result::Result<Vec<f32>, String> {
        if let Some(f) = factors
            && f.len() != dim / 2
        {
            return Err(format!(
                "LongRoPE factors have {} entries; {dim} rotary dims need {}",
                f.len(),
                dim / 2
            ));
        }
        Ok((0..dim / 2)
            .map(|i| {
                let base = (theta as f32).powf((2 * i) as f32 / dim as f32);
                let ext = factors.map_or(1.0, |f| f[i] as f32);
                1.0 / (ext * base)
            })
            .collect())
    };
    let original = raw
        .original_max_position_embeddings
        .or(t.original_max_position_embeddings)
        .unwrap_or(4096);
    match kind.as_str() {
        "default" => Ok(Phi3Rope {
            short: frequencies(None)?,
            long: None,
            scale: 1.0,
            original_max_position_embeddings: original,
        }),
        // Older Phi-3 configs spell LongRoPE `su` or `yarn`.
        "longrope" | "su" | "yarn" => {
            let need = |f: &Option<Vec<f64>>, key: &str| {
                f.clone()
                    .ok_or_else(|| format!("rope `longrope` needs `{key}`"))
            };
            let short = need(&raw.short_factor, "short_factor")?;
            let long = need(&raw.long_factor, "long_factor")?;
            // Phi-3's `original_max_position_embeddings` outside the rope
            // keys wins, as transformers' standardisation does.
            let original = t
                .original_max_position_embeddings
                .or(raw.original_max_position_embeddings)
                .unwrap_or(max_positions);
            let factor = raw.factor.unwrap_or(max_positions as f64 / original as f64);
            let scale = raw.attention_factor.unwrap_or_else(|| {
                if factor <= 1.0 {
                    1.0
                } else {
                    (1.0 + factor.ln() / (original as f64).ln()).sqrt()
                }
            });
            Ok(Phi3Rope {
                short: frequencies(Some(&short))?,
                long: Some(frequencies(Some(&long))?),
                scale: scale as f32,
                original_max_position_embeddings: original,
            })
        }
        other => Err(format!(
            "rope type `{other}` is not implemented for Phi-3 (default, longrope)"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn longrope_switches_on_length_and_scales() {
        let c = Phi3Config::from_value(
            &serde_json::json!({
                "hidden_size": 64, "num_attention_heads": 4, "num_key_value_heads": 2, "num_hidden_layers": 2,
                "partial_rotary_factor": 0.5, "max_position_embeddings": 400,
                "original_max_position_embeddings": 100, "sliding_window": 50,
                "rope_scaling": {"type": "longrope", "short_factor": [1.0, 1.0, 1.0, 1.0],
                    "long_factor": [2.0, 2.0, 2.0, 2.0]}
            }),
            "phi4mm",
        )
        .unwrap();
        assert_eq!(c.decoder.num_key_value_heads, 2);
        assert!(c.decoder.fused_projections);
        assert_eq!(c.decoder.sliding_windows, vec![Some(50); 2]);
        assert_eq!(c.rope.frequencies(100).len(), 4);
        assert_eq!(c.rope.frequencies(100)[0], 1.0);
        assert_eq!(c.rope.frequencies(101)[0], 0.5);
        let want = (1.0 + 4f64.ln() / 100f64.ln()).sqrt() as f32;
        assert!((c.rope.scale - want).abs() < 1e-7);
        assert!(c.rope.crosses_switch(90, 101) && !c.rope.crosses_switch(101, 120));
        assert_eq!(c.eos_token_ids, vec![199999, 200020]);
        let bad = serde_json::json!({"rope_scaling": {"type": "longrope", "short_factor": [1.0], "long_factor": [1.0]}});
        assert!(
            Phi3Config::from_value(&bad, "phi3")
                .unwrap_err()
                .contains("entries")
        );
        let dynamic = serde_json::json!({"rope_scaling": {"type": "dynamic", "factor": 2.0}});
        assert!(Phi3Config::from_value(&dynamic, "phi3").is_err());
    }
}
