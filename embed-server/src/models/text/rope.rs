//! The rotary embedding a decoder's config names, parsed in one place: both
//! spellings (transformers 5's `rope_parameters`, the hub's `rope_theta` +
//! `rope_scaling` + `partial_rotary_factor` beside it, the kind as
//! `rope_type` or the older `type`), every variant's keys (`default`,
//! `linear`, `llama3`, `longrope`, M-RoPE's `mrope_section`), and the
//! frequencies each gives, as transformers' `ROPE_INIT_FUNCTIONS` compute
//! them in `f32`. `dynamic` and `yarn` are refused by name. M-RoPE's
//! positions and angles, which Qwen-VL and SAIL share, are built here too.

use candle_core::Device;
use serde::Deserialize;

use crate::models::ModelError;
use crate::models::decoder::{RopeAngles, inverse_frequencies};

/// `rope_parameters` / `rope_scaling` as written.
#[derive(Debug, Clone, Default, Deserialize)]
pub(crate) struct RawRope {
    rope_type: Option<String>,
    #[serde(rename = "type")]
    kind: Option<String>,
    pub rope_theta: Option<f64>,
    partial_rotary_factor: Option<f64>,
    factor: Option<f64>,
    low_freq_factor: Option<f64>,
    high_freq_factor: Option<f64>,
    original_max_position_embeddings: Option<f64>,
    short_factor: Option<Vec<f64>>,
    long_factor: Option<Vec<f64>>,
    attention_factor: Option<f64>,
    mrope_section: Option<Vec<usize>>,
}

/// The rope keys a config keeps beside its rope dict (the hub layout), read
/// where the dict lacks them.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Beside {
    pub rope_theta: Option<f64>,
    pub partial_rotary_factor: Option<f64>,
    /// Phi-3's; it wins over the dict's for LongRoPE, as transformers'
    /// standardisation has it.
    pub original_max_position_embeddings: Option<usize>,
}

/// What a config class fills in for absent rope keys.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RopeDefaults {
    pub theta: f64,
    /// Qwen-VL's text models always use M-RoPE, with this split when the
    /// config gives none.
    pub mrope_section: Option<[usize; 3]>,
}

impl RopeDefaults {
    pub const PLAIN: Self = Self {
        theta: 10000.0,
        mrope_section: None,
    };
}

/// How the frequencies are scaled.
#[derive(Debug, Clone, PartialEq)]
pub enum RopeScaling {
    Default,
    /// Positions divided by `factor` (`linear`).
    Linear {
        factor: f32,
    },
    /// Llama 3.1's frequency-dependent interpolation (`llama3`).
    Llama3 {
        factor: f32,
        low_freq_factor: f32,
        high_freq_factor: f32,
        original_max_position_embeddings: f32,
    },
    /// LongRoPE (`longrope`, Phi-3): each frequency divided by its
    /// `short_factor` for sequences up to `original_max_position_embeddings`
    /// positions and by its `long_factor` beyond, cos and sin times
    /// `attention_factor`.
    LongRope {
        short_factor: Vec<f32>,
        long_factor: Vec<f32>,
        attention_factor: f32,
        original_max_position_embeddings: usize,
    },
}

/// A config's rotary embedding, resolved.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Rope {
    pub theta: f64,
    /// Rotated dims of each head (`partial_rotary_factor` of `head_dim`).
    pub dim: usize,
    pub scaling: RopeScaling,
    /// M-RoPE's frequencies per section (temporal, height, width).
    pub mrope_section: Option<[usize; 3]>,
}

impl RawRope {
    /// The rotary embedding of heads of `head_dim` in a model of
    /// `max_positions` positions (llama3's and LongRoPE's original length
    /// when the config does not give it).
    pub fn resolve(
        &self,
        beside: Beside,
        head_dim: usize,
        max_positions: usize,
        defaults: RopeDefaults,
    ) -> Result<Rope, String> {
        let theta = self
            .rope_theta
            .or(beside.rope_theta)
            .unwrap_or(defaults.theta);
        let partial = self
            .partial_rotary_factor
            .or(beside.partial_rotary_factor)
            .unwrap_or(1.0);
        let dim = (head_dim as f64 * partial) as usize;
        if dim == 0 || !dim.is_multiple_of(2) || dim > head_dim {
            return Err(format!(
                "partial_rotary_factor {partial} of head_dim {head_dim} gives {dim} rotary dims (must be even, 2..=head_dim)"
            ));
        }
        let kind = self
            .rope_type
            .clone()
            .or_else(|| self.kind.clone())
            .unwrap_or_else(|| "default".into());
        let need =
            |v: Option<f64>, key: &str| v.ok_or_else(|| format!("rope `{kind}` needs `{key}`"));
        // The hub's `mrope` is transformers' `default` with a section; older
        // Phi-3 configs spell LongRoPE `su`, or `yarn` with its factors.
        let longrope = matches!(kind.as_str(), "longrope" | "su")
            || (kind == "yarn" && self.short_factor.is_some() && self.long_factor.is_some());
        let scaling = match kind.as_str() {
            "default" | "mrope" => RopeScaling::Default,
            _ if longrope => self.longrope(beside, dim, max_positions)?,
            "linear" => RopeScaling::Linear {
                factor: need(self.factor, "factor")? as f32,
            },
            "llama3" => RopeScaling::Llama3 {
                factor: need(self.factor, "factor")? as f32,
                low_freq_factor: need(self.low_freq_factor, "low_freq_factor")? as f32,
                high_freq_factor: need(self.high_freq_factor, "high_freq_factor")? as f32,
                original_max_position_embeddings: self
                    .original_max_position_embeddings
                    .unwrap_or(max_positions as f64)
                    as f32,
            },
            other => {
                return Err(format!(
                    "rope type `{other}` is not implemented (default, linear, llama3, longrope, mrope)"
                ));
            }
        };
        let section = self
            .mrope_section
            .clone()
            .or_else(|| defaults.mrope_section.map(Vec::from));
        if section.is_none() && kind == "mrope" {
            return Err("rope `mrope` needs `mrope_section`".into());
        }
        let mrope_section = section
            .map(|s| mrope_section(&s, dim, &scaling))
            .transpose()?;
        Ok(Rope {
            theta,
            dim,
            scaling,
            mrope_section,
        })
    }

    fn longrope(
        &self,
        beside: Beside,
        dim: usize,
        max_positions: usize,
    ) -> Result<RopeScaling, String> {
        let factors = |f: &Option<Vec<f64>>, key: &str| {
            let f = f
                .as_ref()
                .ok_or_else(|| format!("rope `longrope` needs `{key}`"))?;
            if f.len() != dim / 2 {
                return Err(format!(
                    "LongRoPE factors have {} entries; {dim} rotary dims need {}",
                    f.len(),
                    dim / 2
                ));
            }
            Ok(f.iter().map(|&x| x as f32).collect())
        };
        let original = beside
            .original_max_position_embeddings
            .or(self.original_max_position_embeddings.map(|o| o as usize))
            .unwrap_or(max_positions);
        let factor = self
            .factor
            .unwrap_or(max_positions as f64 / original as f64);
        let attention_factor = self.attention_factor.unwrap_or_else(|| {
            if factor <= 1.0 {
                1.0
            } else {
                (1.0 + factor.ln() / (original as f64).ln()).sqrt()
            }
        });
        Ok(RopeScaling::LongRope {
            short_factor: factors(&self.short_factor, "short_factor")?,
            long_factor: factors(&self.long_factor, "long_factor")?,
            attention_factor: attention_factor as f32,
            original_max_position_embeddings: original,
        })
    }
}

/// `section` checked: three sections of the `dim / 2` frequencies, over
/// unscaled ones (the only M-RoPE the Qwen-VL models use).
fn mrope_section(
    section: &[usize],
    dim: usize,
    scaling: &RopeScaling,
) -> Result<[usize; 3], String> {
    let split: [usize; 3] = section
        .try_into()
        .map_err(|_| format!("mrope_section {section:?} must have 3 entries"))?;
    if split.iter().sum::<usize>() != dim / 2 {
        return Err(format!(
            "mrope_section {section:?} must sum to head_dim / 2 = {}",
            dim / 2
        ));
    }
    if *scaling != RopeScaling::Default {
        return Err(format!("M-RoPE with {scaling:?} is not implemented"));
    }
    Ok(split)
}

/// The frequencies by sequence length: LongRoPE's two sets, or the one of
/// the other scalings.
pub(crate) fn by_length(theta: f64, dim: usize, scaling: &RopeScaling) -> LengthRope {
    let short = frequencies(theta, dim, scaling);
    match scaling {
        RopeScaling::LongRope {
            long_factor,
            attention_factor,
            original_max_position_embeddings,
            ..
        } => LengthRope {
            short,
            long: Some(factored_frequencies(theta, dim, long_factor)),
            scale: *attention_factor,
            original_max_position_embeddings: *original_max_position_embeddings,
        },
        _ => LengthRope {
            short,
            long: None,
            scale: 1.0,
            original_max_position_embeddings: usize::MAX,
        },
    }
}

/// `1 / (factor_i * theta^(2i / dim))`, LongRoPE's `ext_factors` applied.
fn factored_frequencies(theta: f64, dim: usize, factors: &[f32]) -> Vec<f32> {
    factors
        .iter()
        .enumerate()
        .map(|(i, f)| 1.0 / (f * (theta as f32).powf((2 * i) as f32 / dim as f32)))
        .collect()
}

/// The frequencies of every position (`dim / 2`), as
/// `_compute_{default,linear_scaling,llama3}_rope_parameters` compute them;
/// LongRoPE's below its switch, without its attention factor ([`by_length`]
/// has both).
pub(crate) fn frequencies(theta: f64, dim: usize, scaling: &RopeScaling) -> Vec<f32> {
    let inv = inverse_frequencies(theta, dim);
    match *scaling {
        RopeScaling::Default => inv,
        RopeScaling::LongRope {
            ref short_factor, ..
        } => factored_frequencies(theta, dim, short_factor),
        RopeScaling::Linear { factor } => inv.into_iter().map(|f| f / factor).collect(),
        RopeScaling::Llama3 {
            factor,
            low_freq_factor: low,
            high_freq_factor: high,
            original_max_position_embeddings: old,
        } => {
            let (low_wavelen, high_wavelen) = (old / low, old / high);
            inv.into_iter()
                .map(|f| {
                    let wavelen = (2.0 * std::f64::consts::PI) as f32 / f;
                    if wavelen < high_wavelen {
                        f
                    } else if wavelen > low_wavelen {
                        f / factor
                    } else {
                        let smooth = (old / wavelen - low) / (high - low);
                        (1.0 - smooth) * f / factor + smooth * f
                    }
                })
                .collect()
        }
    }
}

/// Rotary frequencies picked by the sequence's length (LongRoPE's short
/// and long sets; one set otherwise), cos and sin times `scale`.
#[derive(Debug, Clone, PartialEq)]
pub struct LengthRope {
    /// `dim / 2` frequencies below the switch (or always, without LongRoPE).
    short: Vec<f32>,
    /// LongRoPE's frequencies above `original_max_position_embeddings`.
    long: Option<Vec<f32>>,
    /// Multiplies cos and sin (LongRoPE's attention factor; 1 otherwise).
    pub scale: f32,
    pub original_max_position_embeddings: usize,
}

impl LengthRope {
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

/// `get_rope_index` for one sequence: `(t, h, w)` positions of every token
/// (text tokens count up; each run of image tokens is the image's merged
/// grid offset by the position before it, and text after it resumes at that
/// offset plus the grid's longer side), and the next free position.
pub(crate) fn mrope_positions(
    ids: &[u32],
    image_token_id: u32,
    grids: &[(usize, usize)],
) -> crate::models::Result<(Vec<[u32; 3]>, u32)> {
    let mut out = Vec::with_capacity(ids.len());
    let mut grids = grids.iter();
    let mut current = 0u32;
    let mut i = 0;
    while i < ids.len() {
        if ids[i] != image_token_id {
            out.push([current; 3]);
            current += 1;
            i += 1;
            continue;
        }
        let run = ids[i..]
            .iter()
            .take_while(|&&t| t == image_token_id)
            .count();
        let &(gh, gw) = grids
            .next()
            .ok_or_else(|| ModelError::InvalidInput("more image-token runs than images".into()))?;
        if gh * gw != run {
            return Err(ModelError::InvalidInput(format!(
                "{run} image tokens for a {gh}x{gw} merged grid"
            )));
        }
        for y in 0..gh {
            for x in 0..gw {
                out.push([current, current + y as u32, current + x as u32]);
            }
        }
        current += gh.max(gw) as u32;
        i += run;
    }
    if grids.next().is_some() {
        return Err(ModelError::InvalidInput(
            "fewer image-token runs than images".into(),
        ));
    }
    Ok((out, current))
}

/// M-RoPE's angles `[B, T, rot/2]` of `positions` (row-major `B x T`, each
/// `(t, h, w)`): frequency `f` turns by the temporal position below
/// `section[0]`, the height's below `section[0] + section[1]`, the width's
/// above (transformers' `apply_multimodal_rotary_pos_emb`, whose split of
/// both halves of `rotate_half` picks the same axis for `f` and `f + rot/2`).
pub(crate) fn mrope_angles(
    inv_freq: &[f32],
    section: [usize; 3],
    positions: &[[u32; 3]],
    b: usize,
    t: usize,
    device: &Device,
) -> candle_core::Result<RopeAngles> {
    let [st, sh, _] = section;
    let mut angles = Vec::with_capacity(positions.len() * inv_freq.len());
    for p in positions {
        for (f, inv) in inv_freq.iter().enumerate() {
            let axis = if f < st {
                0
            } else if f < st + sh {
                1
            } else {
                2
            };
            angles.push(p[axis] as f32 * inv);
        }
    }
    RopeAngles::from_angles(&angles, b, t, device)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(rope: serde_json::Value) -> RawRope {
        serde_json::from_value(rope).unwrap()
    }

    fn resolve(rope: serde_json::Value, beside: Beside) -> Result<Rope, String> {
        parse(rope).resolve(beside, 16, 400, RopeDefaults::PLAIN)
    }

    #[test]
    fn both_spellings_of_the_kind_and_theta() {
        let v5 = resolve(
            serde_json::json!({"rope_type": "linear", "factor": 2.0, "rope_theta": 5.0}),
            Beside::default(),
        )
        .unwrap();
        let hub = resolve(
            serde_json::json!({"type": "linear", "factor": 2.0}),
            Beside {
                rope_theta: Some(5.0),
                ..Beside::default()
            },
        )
        .unwrap();
        assert_eq!(v5, hub);
        assert_eq!(v5.scaling, RopeScaling::Linear { factor: 2.0 });
        assert_eq!(
            frequencies(v5.theta, v5.dim, &v5.scaling)[1],
            inverse_frequencies(5.0, 16)[1] / 2.0
        );
        let plain = resolve(serde_json::json!({}), Beside::default()).unwrap();
        assert_eq!((plain.theta, plain.dim), (10000.0, 16));
        assert_eq!(plain.scaling, RopeScaling::Default);
    }

    #[test]
    fn each_variant_names_what_it_lacks() {
        for (rope, key) in [
            (serde_json::json!({"type": "linear"}), "factor"),
            (
                serde_json::json!({"rope_type": "llama3", "factor": 8.0}),
                "low_freq_factor",
            ),
            (
                serde_json::json!({"type": "longrope", "long_factor": [1.0, 1.0, 1.0, 1.0]}),
                "short_factor",
            ),
            (serde_json::json!({"type": "mrope"}), "mrope_section"),
            (
                serde_json::json!({"type": "dynamic", "factor": 2.0}),
                "dynamic",
            ),
            (
                serde_json::json!({"rope_type": "yarn", "factor": 4.0}),
                "yarn",
            ),
        ] {
            let e = resolve(rope.clone(), Beside::default()).unwrap_err();
            assert!(e.contains(key), "{rope}: {e}");
        }
    }

    #[test]
    fn llama3_takes_the_model_length_as_its_original() {
        let r = resolve(
            serde_json::json!({"rope_type": "llama3", "factor": 8.0, "low_freq_factor": 1.0, "high_freq_factor": 4.0}),
            Beside::default(),
        )
        .unwrap();
        assert!(matches!(
            r.scaling,
            RopeScaling::Llama3 { original_max_position_embeddings, .. } if original_max_position_embeddings == 400.0
        ));
    }

    #[test]
    fn llama3_scaling_keeps_high_divides_low_and_blends_the_middle() {
        let scaling = RopeScaling::Llama3 {
            factor: 8.0,
            low_freq_factor: 1.0,
            high_freq_factor: 4.0,
            original_max_position_embeddings: 64.0,
        };
        let plain = inverse_frequencies(500000.0, 16);
        let f = frequencies(500000.0, 16, &scaling);
        // Wavelengths 6.3 (< 16: kept), 32.5 (blended), 168+ (> 64: / 8).
        assert_eq!(f[0], plain[0]);
        assert!(f[1] < plain[1] && f[1] > plain[1] / 8.0);
        for i in 2..8 {
            assert!((f[i] - plain[i] / 8.0).abs() <= f32::EPSILON * plain[i]);
        }
    }

    #[test]
    fn longrope_switches_on_length_and_scales() {
        let beside = Beside {
            partial_rotary_factor: Some(0.5),
            original_max_position_embeddings: Some(100),
            ..Beside::default()
        };
        let hub = serde_json::json!({"type": "longrope", "short_factor": [1.0, 1.0, 1.0, 1.0],
            "long_factor": [2.0, 2.0, 2.0, 2.0], "original_max_position_embeddings": 300});
        let r = resolve(hub.clone(), beside).unwrap();
        assert_eq!(r.dim, 8);
        let rope = by_length(r.theta, r.dim, &r.scaling);
        assert_eq!(rope.frequencies(100).len(), 4);
        assert_eq!(rope.frequencies(100)[0], 1.0);
        assert_eq!(rope.frequencies(101)[0], 0.5);
        let want = (1.0 + 4f64.ln() / 100f64.ln()).sqrt() as f32;
        assert!((rope.scale - want).abs() < 1e-7);
        assert!(rope.crosses_switch(90, 101) && !rope.crosses_switch(101, 120));
        // Phi-3's old `su` and `yarn` spellings, and the factors' length.
        let mut su = hub.clone();
        su["type"] = "su".into();
        assert_eq!(resolve(su, beside).unwrap(), r);
        let mut yarn = hub.clone();
        yarn["type"] = "yarn".into();
        assert_eq!(resolve(yarn, beside).unwrap(), r);
        let e = resolve(hub, Beside::default()).unwrap_err();
        assert!(e.contains("entries"), "{e}");
        let odd = Beside {
            partial_rotary_factor: Some(0.3125),
            ..Beside::default()
        };
        assert!(
            resolve(serde_json::json!({}), odd)
                .unwrap_err()
                .contains("rotary dims")
        );
        // Without LongRoPE: one set, unscaled, never switching.
        let plain = by_length(10000.0, 16, &RopeScaling::Default);
        assert_eq!(
            plain.frequencies(usize::MAX),
            inverse_frequencies(10000.0, 16)
        );
        assert!(!plain.crosses_switch(0, usize::MAX) && plain.scale == 1.0);
    }

    #[test]
    fn mrope_sections_split_the_frequencies() {
        let qwen = RopeDefaults {
            theta: 1e6,
            mrope_section: Some([2, 3, 3]),
        };
        let hub = parse(serde_json::json!({"type": "mrope", "mrope_section": [2, 3, 3]}))
            .resolve(Beside::default(), 16, 400, RopeDefaults::PLAIN)
            .unwrap();
        let v5 = parse(serde_json::json!({"rope_type": "default"}))
            .resolve(Beside::default(), 16, 400, qwen)
            .unwrap();
        assert_eq!(hub.mrope_section, Some([2, 3, 3]));
        assert_eq!((hub.scaling, v5.theta), (RopeScaling::Default, 1e6));
        assert_eq!(v5.mrope_section, hub.mrope_section);
        for (rope, want) in [
            (
                serde_json::json!({"mrope_section": [2, 3, 4]}),
                "sum to head_dim / 2 = 8",
            ),
            (serde_json::json!({"mrope_section": [4, 4]}), "3 entries"),
            (
                serde_json::json!({"type": "linear", "factor": 2.0, "mrope_section": [2, 3, 3]}),
                "M-RoPE with Linear",
            ),
        ] {
            let e = resolve(rope, Beside::default()).unwrap_err();
            assert!(e.contains(want), "{e}");
        }
    }

    #[test]
    fn positions_follow_get_rope_index() {
        // 2 text tokens, a 2x3 merged image, 2 text tokens.
        let ids = [5, 6, 9, 9, 9, 9, 9, 9, 7, 8];
        let (pos, next) = mrope_positions(&ids, 9, &[(2, 3)]).unwrap();
        assert_eq!(pos[0], [0, 0, 0]);
        assert_eq!(pos[2], [2, 2, 2]);
        assert_eq!(pos[5], [2, 3, 2]);
        assert_eq!(pos[7], [2, 3, 4]);
        // Text resumes at 2 + max(2, 3).
        assert_eq!(pos[8], [5, 5, 5]);
        assert_eq!(next, 7);
        assert!(mrope_positions(&ids, 9, &[(2, 2)]).is_err());
        assert!(mrope_positions(&ids, 9, &[]).is_err());
    }
}
