//! From a vision tower's hidden states to decoder features: which states are
//! read ([`FeatureSelect`]) and the connectors that map them to the text
//! width ([`MlpProjector`], [`ShuffleProjector`]) or shrink the patch grid
//! first ([`pixel_shuffle`], [`avg_pool`]).

use candle_core::{D, Module, Tensor};
use candle_nn::{LayerNorm, Linear, VarBuilder};

use super::ComposedConfig;
use crate::models::{Activation, ModelError, Result, Taps};

/// `vision_feature_layer` and `vision_feature_select_strategy`: the tower's
/// hidden states whose features are concatenated, and whether the class
/// token is dropped.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureSelect {
    layers: Vec<usize>,
    drop_cls: bool,
}

impl FeatureSelect {
    pub fn new(config: &ComposedConfig) -> Self {
        Self {
            layers: config.feature_layers.clone(),
            drop_cls: config.drop_cls,
        }
    }

    /// The tower's hidden states to compute.
    pub fn taps(&self) -> Taps {
        Taps::new(self.layers.iter().copied())
    }

    /// The selected features `[N, tokens, layers * C]` of `states`, the
    /// tower's output for [`FeatureSelect::taps`].
    pub fn select(&self, states: &[Tensor]) -> Result<Tensor> {
        let taps = self.taps();
        let picked = self
            .layers
            .iter()
            .map(|l| {
                let at = taps.indices().binary_search(l).map_err(|_| {
                    ModelError::InvalidInput(format!("vision hidden state {l} was not computed"))
                })?;
                states.get(at).cloned().ok_or_else(|| {
                    ModelError::InvalidInput(format!("vision hidden state {l} was not computed"))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let selected = Tensor::cat(&picked, D::Minus1)?;
        if self.drop_cls {
            let t = selected.dim(1)?;
            return Ok(selected.narrow(1, 1, t - 1)?);
        }
        Ok(selected)
    }
}

/// LLaVA's `linear_2(act(linear_1(x)))`.
pub struct MlpProjector {
    linear_1: Linear,
    act: Activation,
    linear_2: Linear,
}

impl MlpProjector {
    /// `input` features to the text width `d`, biased as
    /// `multimodal_projector_bias` says.
    pub fn load(
        config: &ComposedConfig,
        input: usize,
        d: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let linear = |i, o, vb| {
            if config.projector_bias {
                candle_nn::linear(i, o, vb)
            } else {
                candle_nn::linear_no_bias(i, o, vb)
            }
        };
        Ok(Self {
            linear_1: linear(input, d, vb.pp("linear_1"))?,
            act: config.projector_act,
            linear_2: linear(d, d, vb.pp("linear_2"))?,
        })
    }

    /// From its two layers, for a connector whose inner width is not the
    /// text width (Moondream's `proj_mlp`).
    pub fn from_linears(linear_1: Linear, act: Activation, linear_2: Linear) -> Self {
        Self {
            linear_1,
            act,
            linear_2,
        }
    }

    /// Parameters of a projector from `input` features to `d`.
    pub fn parameter_count(config: &ComposedConfig, input: usize, d: usize) -> usize {
        input * d + d * d + if config.projector_bias { 2 * d } else { 0 }
    }
}

impl Module for MlpProjector {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.linear_2
            .forward(&self.act.forward(&self.linear_1.forward(x)?)?)
    }
}

/// Aya-Vision's connector (`AyaVisionMultiModalProjector`): each
/// `factor x factor` block of a tile's patch features concatenated
/// ([`pixel_shuffle`]), LayerNorm, `linear_1` to `intermediate` features
/// split into value and gate halves (SwiGLU), `linear_2`.
pub struct ShuffleProjector {
    factor: usize,
    layernorm: LayerNorm,
    linear_1: Linear,
    linear_2: Linear,
}

/// The sizes of a [`ShuffleProjector`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShuffleDims {
    pub factor: usize,
    /// `alignment_intermediate_size` (the text width when absent).
    pub intermediate: usize,
    /// `adapter_layer_norm_eps`.
    pub eps: f64,
}

impl ShuffleDims {
    /// Parameters from `input` features per patch to `d`.
    pub fn parameter_count(&self, input: usize, d: usize) -> usize {
        let f = input * self.factor * self.factor;
        2 * f + f * self.intermediate + self.intermediate + self.intermediate / 2 * d + d
    }
}

impl ShuffleProjector {
    pub fn load(
        dims: ShuffleDims,
        input: usize,
        d: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let f = input * dims.factor * dims.factor;
        Ok(Self {
            factor: dims.factor,
            layernorm: candle_nn::layer_norm(f, dims.eps, vb.pp("layernorm"))?,
            linear_1: candle_nn::linear(f, dims.intermediate, vb.pp("linear_1"))?,
            linear_2: candle_nn::linear(dims.intermediate / 2, d, vb.pp("linear_2"))?,
        })
    }
}

impl Module for ShuffleProjector {
    /// `x` `[N, g*g, C]`: a square grid of patch features per tile.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = pixel_shuffle(x, self.factor)?;
        let h = self.linear_1.forward(&self.layernorm.forward(&x)?)?;
        let half = h.dim(D::Minus1)? / 2;
        let value = h.narrow(D::Minus1, 0, half)?;
        let gate = h.narrow(D::Minus1, half, half)?;
        self.linear_2
            .forward(&(candle_nn::ops::silu(&gate)? * value)?)
    }
}

/// `AyaVisionMultiModalProjector.pixel_shuffle`, flattened: `x`
/// `[N, g*g, C]` (patches row-major) to `[N, (g/f)^2, f*f*C]`, the features
/// of each `f x f` block of patches side by side — row offset major, then
/// column offset, then channel — and the blocks row-major.
pub fn pixel_shuffle(x: &Tensor, f: usize) -> candle_core::Result<Tensor> {
    let (n, s, c) = x.dims3()?;
    let g = (s as f64).sqrt() as usize;
    if g * g != s || f == 0 || !g.is_multiple_of(f) {
        candle_core::bail!("{s} features are no square grid divisible by {f}");
    }
    let b = g / f;
    x.reshape((n, g, b, f * c))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((n, b, b, f * f * c))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((n, b * b, f * f * c))
}

/// `k x k` average pooling of a patch grid: `x` `[N, g, g, C]` to
/// `[N, g/k, g/k, C]` (`g` a multiple of `k`), as `nn.AvgPool2d(k)` over
/// the grid.
pub fn avg_pool(x: &Tensor, k: usize) -> candle_core::Result<Tensor> {
    let (n, h, w, c) = x.dims4()?;
    if k == 0 || !h.is_multiple_of(k) || !w.is_multiple_of(k) {
        candle_core::bail!("a {h}x{w} grid does not pool by {k}");
    }
    (x.reshape((n, h / k, k, w / k, k, c))?.sum(4)?.sum(2)? / (k * k) as f64)?.contiguous()
}

#[cfg(test)]
mod tests {
    use candle_core::Device;

    use super::*;

    #[test]
    fn pixel_shuffle_puts_each_block_side_by_side() {
        // A 4x4 grid of one channel holding its index, shuffled by 2.
        let x = Tensor::arange(0f32, 16.0, &Device::Cpu)
            .unwrap()
            .reshape((1, 16, 1))
            .unwrap();
        let y = pixel_shuffle(&x, 2).unwrap();
        assert_eq!(y.dims(), [1, 4, 4]);
        let rows = y.squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(rows[0], [0.0, 1.0, 4.0, 5.0]);
        assert_eq!(rows[1], [2.0, 3.0, 6.0, 7.0]);
        assert_eq!(rows[3], [10.0, 11.0, 14.0, 15.0]);
        assert!(pixel_shuffle(&x, 3).is_err());
        assert!(pixel_shuffle(&x, 0).is_err());
    }

    #[test]
    fn avg_pool_averages_each_block() {
        let x = Tensor::arange(0f32, 16.0, &Device::Cpu)
            .unwrap()
            .reshape((1, 4, 4, 1))
            .unwrap();
        let y = avg_pool(&x, 2).unwrap();
        assert_eq!(y.dims(), [1, 2, 2, 1]);
        let v = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v, [2.5, 4.5, 10.5, 12.5]);
        assert!(avg_pool(&x, 3).is_err());
    }
}
