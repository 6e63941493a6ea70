//! The Llama-style decoder the chat families share: pre-norm blocks of
//! grouped-query attention (optional q/k/v bias, optional sliding window per
//! layer) and a SwiGLU MLP, RMSNorm, rotary positions supplied by the family
//! as angles per position (plain RoPE with default, linear or llama3
//! frequencies, Qwen-VL's M-RoPE, ...), a KV cache
//! for greedy decoding, and the `hidden_states` tuple tapped layer by layer.
//! How the blocks are arranged is data ([`BlockLayout`]), resolved once from
//! a family's config: Cohere2 is the same blocks with one bias-free
//! LayerNorm feeding attention and MLP in parallel, RoPE in the interleaved
//! layout on the sliding-window layers only (its global layers see no
//! positions), and scaled logits; OLMo's (Molmo-7B-O) norm the attention
//! and MLP outputs instead of their inputs, norm q and k over their whole
//! width, and may clamp q/k/v. The decoder never asks which family it runs.
//!
//! Weight names are those of transformers' Llama/Mistral/Qwen2 modules under
//! a prefix: `embed_tokens`, `layers.{i}.{input_layernorm,
//! post_attention_layernorm}`, `layers.{i}.self_attn.{q,k,v,o}_proj`,
//! `layers.{i}.mlp.{gate,up,down}_proj`, `norm`. candle-transformers'
//! `qwen2`/`llama` blocks compute their own 1-D rotary positions from a
//! sequence offset and return only the last state, so the blocks are written
//! here; its `repeat_kv` expands the grouped heads.

use std::ops::Range;

use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder};

use super::attention::{Mask, TileMask, attend};
use super::{Activation, Taps};

/// The norm of every block and of the final `norm`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NormKind {
    /// RMSNorm in `f32`, then the weight in the model's dtype.
    Rms,
    /// LayerNorm without a bias (Cohere's).
    BiasFreeLayer,
    /// Gemma's zero-centred RMSNorm: normalised and scaled by `1 + w`, both
    /// in `f32`, then cast back.
    OffsetRms,
    /// LayerNorm with weight and bias (Phi's, Moondream's).
    Layer,
}

/// How attention and the MLP meet the residual stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Residual {
    /// `h = x + attn(ln1(x)); h + mlp(ln2(h))`
    /// (`post_attention_layernorm` before the MLP).
    Sequential,
    /// `x + attn(ln(x)) + mlp(ln(x))`, one norm (`input_layernorm`).
    Parallel,
    /// `h = x + ln1(attn(x)); h + ln2(mlp(h))`: the norms on the outputs
    /// (OLMo's `norm_after`, Molmo-7B-O).
    NormAfter,
    /// Gemma's sandwich: `h = x + post_attention_layernorm(attn(ln1(x)));
    /// h + post_feedforward_layernorm(mlp(pre_feedforward_layernorm(h)))`.
    Sandwich,
}

/// A norm of the queries and keys before RoPE.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum QkNorm {
    None,
    /// RMSNorm over all of q and all of k before the head split
    /// (`self_attn.{q,k}_norm`; OLMo's `attention_layer_norm`).
    Whole,
}

/// How the projection weights are stored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Projections {
    /// `self_attn.{q,k,v}_proj`, `mlp.{gate,up}_proj`.
    Separate,
    /// Fused `self_attn.qkv_proj` (q, k, v rows) and `mlp.gate_up_proj`
    /// with the gate rows first (Phi-3), split at load.
    FusedGateUp,
    /// As [`Self::FusedGateUp`] with the up rows first (OLMo's `ff_proj`,
    /// `[value | gate]`).
    FusedUpGate,
}

/// How q and k are rotated: the pairs' layout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RopeLayout {
    /// Dims `i` and `i + rot/2` (`rotate_half`).
    RotateHalf,
    /// Dims `2i` and `2i + 1`.
    Interleaved,
}

/// Which layers rotate q and k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RopeLayers {
    All(RopeLayout),
    /// Only the sliding-window layers; full-attention ones see no positions.
    SlidingOnly(RopeLayout),
}

/// How a decoder's blocks are built, resolved from a family's config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlockLayout {
    pub norm: NormKind,
    pub residual: Residual,
    pub rope: RopeLayers,
    pub qk_norm: QkNorm,
    /// q, k and v clamped to `[-c, c]` after projection (OLMo's `clip_qkv`).
    pub clip_qkv: Option<f64>,
    /// Logits times this (Cohere's `logit_scale`).
    pub logit_scale: Option<f64>,
    /// Per-head RMSNorm of q and k (`self_attn.q_norm` / `k_norm` over
    /// `head_dim`, the block's norm kind), after projection, before RoPE.
    pub head_norm: bool,
    /// The attention scale when not `head_dim^-0.5` (Gemma's
    /// `query_pre_attn_scalar^-0.5`).
    pub query_scale: Option<f64>,
    /// Token embeddings times this, rounded to the table's dtype first as
    /// Gemma's `Gemma3TextScaledWordEmbedding` does (`sqrt(hidden)`).
    pub embed_scale: Option<f64>,
    /// Logits soft-capped as `tanh(l / c) * c` (`final_logit_softcapping`).
    pub final_softcap: Option<f64>,
    /// The MLP is `down(act(gate) * up)`; without the gate it is
    /// `down(act(up))` (Phi's `fc1`/`fc2`, read as `up_proj`/`down_proj`).
    pub gated_mlp: bool,
    /// `lm_head` has a bias (Phi's, Moondream's).
    pub lm_head_bias: bool,
}

impl BlockLayout {
    /// Llama, Mistral, Qwen2, Phi-3: RMSNorm before attention and before
    /// the MLP, one after the other; rotate-half RoPE on every layer.
    pub const LLAMA: Self = Self {
        norm: NormKind::Rms,
        residual: Residual::Sequential,
        rope: RopeLayers::All(RopeLayout::RotateHalf),
        qk_norm: QkNorm::None,
        clip_qkv: None,
        logit_scale: None,
        head_norm: false,
        query_scale: None,
        embed_scale: None,
        final_softcap: None,
        gated_mlp: true,
        lm_head_bias: false,
    };
}

/// The shape of a decoder, mapped from each family's own config.
#[derive(Debug, Clone, PartialEq)]
pub struct DecoderConfig {
    pub layout: BlockLayout,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    /// The norms' epsilon (`rms_norm_eps`; Cohere2's `layer_norm_eps`).
    pub rms_norm_eps: f64,
    /// The MLP's gate activation (`hidden_act`; SiLU in every family so far).
    pub hidden_act: Activation,
    /// Whether q/k/v projections have a bias (Qwen2: yes; Llama: no).
    pub qkv_bias: bool,
    /// Whether the attention output projection has a bias (Llama's
    /// `attention_bias` sets it with the q/k/v ones; Qwen2 never).
    pub o_bias: bool,
    /// Whether the MLP projections have biases (Llama's `mlp_bias`).
    pub mlp_bias: bool,
    pub projections: Projections,
    /// Per layer: the sliding window, or `None` for full attention.
    pub sliding_windows: Vec<Option<usize>>,
    pub vocab_size: usize,
    /// `lm_head` is the embedding table.
    pub tie_word_embeddings: bool,
}

impl DecoderConfig {
    /// Parameters of a decoder of this shape: embeddings, layers, final
    /// norm, and `lm_head` unless tied.
    pub fn parameter_count(&self) -> usize {
        let d = self.hidden_size;
        let q = self.num_attention_heads * self.head_dim;
        let kv = self.num_key_value_heads * self.head_dim;
        let i = self.intermediate_size;
        let bias = |on: bool, n: usize| if on { n } else { 0 };
        let attention =
            d * q + 2 * d * kv + q * d + bias(self.qkv_bias, q + 2 * kv) + bias(self.o_bias, d);
        let (mlp_inputs, mlp_biases) = if self.layout.gated_mlp {
            (2, 2 * i + d)
        } else {
            (1, i + d)
        };
        let mlp = (mlp_inputs + 1) * d * i + bias(self.mlp_bias, mlp_biases);
        let embed = self.vocab_size * d;
        let head = if self.tie_word_embeddings {
            0
        } else {
            embed + bias(self.layout.lm_head_bias, self.vocab_size)
        };
        let norms = match self.layout.residual {
            Residual::Sequential | Residual::NormAfter => 2 * d,
            Residual::Parallel => d,
            Residual::Sandwich => 4 * d,
        } + match self.layout.qk_norm {
            QkNorm::None => 0,
            QkNorm::Whole => q + kv,
        } + if self.layout.head_norm {
            2 * self.head_dim
        } else {
            0
        };
        // A biased LayerNorm has as many biases as weights.
        let norm_params = if self.layout.norm == NormKind::Layer {
            2
        } else {
            1
        };
        embed
            + self.sliding_windows.len() * (norms * norm_params + attention + mlp)
            + d * norm_params
            + head
    }
}

/// What a stack holds beyond its self-attention blocks.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DecoderExtras {
    /// Indices of the layers that attend to image states instead of to the
    /// sequence ([`CrossAttentionLayer`]; Mllama's `cross_attention_layers`).
    /// They count in `hidden_states` as the other layers do.
    pub cross_attention_layers: Vec<usize>,
    /// Rows of `embed_tokens` when the table is larger than the head's
    /// `vocab_size` (Mllama embeds its image token past the head: 8 more).
    pub embed_rows: Option<usize>,
}

/// What the cross-attention layers of a batch attend to.
pub struct CrossAttention {
    /// `[B, N, D]`: the image states; `None` in a decoding step, whose keys
    /// and values the cache holds from the prompt pass.
    pub states: Option<Tensor>,
    /// `[B, 1, T, N]` additive `f32`: which image states each query sees.
    pub mask: Tensor,
    /// `[B, T, 1]` in the model's dtype: 0 for a query that sees no image
    /// state (its MLP branch is dropped, transformers'
    /// `full_text_row_masked_out_mask`), else 1.
    pub rows: Tensor,
}

/// RMSNorm as transformers computes it: normalise in `f32`, cast back, then
/// scale by the weight in the model's dtype.
pub(crate) struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn load(size: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get(size, "weight")?,
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dtype = x.dtype();
        let x = x.to_dtype(DType::F32)?;
        let var = x.sqr()?.mean_keepdim(D::Minus1)?;
        let x = x
            .broadcast_div(&(var + self.eps)?.sqrt()?)?
            .to_dtype(dtype)?;
        x.broadcast_mul(&self.weight)
    }
}

/// Cohere's LayerNorm: mean and variance in `f32`, scaled by the weight in
/// `f32`, no bias, cast back.
pub(crate) struct BiasFreeLayerNorm {
    weight: Tensor,
    eps: f64,
}

impl BiasFreeLayerNorm {
    pub fn load(size: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get(size, "weight")?,
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dtype = x.dtype();
        let x = x.to_dtype(DType::F32)?;
        let x = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
        let var = x.sqr()?.mean_keepdim(D::Minus1)?;
        x.broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight.to_dtype(DType::F32)?)?
            .to_dtype(dtype)
    }
}

/// Gemma's RMSNorm: `x / rms(x) * (1 + w)` in `f32`, cast back at the end
/// (Llama casts before the weight).
pub(crate) struct OffsetRmsNorm {
    /// `1 + w` in `f32`.
    scale: Tensor,
    eps: f64,
}

impl OffsetRmsNorm {
    pub fn load(size: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        let w = vb.get(size, "weight")?.to_dtype(DType::F32)?;
        Ok(Self {
            scale: (w + 1.0)?,
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dtype = x.dtype();
        let x = x.to_dtype(DType::F32)?;
        let var = x.sqr()?.mean_keepdim(D::Minus1)?;
        x.broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.scale)?
            .to_dtype(dtype)
    }
}

/// A decoder's norm, by [`NormKind`].
pub(crate) enum Norm {
    Rms(RmsNorm),
    Layer(BiasFreeLayerNorm),
    Offset(OffsetRmsNorm),
    Biased(candle_nn::LayerNorm),
}

impl Norm {
    fn load(c: &DecoderConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        Self::load_sized(c, c.hidden_size, vb)
    }

    /// The block's norm kind over `size` features (`head_dim` for q/k).
    fn load_sized(c: &DecoderConfig, size: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let eps = c.rms_norm_eps;
        Ok(match c.layout.norm {
            NormKind::Rms => Self::Rms(RmsNorm::load(size, eps, vb)?),
            NormKind::BiasFreeLayer => Self::Layer(BiasFreeLayerNorm::load(size, eps, vb)?),
            NormKind::OffsetRms => Self::Offset(OffsetRmsNorm::load(size, eps, vb)?),
            NormKind::Layer => Self::Biased(candle_nn::layer_norm(size, eps, vb)?),
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Self::Rms(n) => n.forward(x),
            Self::Layer(n) => n.forward(x),
            Self::Offset(n) => n.forward(x),
            Self::Biased(n) => n.forward(x),
        }
    }
}

/// Rotary angles of every query position: `cos`/`sin` `[B, T, rot/2]`
/// `f32`, applied in the rotate-half layout to the first `rot` dims of each
/// head (all of them, or Phi-3's `partial_rotary_factor` of them).
pub struct RopeAngles {
    pub cos: Tensor,
    pub sin: Tensor,
}

impl RopeAngles {
    /// `angles` `[B * T * rot/2]` row-major.
    pub fn from_angles(
        angles: &[f32],
        b: usize,
        t: usize,
        device: &Device,
    ) -> candle_core::Result<Self> {
        Self::scaled(angles, 1.0, b, t, device)
    }

    /// `cos`/`sin` of `angles` times `scale` (LongRoPE's attention factor).
    pub fn scaled(
        angles: &[f32],
        scale: f32,
        b: usize,
        t: usize,
        device: &Device,
    ) -> candle_core::Result<Self> {
        let cos: Vec<f32> = angles.iter().map(|a| a.cos() * scale).collect();
        let sin: Vec<f32> = angles.iter().map(|a| a.sin() * scale).collect();
        Ok(Self {
            cos: Tensor::from_vec(cos, (b, t, angles.len() / (b * t).max(1)), device)?,
            sin: Tensor::from_vec(sin, (b, t, angles.len() / (b * t).max(1)), device)?,
        })
    }

    /// `x` `[B, heads, T, hd]`, rotated in `f32` and cast back; dims past
    /// `rot` pass through.
    pub fn apply(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.apply_layout(x, false)
    }

    /// As [`Self::apply`], rotating pairs of adjacent dims (`2i`, `2i + 1`)
    /// by angle `i` when `interleaved` (Cohere's `rotate_half`) instead of
    /// dims `i` and `i + rot/2`.
    pub fn apply_layout(&self, x: &Tensor, interleaved: bool) -> candle_core::Result<Tensor> {
        let rope = if interleaved {
            candle_nn::rotary_emb::rope_i
        } else {
            candle_nn::rotary_emb::rope
        };
        let dtype = x.dtype();
        let hd = x.dim(D::Minus1)?;
        let rot = 2 * self.cos.dim(D::Minus1)?;
        let x = x.to_dtype(DType::F32)?;
        let rotated = if rot < hd {
            let head = x.narrow(D::Minus1, 0, rot)?.contiguous()?;
            let head = rope(&head, &self.cos, &self.sin)?;
            let pass = x.narrow(D::Minus1, rot, hd - rot)?.contiguous()?;
            Tensor::cat(&[&head, &pass], D::Minus1)?.contiguous()?
        } else {
            rope(&x.contiguous()?, &self.cos, &self.sin)?
        };
        rotated.to_dtype(dtype)
    }
}

impl RopeAngles {
    /// Plain 1-D RoPE: position `positions[i]` (row-major `B x T`) at every
    /// frequency of `inv_freq`.
    pub fn from_positions(
        inv_freq: &[f32],
        positions: &[u32],
        b: usize,
        t: usize,
        device: &Device,
    ) -> candle_core::Result<Self> {
        let angles: Vec<f32> = positions
            .iter()
            .flat_map(|&p| inv_freq.iter().map(move |f| p as f32 * f))
            .collect();
        Self::from_angles(&angles, b, t, device)
    }
}

/// `1 / theta^(2i / dim)` for `i < dim / 2`, in `f32` as transformers does.
pub(crate) fn inverse_frequencies(theta: f64, dim: usize) -> Vec<f32> {
    (0..dim / 2)
        .map(|i| 1.0 / (theta as f32).powf((2 * i) as f32 / dim as f32))
        .collect()
}

/// Where each query and key of a batch sits in its own row's sequence, from
/// which the causal (and sliding-window) masks follow. Rows are right-padded,
/// and a decoding step appends keys after every row's padding, so a cache
/// index is not a row's own index.
pub(crate) struct SeqIndex {
    /// `[B * T]`: each query's index in its row.
    pub queries: Vec<usize>,
    /// `[B * K]`: each key's index in its row, `None` for padding.
    pub keys: Vec<Option<usize>>,
    pub batch: usize,
    /// Per row, spans of own indices whose tokens also see each other
    /// ahead of themselves (an image's tokens, bidirectional within their
    /// block); empty for every row when none.
    pub blocks: Vec<Vec<Range<usize>>>,
    /// Whether a block's tokens see each other whatever the sliding window
    /// (SAIL's image prefix runs under a mask of its own, which has none);
    /// else the window bounds them as any key behind (Gemma-3).
    pub window_spares_blocks: bool,
}

impl SeqIndex {
    /// Right-padded rows of `lengths`, padded to `t`: queries and keys alike.
    pub fn prompt(lengths: &[usize], t: usize) -> Self {
        let mut queries = Vec::with_capacity(lengths.len() * t);
        let mut keys = Vec::with_capacity(lengths.len() * t);
        for &len in lengths {
            queries.extend(0..t);
            keys.extend((0..t).map(|i| (i < len).then_some(i)));
        }
        Self {
            queries,
            keys,
            batch: lengths.len(),
            blocks: vec![Vec::new(); lengths.len()],
            window_spares_blocks: false,
        }
    }

    /// Decoding step `step` (0-based) of rows with `lengths` real prompt
    /// tokens, their prompts padded to `padded`: one query per row, keys
    /// = the padded prompt then `step + 1` generated tokens.
    pub fn step(lengths: &[usize], padded: usize, step: usize) -> Self {
        let keys_per_row = padded + step + 1;
        let mut queries = Vec::with_capacity(lengths.len());
        let mut keys = Vec::with_capacity(lengths.len() * keys_per_row);
        for &len in lengths {
            queries.push(len + step);
            keys.extend((0..padded).map(|i| (i < len).then_some(i)));
            keys.extend((0..=step).map(|s| Some(len + s)));
        }
        Self {
            queries,
            keys,
            batch: lengths.len(),
            blocks: vec![Vec::new(); lengths.len()],
            window_spares_blocks: false,
        }
    }

    /// The same index with `blocks` (per row) of mutually visible tokens.
    pub fn with_blocks(mut self, blocks: Vec<Vec<Range<usize>>>) -> Self {
        self.blocks = blocks;
        self
    }

    /// The same index whose blocks see each other past the sliding window.
    pub fn sparing_blocks_from_window(mut self) -> Self {
        self.window_spares_blocks = true;
        self
    }

    /// Whether own indices `q` and `j` of `row` share a block.
    fn same_block(&self, row: usize, q: usize, j: usize) -> bool {
        self.blocks
            .get(row)
            .is_some_and(|b| b.iter().any(|s| s.contains(&q) && s.contains(&j)))
    }

    /// Queries and keys per row.
    fn dims(&self) -> (usize, usize, usize) {
        let b = self.batch.max(1);
        (b, self.queries.len() / b, self.keys.len() / b)
    }

    /// The additive mask `[B, 1, T, K]` of causal attention, within
    /// `window` positions when given, whole (for tests; the layers build it
    /// per tile through [`CausalMask`]).
    #[cfg(test)]
    fn mask(&self, window: Option<usize>, device: &Device) -> candle_core::Result<Tensor> {
        let (_, t, k) = self.dims();
        CausalMask::new(self, window, device).tile(0..t, 0..k)
    }
}

/// The causal (sliding-window) mask of a [`SeqIndex`], built per tile of
/// queries and keys so that long sequences never hold a `T × K` mask; the
/// whole mask, when asked for (short sequences: one attention pass), is
/// built once and shared by the layers of that window.
pub(crate) struct CausalMask<'a> {
    index: &'a SeqIndex,
    window: Option<usize>,
    /// `[B * T]`: whether the window applies to the query. A padding query
    /// past the window of every real key would see none and turn NaN, and
    /// so would every later layer's keys; it sees the row causally instead
    /// (its output is never read).
    windowed: Vec<bool>,
    device: Device,
    whole: std::sync::OnceLock<Tensor>,
}

impl<'a> CausalMask<'a> {
    pub fn new(index: &'a SeqIndex, window: Option<usize>, device: &Device) -> Self {
        let (b, t, k) = index.dims();
        let mut windowed = Vec::with_capacity(b * t);
        for row in 0..b {
            let mut real: Vec<usize> = index.keys[row * k..(row + 1) * k]
                .iter()
                .flatten()
                .copied()
                .collect();
            real.sort_unstable();
            for &q in &index.queries[row * t..(row + 1) * t] {
                // The nearest real key at or before `q` decides.
                let before = real.partition_point(|&j| j <= q);
                let sees = before > 0 && window.is_some_and(|w| q - real[before - 1] < w);
                windowed.push(sees);
            }
        }
        Self {
            index,
            window,
            windowed,
            device: device.clone(),
            whole: std::sync::OnceLock::new(),
        }
    }

    fn build(&self, queries: Range<usize>, keys: Range<usize>) -> candle_core::Result<Tensor> {
        let (b, t, k) = self.index.dims();
        let (rows, cols) = (queries.len(), keys.len());
        let mut m = Vec::with_capacity(b * rows * cols);
        for row in 0..b {
            let row_keys = &self.index.keys[row * k..(row + 1) * k][keys.clone()];
            for qi in queries.clone() {
                let q = self.index.queries[row * t + qi];
                let window = self.window.filter(|_| self.windowed[row * t + qi]);
                // transformers' AND(window, OR(causal, block)): the window
                // bounds only keys behind the query (and, where the index
                // spares blocks, none of the query's own block).
                let spares = self.index.window_spares_blocks;
                m.extend(row_keys.iter().map(|key| {
                    if key.is_some_and(|j| {
                        let block = self.index.same_block(row, q, j);
                        (j <= q || block)
                            && (j > q || (spares && block) || window.is_none_or(|w| q - j < w))
                    }) {
                        0f32
                    } else {
                        f32::NEG_INFINITY
                    }
                }));
            }
        }
        Tensor::from_vec(m, (b, 1, rows, cols), &self.device)
    }
}

impl TileMask for CausalMask<'_> {
    fn tile(&self, queries: Range<usize>, keys: Range<usize>) -> candle_core::Result<Tensor> {
        let (_, t, k) = self.index.dims();
        if queries == (0..t) && keys == (0..k) {
            if let Some(m) = self.whole.get() {
                return Ok(m.clone());
            }
            let m = self.build(queries, keys)?;
            return Ok(self.whole.get_or_init(|| m).clone());
        }
        self.build(queries, keys)
    }
}

/// Keys and values of earlier positions, per layer, after RoPE:
/// `[B, kv_heads, K, hd]` each.
#[derive(Default)]
pub(crate) struct KvCache {
    layers: Vec<(Tensor, Tensor)>,
}

impl KvCache {
    /// Layer `i`'s keys and values, once a forward filled it.
    pub fn layer(&self, i: usize) -> Option<&(Tensor, Tensor)> {
        self.layers.get(i)
    }

    /// The keys and values of every layer after a forward.
    pub fn replace(&mut self, layers: Vec<(Tensor, Tensor)>) {
        self.layers = layers;
    }

    /// Keeps the batch rows `rows` (indices into dim 0), in that order.
    pub fn select_rows(&mut self, rows: &Tensor) -> candle_core::Result<()> {
        for (k, v) in &mut self.layers {
            *k = k.index_select(rows, 0)?;
            *v = v.index_select(rows, 0)?;
        }
        Ok(())
    }
}

/// Runs a decoder's `layers` over `x` (hidden state 0), keeping the tapped
/// entries of the `hidden_states` tuple (`L + 1` long; entry `L` is
/// `final_norm` of the last layer's output) and, when every layer ran, that
/// normed final state. With a `cache` every layer runs and its keys and
/// values are replaced; without one the layers past the deepest tap are
/// skipped. `layer(i, layer, x, past)` runs one layer.
pub(crate) fn run_layers<L>(
    layers: &[L],
    x: Tensor,
    cache: Option<&mut KvCache>,
    taps: &Taps,
    final_norm: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
    mut layer: impl FnMut(
        usize,
        &L,
        &Tensor,
        Option<&(Tensor, Tensor)>,
    ) -> candle_core::Result<(Tensor, (Tensor, Tensor))>,
) -> candle_core::Result<(Vec<Tensor>, Option<Tensor>)> {
    let n = layers.len();
    let run = if cache.is_some() {
        n
    } else {
        taps.deepest().map_or(0, |d| d.min(n))
    };
    let mut kept = Vec::with_capacity(taps.indices().len());
    let mut presents = Vec::with_capacity(run);
    let mut x = x;
    for (i, l) in layers[..run].iter().enumerate() {
        if taps.contains(i) {
            kept.push(x.clone());
        }
        let past = cache.as_deref().and_then(|c| c.layer(i));
        let (next, present) = layer(i, l, &x, past)?;
        presents.push(present);
        x = next;
    }
    if let Some(cache) = cache {
        cache.replace(presents);
    }
    if run < n {
        if taps.contains(run) {
            kept.push(x);
        }
        return Ok((kept, None));
    }
    let last = final_norm(&x)?;
    if taps.contains(n) {
        kept.push(last.clone());
    }
    Ok((kept, Some(last)))
}

fn linear(i: usize, o: usize, bias: bool, vb: VarBuilder) -> candle_core::Result<Linear> {
    if bias {
        candle_nn::linear(i, o, vb)
    } else {
        candle_nn::linear_no_bias(i, o, vb)
    }
}

/// A fused linear layer `[sum(outs), i]` read once and split by rows into
/// one layer per part.
fn split_linear(
    i: usize,
    outs: &[usize],
    bias: bool,
    vb: VarBuilder,
) -> candle_core::Result<Vec<Linear>> {
    let total = outs.iter().sum::<usize>();
    let weight = vb.get((total, i), "weight")?;
    let b = if bias {
        Some(vb.get(total, "bias")?)
    } else {
        None
    };
    let mut at = 0;
    let mut parts = Vec::with_capacity(outs.len());
    for &o in outs {
        let w = weight.narrow(0, at, o)?.contiguous()?;
        let b = b
            .as_ref()
            .map(|b| b.narrow(0, at, o)?.contiguous())
            .transpose()?;
        parts.push(Linear::new(w, b));
        at += o;
    }
    Ok(parts)
}

struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    /// `QkNorm::Whole`'s norms of q and k.
    qk_norm: Option<(Norm, Norm)>,
    clip_qkv: Option<f64>,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    /// Whether q and k are rotated, and in which layout.
    rope: Option<RopeLayout>,
    /// Per-head q and k norms ([`BlockLayout::head_norm`]).
    head_norms: Option<(Norm, Norm)>,
    scale: f64,
}

impl Attention {
    fn load(c: &DecoderConfig, window: Option<usize>, vb: VarBuilder) -> candle_core::Result<Self> {
        let (d, hd) = (c.hidden_size, c.head_dim);
        let (q, kv) = (c.num_attention_heads * hd, c.num_key_value_heads * hd);
        let (q_proj, k_proj, v_proj) = if c.projections != Projections::Separate {
            let mut parts = split_linear(d, &[q, kv, kv], c.qkv_bias, vb.pp("qkv_proj"))?;
            let v = parts.pop();
            let k = parts.pop();
            match (parts.pop(), k, v) {
                (Some(q), Some(k), Some(v)) => (q, k, v),
                _ => candle_core::bail!("qkv_proj split into fewer than 3 parts"),
            }
        } else {
            let qkv = |out: usize, name: &str| linear(d, out, c.qkv_bias, vb.pp(name));
            (qkv(q, "q_proj")?, qkv(kv, "k_proj")?, qkv(kv, "v_proj")?)
        };
        let qk_norm = match c.layout.qk_norm {
            QkNorm::None => None,
            QkNorm::Whole => Some((
                Norm::load_sized(c, q, vb.pp("q_norm"))?,
                Norm::load_sized(c, kv, vb.pp("k_norm"))?,
            )),
        };
        Ok(Self {
            q_proj,
            k_proj,
            v_proj,
            o_proj: linear(c.num_attention_heads * hd, d, c.o_bias, vb.pp("o_proj"))?,
            qk_norm,
            clip_qkv: c.layout.clip_qkv,
            heads: c.num_attention_heads,
            kv_heads: c.num_key_value_heads,
            head_dim: hd,
            rope: match c.layout.rope {
                RopeLayers::All(layout) => Some(layout),
                RopeLayers::SlidingOnly(layout) => window.map(|_| layout),
            },
            head_norms: c
                .layout
                .head_norm
                .then(|| {
                    Ok::<_, candle_core::Error>((
                        Norm::load_sized(c, hd, vb.pp("q_norm"))?,
                        Norm::load_sized(c, hd, vb.pp("k_norm"))?,
                    ))
                })
                .transpose()?,
            scale: c.layout.query_scale.unwrap_or((hd as f64).powf(-0.5)),
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        rope: &RopeAngles,
        mask: &CausalMask,
        past: Option<&(Tensor, Tensor)>,
    ) -> candle_core::Result<(Tensor, (Tensor, Tensor))> {
        let (b, t, _) = x.dims3()?;
        let split = |y: Tensor, n: usize| {
            y.reshape((b, t, n, self.head_dim))?
                .transpose(1, 2)?
                .contiguous()
        };
        let rotate = |y: Tensor| match self.rope {
            Some(layout) => rope.apply_layout(&y, layout == RopeLayout::Interleaved),
            None => Ok(y),
        };
        let project = |proj: &Linear| match self.clip_qkv {
            Some(c) => proj.forward(x)?.clamp(-c, c),
            None => proj.forward(x),
        };
        let (mut q, mut k) = (project(&self.q_proj)?, project(&self.k_proj)?);
        if let Some((q_norm, k_norm)) = &self.qk_norm {
            q = q_norm.forward(&q)?;
            k = k_norm.forward(&k)?;
        }
        let (q, k) = (split(q, self.heads)?, split(k, self.kv_heads)?);
        let (q, k) = match &self.head_norms {
            Some((qn, kn)) => (qn.forward(&q)?, kn.forward(&k)?),
            None => (q, k),
        };
        let q = rotate(q)?;
        let mut k = rotate(k)?;
        let mut v = split(project(&self.v_proj)?, self.kv_heads)?;
        if let Some((pk, pv)) = past {
            k = Tensor::cat(&[pk, &k], 2)?;
            v = Tensor::cat(&[pv, &v], 2)?;
        }
        let present = (k.clone(), v.clone());
        let rep = self.heads / self.kv_heads;
        let k = candle_transformers::utils::repeat_kv(k, rep)?;
        let v = candle_transformers::utils::repeat_kv(v, rep)?;
        let att = attend(&q, &k, &v, Some(self.scale), &Mask::Tiles(mask))?
            .transpose(1, 2)?
            .reshape((b, t, self.heads * self.head_dim))?;
        Ok((self.o_proj.forward(&att)?, present))
    }
}

/// `post_attention_layernorm`, by [`Residual`].
enum MlpNorm {
    /// On the MLP's input (sequential).
    Before(Norm),
    /// None: the parallel MLP reads `input_layernorm`.
    Shared,
    /// On the MLP's output (`NormAfter`).
    After(Norm),
    /// Gemma's sandwich: a norm on the attention's output, and one on each
    /// side of the MLP.
    Sandwich {
        post_attention: Norm,
        pre_feedforward: Norm,
        post_feedforward: Norm,
    },
}

struct Layer {
    input_layernorm: Norm,
    self_attn: Attention,
    mlp_norm: MlpNorm,
    /// `None` without a gate ([`BlockLayout::gated_mlp`]).
    gate_proj: Option<Linear>,
    up_proj: Linear,
    down_proj: Linear,
    act: Activation,
    window: Option<usize>,
}

impl Layer {
    fn load(c: &DecoderConfig, window: Option<usize>, vb: VarBuilder) -> candle_core::Result<Self> {
        let (d, i) = (c.hidden_size, c.intermediate_size);
        let mlp = vb.pp("mlp");
        let fused = || {
            let mut parts = split_linear(d, &[i, i], c.mlp_bias, mlp.pp("gate_up_proj"))?;
            match (parts.pop(), parts.pop()) {
                (Some(second), Some(first)) => Ok((first, second)),
                _ => candle_core::bail!("gate_up_proj split into fewer than 2 parts"),
            }
        };
        let (gate_proj, up_proj) = match c.projections {
            // Without a gate there is nothing to fuse: `mlp.up_proj` alone.
            _ if !c.layout.gated_mlp => (None, linear(d, i, c.mlp_bias, mlp.pp("up_proj"))?),
            Projections::Separate => (
                Some(linear(d, i, c.mlp_bias, mlp.pp("gate_proj"))?),
                linear(d, i, c.mlp_bias, mlp.pp("up_proj"))?,
            ),
            Projections::FusedGateUp => {
                let (gate, up) = fused()?;
                (Some(gate), up)
            }
            Projections::FusedUpGate => {
                let (up, gate) = fused()?;
                (Some(gate), up)
            }
        };
        let norm = || Norm::load(c, vb.pp("post_attention_layernorm"));
        let mlp_norm = match c.layout.residual {
            Residual::Sequential => MlpNorm::Before(norm()?),
            Residual::Parallel => MlpNorm::Shared,
            Residual::NormAfter => MlpNorm::After(norm()?),
            Residual::Sandwich => MlpNorm::Sandwich {
                post_attention: norm()?,
                pre_feedforward: Norm::load(c, vb.pp("pre_feedforward_layernorm"))?,
                post_feedforward: Norm::load(c, vb.pp("post_feedforward_layernorm"))?,
            },
        };
        Ok(Self {
            input_layernorm: Norm::load(c, vb.pp("input_layernorm"))?,
            self_attn: Attention::load(c, window, vb.pp("self_attn"))?,
            mlp_norm,
            gate_proj,
            up_proj,
            down_proj: linear(i, d, c.mlp_bias, mlp.pp("down_proj"))?,
            act: c.hidden_act,
            window,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        rope: &RopeAngles,
        mask: &CausalMask,
        past: Option<&(Tensor, Tensor)>,
    ) -> candle_core::Result<(Tensor, (Tensor, Tensor))> {
        let mlp = |y: &Tensor| {
            let ff = match &self.gate_proj {
                Some(gate) => (self.act.forward(&gate.forward(y)?)? * self.up_proj.forward(y)?)?,
                None => self.act.forward(&self.up_proj.forward(y)?)?,
            };
            self.down_proj.forward(&ff)
        };
        let pre_norm_attention = || {
            let normed = self.input_layernorm.forward(x)?;
            let (att, present) = self.self_attn.forward(&normed, rope, mask, past)?;
            candle_core::Result::Ok((normed, att, present))
        };
        Ok(match &self.mlp_norm {
            MlpNorm::Before(ff_norm) => {
                let (_, att, present) = pre_norm_attention()?;
                let h = (x + att)?;
                let ff = mlp(&ff_norm.forward(&h)?)?;
                ((h + ff)?, present)
            }
            MlpNorm::Shared => {
                let (normed, att, present) = pre_norm_attention()?;
                (((x + att)? + mlp(&normed)?)?, present)
            }
            MlpNorm::After(ff_norm) => {
                let (att, present) = self.self_attn.forward(x, rope, mask, past)?;
                let h = (x + self.input_layernorm.forward(&att)?)?;
                let ff = ff_norm.forward(&mlp(&h)?)?;
                ((h + ff)?, present)
            }
            MlpNorm::Sandwich {
                post_attention,
                pre_feedforward,
                post_feedforward,
            } => {
                let (_, att, present) = pre_norm_attention()?;
                let h = (x + post_attention.forward(&att)?)?;
                let ff = post_feedforward.forward(&mlp(&pre_feedforward.forward(&h)?)?)?;
                ((h + ff)?, present)
            }
        })
    }
}

/// A SwiGLU MLP with separate projections: `down(act(gate(y)) * up(y))`.
struct Mlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
    act: Activation,
}

impl Mlp {
    fn load(c: &DecoderConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (d, i) = (c.hidden_size, c.intermediate_size);
        Ok(Self {
            gate_proj: linear(d, i, c.mlp_bias, vb.pp("gate_proj"))?,
            up_proj: linear(d, i, c.mlp_bias, vb.pp("up_proj"))?,
            down_proj: linear(i, d, c.mlp_bias, vb.pp("down_proj"))?,
            act: c.hidden_act,
        })
    }

    fn forward(&self, y: &Tensor) -> candle_core::Result<Tensor> {
        let ff = (self.act.forward(&self.gate_proj.forward(y)?)? * self.up_proj.forward(y)?)?;
        self.down_proj.forward(&ff)
    }
}

/// Mllama's cross-attention block: `h = x + tanh(g_attn) · cross_attn(ln1(x),
/// images)`, then `h + tanh(g_mlp) · rows · mlp(ln2(h))`. Queries and keys
/// get per-head RMSNorms (`cross_attn.{q,k}_norm`), no positions; the keys
/// and values are the image states' (cached once per prompt). Names:
/// `input_layernorm`, `cross_attn.{q,k,v,o}_proj`, `cross_attn.{q,k}_norm`,
/// `cross_attn_attn_gate`, `post_attention_layernorm`, `mlp.*`,
/// `cross_attn_mlp_gate`.
pub(crate) struct CrossAttentionLayer {
    input_layernorm: Norm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    q_norm: Norm,
    k_norm: Norm,
    /// `tanh(cross_attn_attn_gate)`, `[1]`.
    attn_gate: Tensor,
    post_attention_layernorm: Norm,
    mlp: Mlp,
    /// `tanh(cross_attn_mlp_gate)`, `[1]`.
    mlp_gate: Tensor,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl CrossAttentionLayer {
    fn load(c: &DecoderConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        if c.projections != Projections::Separate {
            candle_core::bail!("cross-attention layers take separate projections only");
        }
        let (d, hd) = (c.hidden_size, c.head_dim);
        let (q, kv) = (c.num_attention_heads * hd, c.num_key_value_heads * hd);
        let attn = vb.pp("cross_attn");
        Ok(Self {
            input_layernorm: Norm::load(c, vb.pp("input_layernorm"))?,
            q_proj: linear(d, q, c.qkv_bias, attn.pp("q_proj"))?,
            k_proj: linear(d, kv, c.qkv_bias, attn.pp("k_proj"))?,
            v_proj: linear(d, kv, c.qkv_bias, attn.pp("v_proj"))?,
            o_proj: linear(q, d, c.o_bias, attn.pp("o_proj"))?,
            q_norm: Norm::load_sized(c, hd, attn.pp("q_norm"))?,
            k_norm: Norm::load_sized(c, hd, attn.pp("k_norm"))?,
            attn_gate: vb.get(1, "cross_attn_attn_gate")?.tanh()?,
            post_attention_layernorm: Norm::load(c, vb.pp("post_attention_layernorm"))?,
            mlp: Mlp::load(c, vb.pp("mlp"))?,
            mlp_gate: vb.get(1, "cross_attn_mlp_gate")?.tanh()?,
            heads: c.num_attention_heads,
            kv_heads: c.num_key_value_heads,
            head_dim: hd,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        cross: &CrossAttention,
        past: Option<&(Tensor, Tensor)>,
    ) -> candle_core::Result<(Tensor, (Tensor, Tensor))> {
        let (b, t, _) = x.dims3()?;
        let split = |y: Tensor, n: usize| {
            let len = y.dim(1)?;
            y.reshape((b, len, n, self.head_dim))?
                .transpose(1, 2)?
                .contiguous()
        };
        let normed = self.input_layernorm.forward(x)?;
        let q = self
            .q_norm
            .forward(&split(self.q_proj.forward(&normed)?, self.heads)?)?;
        let (k, v) = match (past, &cross.states) {
            (Some((k, v)), _) => (k.clone(), v.clone()),
            (None, Some(states)) => (
                self.k_norm
                    .forward(&split(self.k_proj.forward(states)?, self.kv_heads)?)?,
                split(self.v_proj.forward(states)?, self.kv_heads)?,
            ),
            (None, None) => candle_core::bail!("a cross-attention layer without image states"),
        };
        let present = (k.clone(), v.clone());
        let rep = self.heads / self.kv_heads;
        let k = candle_transformers::utils::repeat_kv(k, rep)?;
        let v = candle_transformers::utils::repeat_kv(v, rep)?;
        let scale = (self.head_dim as f64).powf(-0.5);
        let att = attend(&q, &k, &v, Some(scale), &Mask::Additive(&cross.mask))?
            .transpose(1, 2)?
            .reshape((b, t, self.heads * self.head_dim))?;
        let att = self.o_proj.forward(&att)?;
        let h = (x + att.broadcast_mul(&self.attn_gate)?)?;
        let ff = self
            .mlp
            .forward(&self.post_attention_layernorm.forward(&h)?)?
            .broadcast_mul(&cross.rows)?;
        Ok(((h + ff.broadcast_mul(&self.mlp_gate)?)?, present))
    }
}

/// A layer of the stack, by kind.
enum Block {
    SelfAttention(Layer),
    CrossAttention(CrossAttentionLayer),
}

impl Block {
    /// The sliding window of a self-attention layer.
    fn window(&self) -> Option<usize> {
        match self {
            Self::SelfAttention(l) => l.window,
            Self::CrossAttention(_) => None,
        }
    }
}

pub(crate) struct Decoder {
    embed_tokens: Tensor,
    layers: Vec<Block>,
    norm: Norm,
    /// `[vocab, D]`: `lm_head.weight`, or the embedding table when tied.
    lm_head: Tensor,
    /// `lm_head.bias` ([`BlockLayout::lm_head_bias`]).
    lm_head_bias: Option<Tensor>,
    /// Cohere2's `logit_scale`.
    logit_scale: Option<f64>,
    /// [`BlockLayout::embed_scale`] as a scalar of the table's dtype.
    embed_scale: Option<Tensor>,
    final_softcap: Option<f64>,
}

/// The rotary angles of each kind of layer: the full-attention ones and the
/// sliding-window ones (Gemma-3's local and global RoPE differ).
pub struct LayerRopes<'a> {
    pub full: &'a RopeAngles,
    pub sliding: &'a RopeAngles,
}

impl Decoder {
    /// The decoder under `vb` (e.g. `model`), its `lm_head` under `head`
    /// (e.g. the root) unless the embeddings are tied.
    pub fn load(c: &DecoderConfig, vb: VarBuilder, head: VarBuilder) -> candle_core::Result<Self> {
        Self::load_with(c, &DecoderExtras::default(), vb, head)
    }

    /// As [`Self::load`], with the layers and table of `extras`.
    pub fn load_with(
        c: &DecoderConfig,
        extras: &DecoderExtras,
        vb: VarBuilder,
        head: VarBuilder,
    ) -> candle_core::Result<Self> {
        let d = c.hidden_size;
        let rows = extras.embed_rows.unwrap_or(c.vocab_size);
        let embed_tokens = vb.pp("embed_tokens").get((rows, d), "weight")?;
        let layers = c
            .sliding_windows
            .iter()
            .enumerate()
            .map(|(i, &w)| {
                let vb = vb.pp("layers").pp(i);
                Ok(if extras.cross_attention_layers.contains(&i) {
                    Block::CrossAttention(CrossAttentionLayer::load(c, vb)?)
                } else {
                    Block::SelfAttention(Layer::load(c, w, vb)?)
                })
            })
            .collect::<candle_core::Result<_>>()?;
        let lm_head = if c.tie_word_embeddings {
            embed_tokens.clone()
        } else {
            head.pp("lm_head").get((c.vocab_size, d), "weight")?
        };
        let lm_head_bias = c
            .layout
            .lm_head_bias
            .then(|| head.pp("lm_head").get(c.vocab_size, "bias"))
            .transpose()?;
        let embed_scale = c
            .layout
            .embed_scale
            .map(|s| Tensor::new(s as f32, embed_tokens.device())?.to_dtype(embed_tokens.dtype()))
            .transpose()?;
        Ok(Self {
            embed_tokens,
            layers,
            norm: Norm::load(c, vb.pp("norm"))?,
            embed_scale,
            lm_head,
            lm_head_bias,
            logit_scale: c.layout.logit_scale,
            final_softcap: c.layout.final_softcap,
        })
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// Width of the hidden states.
    pub fn hidden_size(&self) -> usize {
        self.embed_tokens.dims()[1]
    }

    pub fn vocab_size(&self) -> usize {
        self.embed_tokens.dims()[0]
    }

    /// Embeddings `[N, D]` of `ids` (checked to be below the vocabulary size).
    pub fn embed(&self, ids: &[u32]) -> candle_core::Result<Tensor> {
        let index = Tensor::from_vec(ids.to_vec(), ids.len(), self.embed_tokens.device())?;
        let e = self.embed_tokens.index_select(&index, 0)?;
        match &self.embed_scale {
            Some(s) => e.broadcast_mul(s),
            None => Ok(e),
        }
    }

    /// The layers over `x` `[B, T, D]`, queries and keys placed by `index`,
    /// extending `cache` when given. Returns the tapped entries of the
    /// `hidden_states` tuple (`L + 1` long; entry `L` is after the final
    /// norm) and, when every layer ran, the normed final state. Without a
    /// cache the layers past the deepest tap are skipped.
    pub fn forward(
        &self,
        x: Tensor,
        rope: &RopeAngles,
        index: &SeqIndex,
        cache: Option<&mut KvCache>,
        taps: &Taps,
    ) -> candle_core::Result<(Vec<Tensor>, Option<Tensor>)> {
        let ropes = LayerRopes {
            full: rope,
            sliding: rope,
        };
        self.forward_ropes(x, &ropes, index, cache, taps)
    }

    /// As [`Self::forward`], the sliding-window layers rotated by
    /// `ropes.sliding` and the others by `ropes.full`.
    pub fn forward_ropes(
        &self,
        x: Tensor,
        ropes: &LayerRopes,
        index: &SeqIndex,
        cache: Option<&mut KvCache>,
        taps: &Taps,
    ) -> candle_core::Result<(Vec<Tensor>, Option<Tensor>)> {
        self.forward_cross(x, ropes, index, cache, taps, None)
    }

    /// As [`Self::forward_ropes`], the cross-attention layers attending as
    /// `cross` says (a stack that has them needs it).
    pub fn forward_cross(
        &self,
        x: Tensor,
        ropes: &LayerRopes,
        index: &SeqIndex,
        cache: Option<&mut KvCache>,
        taps: &Taps,
        cross: Option<&CrossAttention>,
    ) -> candle_core::Result<(Vec<Tensor>, Option<Tensor>)> {
        let device = x.device().clone();
        // One mask per distinct window, shared by its layers.
        let mut windows: Vec<Option<usize>> = self.layers.iter().map(Block::window).collect();
        windows.sort_unstable();
        windows.dedup();
        let masks: Vec<(Option<usize>, CausalMask)> = windows
            .into_iter()
            .map(|w| (w, CausalMask::new(index, w, &device)))
            .collect();
        let self_attention =
            |layer: &Layer, x: &Tensor, past: Option<&(Tensor, Tensor)>| match masks
                .iter()
                .find(|(w, _)| *w == layer.window)
            {
                Some((_, mask)) => {
                    let rope = if layer.window.is_some() {
                        ropes.sliding
                    } else {
                        ropes.full
                    };
                    layer.forward(x, rope, mask, past)
                }
                None => candle_core::bail!("no mask for window {:?}", layer.window),
            };
        run_layers(
            &self.layers,
            x,
            cache,
            taps,
            |x| self.norm.forward(x),
            |_, block, x, past| match (block, cross) {
                (Block::CrossAttention(layer), Some(cross)) => layer.forward(x, cross, past),
                (Block::CrossAttention(_), None) => {
                    candle_core::bail!("a cross-attention layer without image states")
                }
                (Block::SelfAttention(layer), _) => self_attention(layer, x, past),
            },
        )
    }

    /// Width of the logits.
    pub fn logits_size(&self) -> usize {
        self.lm_head.dims()[0]
    }

    /// Logits `[N, vocab]` of final states `[N, D]` (after the norm).
    pub fn logits(&self, h: &Tensor) -> candle_core::Result<Tensor> {
        let logits = h.matmul(&self.lm_head.t()?)?;
        let logits = match &self.lm_head_bias {
            Some(b) => logits.broadcast_add(b)?,
            None => logits,
        };
        let logits = match self.logit_scale {
            Some(scale) => (logits * scale)?,
            None => logits,
        };
        match self.final_softcap {
            Some(cap) => (logits / cap)?.tanh()? * cap,
            None => Ok(logits),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask_rows(index: &SeqIndex, window: Option<usize>) -> Vec<Vec<Vec<bool>>> {
        let m = index.mask(window, &Device::Cpu).unwrap();
        let (b, _, t, _) = m.dims4().unwrap();
        let m = m.squeeze(1).unwrap().to_vec3::<f32>().unwrap();
        (0..b)
            .map(|r| {
                (0..t)
                    .map(|q| m[r][q].iter().map(|v| *v == 0.0).collect())
                    .collect()
            })
            .collect()
    }

    #[test]
    fn prompt_masks_are_causal_and_skip_padding() {
        let index = SeqIndex::prompt(&[3, 1], 3);
        let m = mask_rows(&index, None);
        assert_eq!(m[0][2], vec![true, true, true]);
        assert_eq!(m[0][0], vec![true, false, false]);
        // A padded query still sees its row's real keys, never padding.
        assert_eq!(m[1][2], vec![true, false, false]);
        let w = mask_rows(&index, Some(2));
        assert_eq!(w[0][2], vec![false, true, true]);
        // A padding query beyond the window of the row's last real key
        // still sees keys (not NaN).
        let index = SeqIndex::prompt(&[1, 4], 4);
        let w = mask_rows(&index, Some(2));
        assert_eq!(w[0][3], vec![true, false, false, false]);
        assert_eq!(w[1][3], vec![false, false, true, true]);
    }

    #[test]
    fn step_masks_place_generated_keys_after_each_rows_prompt() {
        // Rows of 2 and 4 prompt tokens padded to 4, at step 1: keys are the
        // padded prompt then two generated tokens.
        let index = SeqIndex::step(&[2, 4], 4, 1);
        assert_eq!(index.queries, vec![3, 5]);
        let m = mask_rows(&index, None);
        assert_eq!(m[0][0], vec![true, true, false, false, true, true]);
        assert_eq!(m[1][0], vec![true, true, true, true, true, true]);
        // A window of 3 at own index 3 sees own indices 1..=3.
        let w = mask_rows(&index, Some(3));
        assert_eq!(w[0][0], vec![false, true, false, false, true, true]);
    }

    #[test]
    fn blocks_see_ahead_within_themselves_and_the_window_still_bounds_behind() {
        // Row 0: own indices 1..4 one block; row 1 padded, no block.
        let index = SeqIndex::prompt(&[5, 3], 5).with_blocks(vec![vec![1..4], Vec::new()]);
        let m = mask_rows(&index, None);
        assert_eq!(m[0][0], vec![true, false, false, false, false]);
        assert_eq!(m[0][1], vec![true, true, true, true, false]);
        assert_eq!(m[0][4], vec![true, true, true, true, true]);
        assert_eq!(m[1][1], vec![true, true, false, false, false]);
        // AND(window 2, OR(causal, block)): query 3 sees 2..=3 behind, and
        // query 1 still sees ahead to 3.
        let w = mask_rows(&index, Some(2));
        assert_eq!(w[0][3], vec![false, false, true, true, false]);
        assert_eq!(w[0][1], vec![true, true, true, true, false]);
        // Sparing the blocks: query 3 sees its whole block, and only keys
        // outside it are bounded (query 4 still sees 3..=4 alone).
        let spared = index.sparing_blocks_from_window();
        let w = mask_rows(&spared, Some(2));
        assert_eq!(w[0][3], vec![false, true, true, true, false]);
        assert_eq!(w[0][4], vec![false, false, false, true, true]);
        assert_eq!(w[1][2], vec![false, true, true, false, false]);
    }

    #[test]
    fn inverse_frequencies_follow_the_rope_formula() {
        let f = inverse_frequencies(10000.0, 8);
        assert_eq!(f.len(), 4);
        assert!((f[0] - 1.0).abs() < 1e-7);
        assert!((f[1] - 0.1).abs() < 1e-6);
        assert!((f[3] - 0.001).abs() < 1e-8);
    }
}
