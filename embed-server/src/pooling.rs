//! From hidden states to one vector per item, written once for every family.
//!
//! `layer` indexes the `hidden_states` tuple exactly as transformers returns
//! it with `output_hidden_states=True` (0 = embeddings; negative counts from
//! the end). `reduce` is `mean` over the selected positions or `last` (the
//! last non-padding position); `normalize` L2-normalises the result.

use candle_core::{D, DType, Tensor};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// How positions are reduced to one vector: `mean` over them, or the `last`
/// non-padding one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Reduce {
    #[default]
    Mean,
    Last,
}

impl Reduce {
    /// Its name in requests.
    pub fn name(self) -> &'static str {
        match self {
            Self::Mean => "mean",
            Self::Last => "last",
        }
    }
}

/// Which positions are pooled: those of the `prompt` forward pass (image and
/// prompt tokens), those of a greedy answer (`generated`, generative models
/// only), or OTTER's text-aware visual features (`otter`: CLIP checkpoints
/// with both towers, items with an image and a prompt, the last layer; one
/// row per text token, averaged).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    #[default]
    Prompt,
    Generated,
    Otter,
}

impl Source {
    /// Its name in requests.
    pub fn name(self) -> &'static str {
        match self {
            Self::Prompt => "prompt",
            Self::Generated => "generated",
            Self::Otter => "otter",
        }
    }

    /// What its vectors are, and what serves it.
    pub fn describe(self) -> (&'static str, &'static str) {
        match self {
            Self::Prompt => ("the forward pass's positions", "any model"),
            Self::Generated => ("a greedy answer's positions", "a generative model"),
            Self::Otter => (
                "OTTER's text-aware features",
                "a CLIP checkpoint with both towers",
            ),
        }
    }

    /// Whether the positions come from the item's forward pass (not from a
    /// generation).
    pub fn is_forward(self) -> bool {
        self != Self::Generated
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PoolError {
    #[error("layer {layer} is out of range: this model has {count} hidden states (valid: 0..={max} or -{count}..=-1)", max = count - 1)]
    LayerOutOfRange { layer: i64, count: usize },
    #[error("an item has no positions to pool (empty attention mask)")]
    EmptyMask,
    #[error("tensor error while pooling: {0}")]
    Tensor(String),
}

impl From<candle_core::Error> for PoolError {
    fn from(e: candle_core::Error) -> Self {
        Self::Tensor(e.to_string())
    }
}

/// Resolves a possibly negative layer index against `count` hidden states.
pub fn layer_index(layer: i64, count: usize) -> Result<usize, PoolError> {
    let resolved = if layer < 0 {
        count as i64 + layer
    } else {
        layer
    };
    if count == 0 || resolved < 0 || resolved >= count as i64 {
        return Err(PoolError::LayerOutOfRange { layer, count });
    }
    Ok(resolved as usize)
}

/// Pools `hidden` [B, T, D] over the positions where `mask` [B, T] is 1.
pub fn pool(
    hidden: &Tensor,
    mask: &Tensor,
    reduce: Reduce,
    normalize: bool,
) -> Result<Tensor, PoolError> {
    let hidden = hidden.to_dtype(DType::F32)?;
    let mask = mask.to_dtype(DType::F32)?;
    let counts = mask.sum(D::Minus1)?; // [B]
    if counts.min(0)?.to_scalar::<f32>()? < 0.5 {
        return Err(PoolError::EmptyMask);
    }
    let pooled = match reduce {
        Reduce::Mean => {
            let weighted = hidden.broadcast_mul(&mask.unsqueeze(D::Minus1)?)?;
            weighted
                .sum(1)?
                .broadcast_div(&counts.unsqueeze(D::Minus1)?)?
        }
        Reduce::Last => {
            // Last position whose mask is 1: argmax of mask * (1..=T).
            let t = mask.dim(1)?;
            let ramp = Tensor::arange(1u32, t as u32 + 1, mask.device())?.to_dtype(DType::F32)?;
            let last = mask.broadcast_mul(&ramp.unsqueeze(0)?)?.argmax(D::Minus1)?; // [B]
            let d = hidden.dim(2)?;
            let index = last
                .unsqueeze(1)?
                .unsqueeze(2)?
                .broadcast_as((hidden.dim(0)?, 1, d))?
                .contiguous()?;
            hidden.gather(&index, 1)?.squeeze(1)?
        }
    };
    if normalize {
        let norm = pooled
            .sqr()?
            .sum_keepdim(D::Minus1)?
            .sqrt()?
            .clamp(1e-12, f32::MAX)?;
        Ok(pooled.broadcast_div(&norm)?)
    } else {
        Ok(pooled)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;

    #[test]
    fn names_are_the_request_spellings() {
        for source in [Source::Prompt, Source::Generated, Source::Otter] {
            assert_eq!(serde_json::to_value(source).unwrap(), source.name());
        }
        for reduce in [Reduce::Mean, Reduce::Last] {
            assert_eq!(serde_json::to_value(reduce).unwrap(), reduce.name());
        }
    }

    fn hidden() -> Tensor {
        // Two items, three positions, two dims: item 0 = [[1,2],[3,4],[5,6]].
        let v: Vec<f32> = (1..=12).map(|x| x as f32).collect();
        Tensor::from_vec(v, (2, 3, 2), &Device::Cpu).unwrap()
    }

    #[test]
    fn layer_indices_follow_transformers() {
        assert_eq!(layer_index(0, 13), Ok(0));
        assert_eq!(layer_index(-1, 13), Ok(12));
        assert_eq!(layer_index(-2, 13), Ok(11));
        let err = layer_index(13, 13).unwrap_err();
        assert!(err.to_string().contains("0..=12"), "{err}");
        assert!(layer_index(-14, 13).is_err());
    }

    #[test]
    fn mean_and_last_respect_padding() {
        let mask = Tensor::from_vec(vec![1u8, 1, 0, 1, 1, 1], (2, 3), &Device::Cpu).unwrap();
        let mean = pool(&hidden(), &mask, Reduce::Mean, false)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(mean, vec![vec![2.0, 3.0], vec![9.0, 10.0]]);
        let last = pool(&hidden(), &mask, Reduce::Last, false)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(last, vec![vec![3.0, 4.0], vec![11.0, 12.0]]);
    }

    #[test]
    fn normalize_gives_unit_vectors_and_empty_masks_are_refused() {
        let mask = Tensor::ones((2, 3), DType::U8, &Device::Cpu).unwrap();
        let v = pool(&hidden(), &mask, Reduce::Mean, true)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for row in v {
            let n: f32 = row.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-6);
        }
        let empty = Tensor::zeros((2, 3), DType::U8, &Device::Cpu).unwrap();
        assert_eq!(
            pool(&hidden(), &empty, Reduce::Mean, false).unwrap_err(),
            PoolError::EmptyMask
        );
    }
}
