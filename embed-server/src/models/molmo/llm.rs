//! Molmo's decoder (`model.transformer`): the Qwen2-style blocks of
//! Molmo-7B-D (pre-norm, GQA, qkv bias) and the OLMo-style blocks of
//! Molmo-7B-O (qk-norm, norm after attention and MLP), in the fused weight
//! layout of the released checkpoints (`att_proj` = `[q | k | v]`,
//! `ff_proj` = `[value | gate]`), with RoPE from `position_ids` and an
//! optional KV cache.
//!
//! candle-transformers' `qwen2` and `olmo` need the unfused weight names and
//! return only the last state, so the blocks are written here; its
//! `repeat_kv` expands the grouped key/value heads.

use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder};

use super::{LlmConfig, RopeImpl};
use crate::models::Taps;
use crate::models::attention::{Mask, attend};
pub(crate) use crate::models::decoder::KvCache;
use crate::models::decoder::{RmsNorm, run_layers};

/// `cos` / `sin` of every position below `max_position_embeddings`, `f32`.
struct Rope {
    cos: Tensor,
    sin: Tensor,
    style: RopeImpl,
}

impl Rope {
    fn new(c: &LlmConfig, device: &Device) -> candle_core::Result<Self> {
        let dim = c.head_dim();
        let inv_freq: Vec<f32> = (0..dim / 2)
            .map(|i| 1.0 / (c.rope_theta as f32).powf((2 * i) as f32 / dim as f32))
            .collect();
        let n = c.max_position_embeddings;
        let mut cos = Vec::with_capacity(n * dim / 2);
        let mut sin = Vec::with_capacity(n * dim / 2);
        for p in 0..n {
            for f in &inv_freq {
                let a = p as f32 * f;
                cos.push(a.cos());
                sin.push(a.sin());
            }
        }
        Ok(Self {
            cos: Tensor::from_vec(cos, (n, dim / 2), device)?,
            sin: Tensor::from_vec(sin, (n, dim / 2), device)?,
            style: c.rope_impl,
        })
    }

    /// `x` `[B, heads, T, hd]` at `positions` `[B, T]` (`u32`), in `f32`.
    fn apply(&self, x: &Tensor, positions: &Tensor) -> candle_core::Result<Tensor> {
        let (b, t) = positions.dims2()?;
        let flat = positions.flatten_all()?;
        let cos = self.cos.index_select(&flat, 0)?.reshape((b, t, ()))?;
        let sin = self.sin.index_select(&flat, 0)?.reshape((b, t, ()))?;
        let dtype = x.dtype();
        let x = x.to_dtype(DType::F32)?.contiguous()?;
        let y = match self.style {
            RopeImpl::Llama => candle_nn::rotary_emb::rope(&x, &cos, &sin)?,
            RopeImpl::Interleave => candle_nn::rotary_emb::rope_i(&x, &cos, &sin)?,
        };
        y.to_dtype(dtype)
    }
}

struct Block {
    attn_norm: RmsNorm,
    ff_norm: RmsNorm,
    q_norm: Option<RmsNorm>,
    k_norm: Option<RmsNorm>,
    att_proj: Linear,
    attn_out: Linear,
    ff_proj: Linear,
    ff_out: Linear,
    norm_after: bool,
    clip_qkv: Option<f64>,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl Block {
    fn load(c: &LlmConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = c.hidden_size;
        let hd = c.head_dim();
        let kv = c.kv_heads();
        let fused = d + 2 * kv * hd;
        let att_proj = if c.qkv_bias {
            candle_nn::linear(d, fused, vb.pp("att_proj"))?
        } else {
            candle_nn::linear_no_bias(d, fused, vb.pp("att_proj"))?
        };
        let eps = c.layer_norm_eps;
        let (q_norm, k_norm) = if c.attention_layer_norm {
            (
                Some(RmsNorm::load(d, eps, vb.pp("q_norm"))?),
                Some(RmsNorm::load(kv * hd, eps, vb.pp("k_norm"))?),
            )
        } else {
            (None, None)
        };
        let inner = c.intermediate_size / 2;
        Ok(Self {
            attn_norm: RmsNorm::load(d, eps, vb.pp("attn_norm"))?,
            ff_norm: RmsNorm::load(d, eps, vb.pp("ff_norm"))?,
            q_norm,
            k_norm,
            att_proj,
            attn_out: candle_nn::linear_no_bias(d, d, vb.pp("attn_out"))?,
            ff_proj: candle_nn::linear_no_bias(d, c.intermediate_size, vb.pp("ff_proj"))?,
            ff_out: candle_nn::linear_no_bias(inner, d, vb.pp("ff_out"))?,
            norm_after: c.norm_after,
            clip_qkv: c.clip_qkv,
            heads: c.num_attention_heads,
            kv_heads: kv,
            head_dim: hd,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        rope: &Rope,
        positions: &Tensor,
        mask: Option<&Tensor>,
        cache: Option<&(Tensor, Tensor)>,
    ) -> candle_core::Result<(Tensor, (Tensor, Tensor))> {
        let (b, t, d) = x.dims3()?;
        let attn_in = if self.norm_after {
            x.clone()
        } else {
            self.attn_norm.forward(x)?
        };
        let mut qkv = self.att_proj.forward(&attn_in)?;
        if let Some(clip) = self.clip_qkv {
            qkv = qkv.clamp(-clip, clip)?;
        }
        let kv_dim = self.kv_heads * self.head_dim;
        let mut q = qkv.narrow(D::Minus1, 0, d)?;
        let mut k = qkv.narrow(D::Minus1, d, kv_dim)?;
        let v = qkv.narrow(D::Minus1, d + kv_dim, kv_dim)?;
        if let (Some(qn), Some(kn)) = (&self.q_norm, &self.k_norm) {
            q = qn.forward(&q)?;
            k = kn.forward(&k)?;
        }
        let split = |y: Tensor, n: usize| {
            y.reshape((b, t, n, self.head_dim))?
                .transpose(1, 2)?
                .contiguous()
        };
        let q = rope.apply(&split(q, self.heads)?, positions)?;
        let mut k = rope.apply(&split(k, self.kv_heads)?, positions)?;
        let mut v = split(v, self.kv_heads)?;
        if let Some((pk, pv)) = cache {
            k = Tensor::cat(&[pk, &k], 2)?;
            v = Tensor::cat(&[pv, &v], 2)?;
        }
        let present = (k.clone(), v.clone());
        // Grouped-query attention: each key/value head serves `rep` queries.
        let rep = self.heads / self.kv_heads;
        let k = candle_transformers::utils::repeat_kv(k, rep)?;
        let v = candle_transformers::utils::repeat_kv(v, rep)?;
        let scale = (self.head_dim as f64).powf(-0.5);
        let mask = match mask {
            Some(m) => Mask::Additive(m),
            None => Mask::None,
        };
        let att = attend(&q, &k, &v, Some(scale), &mask)?
            .transpose(1, 2)?
            .reshape((b, t, d))?;
        let mut att = self.attn_out.forward(&att)?;
        if self.norm_after {
            att = self.attn_norm.forward(&att)?;
        }
        let h = (x + att)?;
        let ff_in = if self.norm_after {
            h.clone()
        } else {
            self.ff_norm.forward(&h)?
        };
        let ff = self.ff_proj.forward(&ff_in)?;
        let inner = ff.dim(D::Minus1)? / 2;
        let value = ff.narrow(D::Minus1, 0, inner)?;
        let gate = ff.narrow(D::Minus1, inner, inner)?;
        let mut ff = self.ff_out.forward(&(gate.silu()? * value)?)?;
        if self.norm_after {
            ff = self.ff_norm.forward(&ff)?;
        }
        Ok(((h + ff)?, present))
    }
}

pub(crate) struct Llm {
    /// `wte.embedding` `[embedding_size, D]`: the regular vocabulary.
    embedding: Tensor,
    /// `wte.new_embedding` `[additional_vocab_size, D]`: the image tokens.
    new_embedding: Tensor,
    blocks: Vec<Block>,
    ln_f: RmsNorm,
    /// `[vocab, D]`: `ff_out`, or the embedding when weights are tied.
    lm_head: Tensor,
    rope: Rope,
}

impl Llm {
    pub fn load(c: &LlmConfig, vb: VarBuilder, device: &Device) -> candle_core::Result<Self> {
        let d = c.hidden_size;
        let wte = vb.pp("wte");
        let embedding = wte.get((c.embedding_size(), d), "embedding")?;
        let new_embedding = wte.get((c.additional_vocab_size, d), "new_embedding")?;
        let blocks = (0..c.num_hidden_layers)
            .map(|i| Block::load(c, vb.pp("blocks").pp(i)))
            .collect::<candle_core::Result<_>>()?;
        let lm_head = if c.weight_tying {
            embedding.clone()
        } else {
            vb.get((c.embedding_size(), d), "ff_out.weight")?
        };
        Ok(Self {
            embedding,
            new_embedding,
            blocks,
            ln_f: RmsNorm::load(d, c.layer_norm_eps, vb.pp("ln_f"))?,
            lm_head,
            rope: Rope::new(c, device)?,
        })
    }

    pub fn num_layers(&self) -> usize {
        self.blocks.len()
    }

    /// Rows of the joint table `[embedding; new_embedding]` for `ids`
    /// `[B, T]` (`u32`, already checked to be in range): `[B, T, D]`.
    pub fn embed(&self, ids: &[u32], shape: (usize, usize)) -> candle_core::Result<Tensor> {
        let n = self.embedding.dim(0)? as u32;
        let dev = self.embedding.device();
        let main: Vec<u32> = ids.iter().map(|&i| if i < n { i } else { 0 }).collect();
        let new: Vec<u32> = ids.iter().map(|&i| i.saturating_sub(n)).collect();
        let is_new: Vec<u8> = ids.iter().map(|&i| u8::from(i >= n)).collect();
        let len = ids.len();
        let main = self
            .embedding
            .index_select(&Tensor::from_vec(main, len, dev)?, 0)?;
        let new = self
            .new_embedding
            .index_select(&Tensor::from_vec(new, len, dev)?, 0)?;
        let is_new = Tensor::from_vec(is_new, (len, 1), dev)?.broadcast_as(main.shape())?;
        is_new
            .where_cond(&new, &main)?
            .reshape((shape.0, shape.1, ()))
    }

    pub fn vocab_size(&self) -> usize {
        self.embedding.dims()[0] + self.new_embedding.dims()[0]
    }

    /// The blocks over embeddings `x` `[B, T, D]` at `positions` `[B, T]`,
    /// under an additive `mask` `[B, 1, T, past + T]` (or none: every query
    /// sees every key), extending `cache` when given. Returns the tapped
    /// entries of the `hidden_states` tuple (`L + 1` long; entry `L` is
    /// `ln_f` of the last block) and, when every block ran, that final
    /// state. Without a cache the blocks past the deepest tap are skipped.
    pub fn forward(
        &self,
        x: Tensor,
        positions: &Tensor,
        mask: Option<&Tensor>,
        cache: Option<&mut KvCache>,
        taps: &Taps,
    ) -> candle_core::Result<(Vec<Tensor>, Option<Tensor>)> {
        run_layers(
            &self.blocks,
            x,
            cache,
            taps,
            |x| self.ln_f.forward(x),
            |_, block, x, past| block.forward(x, &self.rope, positions, mask, past),
        )
    }

    /// Width of the logits (`embedding_size`).
    pub fn logits_size(&self) -> usize {
        self.lm_head.dims()[0]
    }

    /// Logits `[N, vocab]` of final hidden states `[N, D]` (after `ln_f`).
    pub fn logits(&self, h: &Tensor) -> candle_core::Result<Tensor> {
        h.matmul(&self.lm_head.t()?)
    }
}
