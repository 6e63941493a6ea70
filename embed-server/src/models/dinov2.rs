//! DINOv2 (`model_type` `dinov2`), as `transformers.models.dinov2`.
//!
//! Patch conv + class token + position embeddings (hidden state 0), then
//! pre-norm layers whose attention and MLP branches are each scaled by a
//! learned layer scale before the residual. The final `layernorm` acts on
//! `last_hidden_state` only and is not part of the hidden states.
//!
//! The position embeddings are trained on the `image_size` grid (518 / 14 =
//! 37x37 for the hub checkpoints) while the image processor crops to 224
//! (16x16): as transformers does, they are resized with PyTorch's bicubic
//! `interpolate(size=(h, w), mode="bicubic", align_corners=False)` in `f32`
//! unless the grids match and the image is square. Inputs always have the
//! processor's size, so this is done once, at load.
//!
//! Tensor names are those of the hub checkpoints (and of transformers 5's
//! `save_pretrained`): `attention.attention.{query,key,value}`,
//! `attention.output.dense`, `layer_scale{1,2}.lambda1`, `mlp.fc{1,2}` or, for
//! the SwiGLU variant, `mlp.weights_in` / `mlp.weights_out`.
//!
//! Not candle-transformers' `dinov2`: it reads the original repository's
//! weight names (`blocks.N.attn.qkv`), not the hub checkpoints', and has no
//! SwiGLU variant.

use std::path::Path;

use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{LayerNorm, VarBuilder};
use serde::Deserialize;

use super::Activation;
use super::layers::{Attention, Linear, PatchEmbed};
use super::towers::{Model, Towers};
use super::{
    ModelError, ModelInfo, Result, Taps, load_processor, load_weights, parse_config, run_tapped,
};
use crate::preprocess::ProcessorKind;
use crate::preprocess::torch_resize::bicubic_matrix;

/// An `int` or an `[h, w]` pair, as transformers allows for sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(untagged)]
pub enum IntOrPair {
    Int(usize),
    Pair([usize; 2]),
}

impl IntOrPair {
    /// `(height, width)`.
    pub fn pair(self) -> (usize, usize) {
        match self {
            Self::Int(n) => (n, n),
            Self::Pair([h, w]) => (h, w),
        }
    }
}

/// `Dinov2Config`, with transformers' defaults.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct Dinov2Config {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub head_dim: Option<usize>,
    pub mlp_ratio: f64,
    pub hidden_act: Activation,
    pub layer_norm_eps: f64,
    pub image_size: IntOrPair,
    pub patch_size: IntOrPair,
    pub num_channels: usize,
    pub qkv_bias: bool,
    pub use_swiglu_ffn: bool,
}

impl Default for Dinov2Config {
    fn default() -> Self {
        Self {
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            head_dim: None,
            mlp_ratio: 4.0,
            hidden_act: Activation::Gelu,
            layer_norm_eps: 1e-6,
            image_size: IntOrPair::Int(224),
            patch_size: IntOrPair::Int(14),
            num_channels: 3,
            qkv_bias: true,
            use_swiglu_ffn: false,
        }
    }
}

impl Dinov2Config {
    /// `int(hidden_size * mlp_ratio)`, the MLP width.
    fn mlp_hidden(&self) -> usize {
        (self.hidden_size as f64 * self.mlp_ratio) as usize
    }

    /// SwiGLU keeps two thirds of the MLP width, rounded up to a multiple of 8.
    fn swiglu_hidden(&self) -> usize {
        ((self.mlp_hidden() as f64 * 2.0 / 3.0) as usize).div_ceil(8) * 8
    }
}

enum Mlp {
    Gelu {
        fc1: Linear,
        fc2: Linear,
        act: Activation,
    },
    SwiGlu {
        weights_in: Linear,
        weights_out: Linear,
        hidden: usize,
    },
}

impl Mlp {
    fn load(vb: VarBuilder, c: &Dinov2Config) -> candle_core::Result<Self> {
        let d = c.hidden_size;
        Ok(if c.use_swiglu_ffn {
            let hidden = c.swiglu_hidden();
            Self::SwiGlu {
                weights_in: candle_nn::linear(d, 2 * hidden, vb.pp("weights_in"))?.into(),
                weights_out: candle_nn::linear(hidden, d, vb.pp("weights_out"))?.into(),
                hidden,
            }
        } else {
            let hidden = c.mlp_hidden();
            Self::Gelu {
                fc1: candle_nn::linear(d, hidden, vb.pp("fc1"))?.into(),
                fc2: candle_nn::linear(hidden, d, vb.pp("fc2"))?.into(),
                act: c.hidden_act,
            }
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Self::Gelu { fc1, fc2, act } => fc2.forward(&act.forward(&fc1.forward(x)?)?),
            Self::SwiGlu {
                weights_in,
                weights_out,
                hidden,
            } => {
                let h = weights_in.forward(x)?;
                let gate = h.narrow(D::Minus1, 0, *hidden)?;
                let up = h.narrow(D::Minus1, *hidden, *hidden)?;
                weights_out.forward(&(gate.silu()? * up)?)
            }
        }
    }
}

struct Layer {
    norm1: LayerNorm,
    attention: Attention,
    lambda1: Tensor,
    norm2: LayerNorm,
    mlp: Mlp,
    lambda2: Tensor,
}

impl Layer {
    fn load(vb: VarBuilder, c: &Dinov2Config) -> candle_core::Result<Self> {
        let d = c.hidden_size;
        let heads = c.num_attention_heads;
        let head_dim = match c.head_dim {
            Some(h) => h,
            None if heads > 0 && d.is_multiple_of(heads) => d / heads,
            None => candle_core::bail!(
                "hidden_size {d} is not a multiple of num_attention_heads {heads}"
            ),
        };
        let inner = heads * head_dim;
        let attn = vb.pp("attention.attention");
        let proj = |name: &str| candle_nn::linear_b(d, inner, c.qkv_bias, attn.pp(name));
        let attention = Attention::new(
            proj("query")?,
            proj("key")?,
            proj("value")?,
            candle_nn::linear(inner, d, vb.pp("attention.output.dense"))?,
            heads,
            head_dim,
        )?;
        Ok(Self {
            norm1: candle_nn::layer_norm(d, c.layer_norm_eps, vb.pp("norm1"))?,
            attention,
            lambda1: vb.get(d, "layer_scale1.lambda1")?,
            norm2: candle_nn::layer_norm(d, c.layer_norm_eps, vb.pp("norm2"))?,
            mlp: Mlp::load(vb.pp("mlp"), c)?,
            lambda2: vb.get(d, "layer_scale2.lambda1")?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.attention.forward(&self.norm1.forward(x)?, None)?;
        let x = (h.broadcast_mul(&self.lambda1)? + x)?;
        let h = self.mlp.forward(&self.norm2.forward(&x)?)?;
        h.broadcast_mul(&self.lambda2)? + x
    }
}

/// transformers' `Dinov2Embeddings.interpolate_pos_encoding` for an image of
/// `pixels` `(height, width)` cut into a `grid` of patches: `[1, 1 + gh·gw, D]`.
fn interpolate_positions(
    position_embeddings: &Tensor,
    grid: (usize, usize),
    pixels: (usize, usize),
) -> candle_core::Result<Tensor> {
    let (_, n, d) = position_embeddings.dims3()?;
    let num_positions = n - 1;
    let (gh, gw) = grid;
    if gh * gw == num_positions && pixels.0 == pixels.1 {
        return Ok(position_embeddings.clone());
    }
    let side = (num_positions as f64).sqrt() as usize;
    if side * side != num_positions {
        candle_core::bail!("{num_positions} position embeddings do not form a square grid");
    }
    let dtype = position_embeddings.dtype();
    let dev = position_embeddings.device();
    let class_pos = position_embeddings.narrow(1, 0, 1)?;
    let patch_pos = position_embeddings
        .narrow(1, 1, num_positions)?
        .to_dtype(DType::F32)?
        .reshape((side, side, d))?;
    let wx = Tensor::from_vec(bicubic_matrix(side, gw), (gw, side), dev)?;
    let wy = Tensor::from_vec(bicubic_matrix(side, gh), (gh, side), dev)?;
    // Along the width first (PyTorch's inner loop), then the height.
    let rows = wx.broadcast_matmul(&patch_pos)?;
    let resized = wy
        .matmul(&rows.reshape((side, gw * d))?)?
        .reshape((1, gh * gw, d))?
        .to_dtype(dtype)?;
    Tensor::cat(&[&class_pos, &resized], 1)
}

/// A loaded DINOv2 backbone.
pub type Dinov2 = Model<Backbone>;

/// The DINOv2 encoder.
pub struct Backbone {
    patch_embeddings: PatchEmbed,
    cls_token: Tensor,
    /// Already resized to the processor's output grid.
    position_embeddings: Tensor,
    layers: Vec<Layer>,
}

impl Dinov2 {
    pub fn load(
        dir: &Path,
        config: &serde_json::Value,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        let config_path = dir.join("config.json");
        let c: Dinov2Config = parse_config(config.clone(), &config_path)?;
        let (img_h, img_w) = c.image_size.pair();
        let (ph, pw) = c.patch_size.pair();
        if ph == 0 || pw == 0 {
            return Err(ModelError::Config {
                path: config_path,
                message: "patch_size must be positive".into(),
            });
        }
        let (processor, image_size) = load_processor(dir, ProcessorKind::Bit)?;
        let grid = (image_size.height / ph, image_size.width / pw);
        if grid.0 == 0 || grid.1 == 0 {
            return Err(ModelError::Config {
                path: config_path,
                message: format!(
                    "{}x{} images hold no {ph}x{pw} patch",
                    image_size.height, image_size.width
                ),
            });
        }

        let vb = load_weights(dir, device, dtype)?;
        let d = c.hidden_size;
        let emb = vb.pp("embeddings");
        let num_positions = (img_h / ph) * (img_w / pw) + 1;
        let position_embeddings = interpolate_positions(
            &emb.get((1, num_positions, d), "position_embeddings")?,
            grid,
            (image_size.height, image_size.width),
        )?;
        let layers = (0..c.num_hidden_layers)
            .map(|i| Layer::load(vb.pp("encoder.layer").pp(i), &c))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let info = ModelInfo {
            model_type: "dinov2".into(),
            hidden_size: d,
            num_hidden_states: c.num_hidden_layers + 1,
            image_size,
            num_image_tokens: grid.0 * grid.1 + 1,
            has_text_tower: false,
            text: None,
            promptable: false,
            text_only: false,
            can_generate: false,
            otter: None,
            lora: None,
        };
        let towers = Backbone {
            patch_embeddings: PatchEmbed::load(
                emb.pp("patch_embeddings.projection"),
                c.num_channels,
                d,
                (ph, pw),
                true,
            )?,
            cls_token: emb.get((1, 1, d), "cls_token")?,
            position_embeddings,
            layers,
        };
        Ok(Self {
            info,
            processor,
            towers,
            device: device.clone(),
            dtype,
        })
    }
}

impl Towers for Backbone {
    fn vision(&self, px: &Tensor, taps: &Taps) -> candle_core::Result<Vec<Tensor>> {
        let patches = self.patch_embeddings.forward(px)?;
        let (b, _, d) = patches.dims3()?;
        let cls = self.cls_token.broadcast_as((b, 1, d))?;
        let x = Tensor::cat(&[&cls, &patches], 1)?.broadcast_add(&self.position_embeddings)?;
        run_tapped(&self.layers, x, taps, |layer, x| layer.forward(x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_and_mlp_widths() {
        let c: Dinov2Config = serde_json::from_str(
            r#"{"hidden_size": 32, "patch_size": [8, 8], "use_swiglu_ffn": true}"#,
        )
        .unwrap();
        assert_eq!(c.patch_size.pair(), (8, 8));
        assert_eq!(c.image_size, IntOrPair::Int(224));
        assert_eq!(c.mlp_hidden(), 128);
        assert_eq!(c.swiglu_hidden(), 88);
        // dinov2-giant: hidden 1536, mlp_ratio 4 -> 4096.
        let g: Dinov2Config =
            serde_json::from_str(r#"{"hidden_size": 1536, "use_swiglu_ffn": true}"#).unwrap();
        assert_eq!(g.swiglu_hidden(), 4096);
    }
}
