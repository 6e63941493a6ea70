//! The rotary scaling a decoder's config names, parsed in one place: both
//! spellings (transformers 5's `rope_parameters`, the hub's `rope_theta` +
//! `rope_scaling`, whose kind is `rope_type` or the older `type`).

use serde::Deserialize;

use crate::models::decoder::RopeScaling;

/// `rope_parameters` / `rope_scaling` as written.
#[derive(Debug, Clone, Default, Deserialize)]
pub(crate) struct RawRope {
    rope_type: Option<String>,
    #[serde(rename = "type")]
    kind: Option<String>,
    pub rope_theta: Option<f64>,
    factor: Option<f32>,
    low_freq_factor: Option<f32>,
    high_freq_factor: Option<f32>,
    original_max_position_embeddings: Option<f32>,
}

impl RawRope {
    /// The scaling (`default`, `linear`, `llama3`), with `max_positions`
    /// for llama3's original length when the config does not give it.
    pub fn scaling(&self, max_positions: usize) -> Result<RopeScaling, String> {
        let kind = self
            .rope_type
            .clone()
            .or_else(|| self.kind.clone())
            .unwrap_or_else(|| "default".into());
        let need =
            |v: Option<f32>, key: &str| v.ok_or_else(|| format!("rope `{kind}` needs `{key}`"));
        Ok(match kind.as_str() {
            "default" => RopeScaling::Default,
            "linear" => RopeScaling::Linear {
                factor: need(self.factor, "factor")?,
            },
            "llama3" => RopeScaling::Llama3 {
                factor: need(self.factor, "factor")?,
                low_freq_factor: need(self.low_freq_factor, "low_freq_factor")?,
                high_freq_factor: need(self.high_freq_factor, "high_freq_factor")?,
                original_max_position_embeddings: self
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
}
