//! Mllama's vision model (`MllamaVisionModel`): each tile's patches (a
//! bias-free convolution) plus the tanh-gated pre-tile embedding of the
//! image's aspect-ratio id, a class token per tile, the gated position
//! embedding (`(1 - tanh g)` × the patch positions + `tanh g` × the
//! per-aspect-ratio tile positions), `layernorm_pre`, each tile padded to a
//! multiple of 8 tokens, then the local transformer over all tiles jointly,
//! `layernorm_post`, the gated post-tile embedding and the global
//! transformer of tanh-gated layers. The padding is cut off again and the
//! chosen local layers' outputs are appended, interleaved per feature as
//! `torch.stack(dim=-1)` lays them out. Attention follows transformers'
//! mask rule: a pair is masked only when both tokens are invalid (a
//! padding tile, or a tile's padding tokens).
//!
//! The layers are pre-norm CLIP-style blocks ([`layers::Attention`], the
//! projections bias-free) under Mllama's names (`input_layernorm`,
//! `self_attn.{q,k,v,o}_proj`, `post_attention_layernorm`, `mlp.fc1/fc2`,
//! `gate_attn`/`gate_ffn` in the global ones), which
//! [`layers::EncoderLayer`]'s fixed names and ungated residuals do not fit.

use std::ops::Range;

use candle_core::{Module, Tensor};
use candle_nn::{LayerNorm, VarBuilder};

use super::config::MllamaVisionConfig;
use crate::models::Activation;
use crate::models::attention::{Mask, TileMask};
use crate::models::layers::{self, Linear, PatchEmbed};

/// One encoder layer; the global ones gate their branches.
struct VisionLayer {
    input_layernorm: LayerNorm,
    self_attn: layers::Attention,
    post_attention_layernorm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    act: Activation,
    /// `tanh(gate_attn)`, `tanh(gate_ffn)`.
    gates: Option<(Tensor, Tensor)>,
}

impl VisionLayer {
    fn load(c: &MllamaVisionConfig, gated: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        let (d, i) = (c.hidden_size, c.intermediate_size);
        let attn = vb.pp("self_attn");
        let proj = |name: &str| candle_nn::linear_no_bias(d, d, attn.pp(name));
        let self_attn = layers::Attention::new(
            proj("q_proj")?,
            proj("k_proj")?,
            proj("v_proj")?,
            proj("o_proj")?,
            c.attention_heads,
            d / c.attention_heads,
        )?;
        let gates = if gated {
            Some((
                vb.get(1, "gate_attn")?.tanh()?,
                vb.get(1, "gate_ffn")?.tanh()?,
            ))
        } else {
            None
        };
        Ok(Self {
            input_layernorm: candle_nn::layer_norm(d, c.norm_eps, vb.pp("input_layernorm"))?,
            self_attn,
            post_attention_layernorm: candle_nn::layer_norm(
                d,
                c.norm_eps,
                vb.pp("post_attention_layernorm"),
            )?,
            fc1: candle_nn::linear(d, i, vb.pp("mlp.fc1"))?.into(),
            fc2: candle_nn::linear(i, d, vb.pp("mlp.fc2"))?.into(),
            act: c.hidden_act,
            gates,
        })
    }

    fn forward(&self, x: &Tensor, mask: &Mask) -> candle_core::Result<Tensor> {
        let gate = |y: Tensor, g: Option<&Tensor>| match g {
            Some(g) => y.broadcast_mul(g),
            None => Ok(y),
        };
        let att = self
            .self_attn
            .forward_masked(&self.input_layernorm.forward(x)?, mask)?;
        let x = (x + gate(att, self.gates.as_ref().map(|g| &g.0))?)?;
        let h = self.post_attention_layernorm.forward(&x)?;
        let h = self
            .fc2
            .forward(&self.act.forward(&self.fc1.forward(&h)?)?)?;
        x + gate(h, self.gates.as_ref().map(|g| &g.1))?
    }
}

/// transformers' `_prepare_aspect_ratio_attention_mask`: `f32::MIN` where
/// both the query and the key are invalid, 0 elsewhere, built per tile.
struct PairMask {
    /// `[B × L]`: whether each token of each image is valid.
    valid: Vec<bool>,
    batch: usize,
    device: candle_core::Device,
}

impl TileMask for PairMask {
    fn tile(&self, q: Range<usize>, k: Range<usize>) -> candle_core::Result<Tensor> {
        let len = self.valid.len() / self.batch.max(1);
        let mut m = Vec::with_capacity(self.batch * q.len() * k.len());
        for b in 0..self.batch {
            let valid = &self.valid[b * len..(b + 1) * len];
            for qi in q.clone() {
                m.extend(k.clone().map(|ki| {
                    if valid[qi] || valid[ki] {
                        0f32
                    } else {
                        f32::MIN
                    }
                }));
            }
        }
        Tensor::from_vec(m, (self.batch, 1, q.len(), k.len()), &self.device)
    }
}

/// `MllamaPrecomputedAspectRatioEmbedding`: a `[tiles × D]` row per id,
/// times `tanh(gate)`.
struct TileEmbedding {
    embedding: Tensor,
    gate: Tensor,
}

impl TileEmbedding {
    fn load(c: &MllamaVisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let ids = c.supported_aspect_ratios.len() + 1;
        Ok(Self {
            embedding: vb.get((ids, c.max_num_tiles * c.hidden_size), "embedding.weight")?,
            gate: vb.get(1, "gate")?.tanh()?,
        })
    }

    /// `x` `[B, tiles, N, D]` plus each image's row.
    fn forward(&self, x: &Tensor, ids: &Tensor) -> candle_core::Result<Tensor> {
        let (b, t, _, d) = x.dims4()?;
        let e = self
            .embedding
            .index_select(ids, 0)?
            .reshape((b, t, 1, d))?
            .broadcast_mul(&self.gate)?;
        x.broadcast_add(&e)
    }
}

pub struct VisionModel {
    patch_embedding: PatchEmbed,
    class_embedding: Tensor,
    /// `gated_positional_embedding`: `(1 - tanh g) × embedding`, the gate
    /// and the per-id tile positions `[ids, tiles × N × D]`.
    position: Tensor,
    position_gate: Tensor,
    tile_position: Tensor,
    pre_tile: TileEmbedding,
    post_tile: TileEmbedding,
    layernorm_pre: LayerNorm,
    layernorm_post: LayerNorm,
    transformer: Vec<VisionLayer>,
    global_transformer: Vec<VisionLayer>,
    config: MllamaVisionConfig,
}

impl VisionModel {
    /// The tower under `vb` (`vision_model`).
    pub fn load(c: &MllamaVisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = c.hidden_size;
        let n = c.tokens_per_tile();
        let ids = c.supported_aspect_ratios.len() + 1;
        let pos = vb.pp("gated_positional_embedding");
        let position_gate = pos.get(1, "gate")?.tanh()?;
        let position = pos
            .get((n, d), "embedding")?
            .broadcast_mul(&position_gate.affine(-1.0, 1.0)?)?;
        // transformers' nn.LayerNorm(hidden_size) takes the default eps.
        let norm = |name: &str| candle_nn::layer_norm(d, 1e-5, vb.pp(name));
        let stack = |name: &str, count: usize, gated: bool| {
            (0..count)
                .map(|i| VisionLayer::load(c, gated, vb.pp(name).pp("layers").pp(i)))
                .collect::<candle_core::Result<Vec<_>>>()
        };
        Ok(Self {
            patch_embedding: PatchEmbed::load(
                vb.pp("patch_embedding"),
                c.num_channels,
                d,
                (c.patch_size, c.patch_size),
                false,
            )?,
            class_embedding: vb.get(d, "class_embedding")?,
            position,
            position_gate,
            tile_position: pos.get((ids, c.max_num_tiles * n * d), "tile_embedding.weight")?,
            pre_tile: TileEmbedding::load(c, vb.pp("pre_tile_positional_embedding"))?,
            post_tile: TileEmbedding::load(c, vb.pp("post_tile_positional_embedding"))?,
            layernorm_pre: norm("layernorm_pre")?,
            layernorm_post: norm("layernorm_post")?,
            transformer: stack("transformer", c.num_hidden_layers, false)?,
            global_transformer: stack("global_transformer", c.num_global_layers, true)?,
            config: c.clone(),
        })
    }

    /// `pixels` `[B, tiles, C, S, S]`, each image's aspect-ratio id and
    /// valid tiles: the states `[B, tiles, N, vision_output_dim]`.
    pub fn forward(
        &self,
        pixels: &Tensor,
        aspect_ratio_ids: &[u32],
        num_tiles: &[usize],
    ) -> candle_core::Result<Tensor> {
        let c = &self.config;
        let (b, t, ch, s, _) = pixels.dims5()?;
        let d = c.hidden_size;
        let device = pixels.device();
        let ids = Tensor::from_vec(aspect_ratio_ids.to_vec(), b, device)?;
        let patches = self
            .patch_embedding
            .forward(&pixels.reshape((b * t, ch, s, s))?)?;
        let p = patches.dim(1)?;
        let x = self
            .pre_tile
            .forward(&patches.reshape((b, t, p, d))?, &ids)?
            .reshape((b * t, p, d))?;
        let cls = self
            .class_embedding
            .reshape((1, 1, d))?
            .broadcast_as((b * t, 1, d))?;
        let n = p + 1;
        let x = Tensor::cat(&[&cls.to_dtype(x.dtype())?, &x], 1)?.reshape((b, t, n, d))?;
        let tile_position = self
            .tile_position
            .index_select(&ids, 0)?
            .reshape((b, t, n, d))?
            .broadcast_mul(&self.position_gate)?;
        let x = x
            .broadcast_add(&self.position.reshape((1, 1, n, d))?)?
            .add(&tile_position)?;
        let x = self.layernorm_pre.forward(&x)?;
        let pad = (8 - n % 8) % 8;
        let len = n + pad;
        let x = x.pad_with_zeros(2, 0, pad)?.reshape((b, t * len, d))?;
        let mut valid = Vec::with_capacity(b * t * len);
        for &tiles in num_tiles {
            for tile in 0..t {
                // The first tile is always valid (`aspect_ratio_mask[:, 0] = 1`).
                let real = tile < tiles.max(1);
                valid.extend((0..len).map(|i| real && i < n));
            }
        }
        let pairs = PairMask {
            valid,
            batch: b,
            device: device.clone(),
        };
        let mask = Mask::Tiles(&pairs);
        let mut x = x;
        let mut outputs: Vec<Option<Tensor>> = vec![None; self.transformer.len()];
        for (i, layer) in self.transformer.iter().enumerate() {
            x = layer.forward(&x, &mask)?;
            if c.intermediate_layers_indices.contains(&i) {
                outputs[i] = Some(x.clone());
            }
        }
        let intermediate = c
            .intermediate_layers_indices
            .iter()
            .map(|&i| {
                outputs.get(i).cloned().flatten().ok_or_else(|| {
                    candle_core::Error::Msg(format!("no output of vision layer {i}"))
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let x = self.layernorm_post.forward(&x)?.reshape((b, t, len, d))?;
        let mut x = self.post_tile.forward(&x, &ids)?.reshape((b, t * len, d))?;
        for layer in &self.global_transformer {
            x = layer.forward(&x, &mask)?;
        }
        let unpad = |y: Tensor, width: usize| y.reshape((b, t, len, width))?.narrow(2, 0, n);
        let last = unpad(x, d)?;
        // intermediate_layers_indices in order, stacked on a last axis.
        let k = intermediate.len();
        let inter = unpad(Tensor::stack(&intermediate, 3)?, d * k)?;
        Tensor::cat(&[&last, &inter], 3)?.contiguous()
    }
}
