//! The Q-Former as transformers' `InstructBlipQFormerModel` computes it: a
//! BERT-style post-norm encoder over the learned query tokens followed by
//! the instruction's tokens (from the checkpoint's own BERT tokenizer).
//! Embeddings: the queries, then word + absolute position embeddings of the
//! instruction (positions count from its first token), all through one
//! LayerNorm. Each layer: self-attention over queries and instruction
//! (padding keys masked), `LayerNorm(dense(attention) + x)`; the query rows
//! alone then cross-attend to the image where `layer %
//! cross_attention_frequency == 0`; queries and instruction go through
//! their own feed-forwards (`intermediate_query`/`output_query` and
//! `intermediate`/`output`). The query rows of the last layer are the
//! output; the instruction's last feed-forward is never read, so it is
//! neither loaded nor run.

use candle_core::{Module, Tensor};
use candle_nn::{LayerNorm, VarBuilder};

use super::config::QFormerConfig;
use crate::models::Activation;
use crate::models::attention::{Mask, attend};
use crate::models::layers::{Attention, Linear, additive_mask};

/// `dense`, then `LayerNorm(· + residual)`: BERT's `SelfOutput` / `Output`.
struct PostNorm {
    dense: Linear,
    norm: LayerNorm,
}

impl PostNorm {
    fn load(vb: VarBuilder, inner: usize, c: &QFormerConfig) -> candle_core::Result<Self> {
        let h = c.hidden_size;
        Ok(Self {
            dense: candle_nn::linear(inner, h, vb.pp("dense"))?.into(),
            norm: candle_nn::layer_norm(h, c.layer_norm_eps, vb.pp("LayerNorm"))?,
        })
    }

    fn forward(&self, x: &Tensor, residual: &Tensor) -> candle_core::Result<Tensor> {
        self.norm.forward(&(self.dense.forward(x)? + residual)?)
    }
}

/// `intermediate*.dense`, the activation, and `output*`'s post-norm.
struct FeedForward {
    intermediate: Linear,
    act: Activation,
    output: PostNorm,
}

impl FeedForward {
    fn load(vb: VarBuilder, suffix: &str, c: &QFormerConfig) -> candle_core::Result<Self> {
        let (h, i) = (c.hidden_size, c.intermediate_size);
        Ok(Self {
            intermediate: candle_nn::linear(h, i, vb.pp(format!("intermediate{suffix}.dense")))?
                .into(),
            act: c.hidden_act,
            output: PostNorm::load(vb.pp(format!("output{suffix}")), i, c)?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.act.forward(&self.intermediate.forward(x)?)?;
        self.output.forward(&h, x)
    }
}

/// The queries attending to the image features (`crossattention`): keys
/// and values project from the tower's width; no mask (every image token
/// is real).
struct CrossAttention {
    query: Linear,
    key: Linear,
    value: Linear,
    output: PostNorm,
    num_heads: usize,
    head_dim: usize,
}

impl CrossAttention {
    fn load(vb: VarBuilder, c: &QFormerConfig) -> candle_core::Result<Self> {
        let (h, e) = (c.hidden_size, c.encoder_hidden_size);
        let attn = vb.pp("attention");
        Ok(Self {
            query: candle_nn::linear(h, h, attn.pp("query"))?.into(),
            key: candle_nn::linear(e, h, attn.pp("key"))?.into(),
            value: candle_nn::linear(e, h, attn.pp("value"))?.into(),
            output: PostNorm::load(vb.pp("output"), h, c)?,
            num_heads: c.num_attention_heads,
            head_dim: c.head_dim(),
        })
    }

    /// `x` `[B, Q, H]` over `image` `[B, N, E]`.
    fn forward(&self, x: &Tensor, image: &Tensor) -> candle_core::Result<Tensor> {
        let (b, q, _) = x.dims3()?;
        let n = image.dim(1)?;
        let (heads, hd) = (self.num_heads, self.head_dim);
        let split = |t: Tensor, len: usize| {
            t.reshape((b, len, heads, hd))?
                .transpose(1, 2)?
                .contiguous()
        };
        let qs = split(self.query.forward(x)?, q)?;
        let ks = split(self.key.forward(image)?, n)?;
        let vs = split(self.value.forward(image)?, n)?;
        let scale = (hd as f64).powf(-0.5);
        let ctx = attend(&qs, &ks, &vs, Some(scale), &Mask::None)?
            .transpose(1, 2)?
            .reshape((b, q, heads * hd))?;
        self.output.forward(&ctx, x)
    }
}

/// One `encoder.layer.{i}`.
struct QFormerLayer {
    /// `attention.attention` with `attention.output.dense` as its out
    /// projection; `self_norm` is `attention.output.LayerNorm`.
    self_attention: Attention,
    self_norm: LayerNorm,
    cross_attention: Option<CrossAttention>,
    /// The instruction's feed-forward; `None` in the last layer.
    text: Option<FeedForward>,
    query: FeedForward,
}

impl QFormerLayer {
    fn load(vb: VarBuilder, c: &QFormerConfig, index: usize) -> candle_core::Result<Self> {
        let h = c.hidden_size;
        let attn = vb.pp("attention.attention");
        let linear = |name: &str| candle_nn::linear(h, h, attn.pp(name));
        let output = vb.pp("attention.output");
        let last = index + 1 == c.num_hidden_layers;
        Ok(Self {
            self_attention: Attention::new(
                linear("query")?,
                linear("key")?,
                linear("value")?,
                candle_nn::linear(h, h, output.pp("dense"))?,
                c.num_attention_heads,
                c.head_dim(),
            )?,
            self_norm: candle_nn::layer_norm(h, c.layer_norm_eps, output.pp("LayerNorm"))?,
            cross_attention: c
                .has_cross_attention(index)
                .then(|| CrossAttention::load(vb.pp("crossattention"), c))
                .transpose()?,
            text: (!last)
                .then(|| FeedForward::load(vb.clone(), "", c))
                .transpose()?,
            query: FeedForward::load(vb, "_query", c)?,
        })
    }

    /// `x` `[B, Q + L, H]` (queries first), `mask` the additive key mask;
    /// the instruction's rows are dropped where the layer has no
    /// feed-forward for them.
    fn forward(
        &self,
        x: &Tensor,
        mask: &Tensor,
        image: &Tensor,
        queries: usize,
    ) -> candle_core::Result<Tensor> {
        let a = self
            .self_norm
            .forward(&(self.self_attention.forward(x, Some(mask))? + x)?)?;
        let mut q = a.narrow(1, 0, queries)?;
        if let Some(cross) = &self.cross_attention {
            q = cross.forward(&q, image)?;
        }
        let q = self.query.forward(&q)?;
        let text_len = a.dim(1)? - queries;
        match &self.text {
            Some(text) if text_len > 0 => {
                let t = text.forward(&a.narrow(1, queries, text_len)?)?;
                Tensor::cat(&[&q, &t], 1)
            }
            _ => Ok(q),
        }
    }
}

/// The Q-Former with the model's `query_tokens`.
pub struct QFormer {
    query_tokens: Tensor,
    word_embeddings: Tensor,
    position_embeddings: Tensor,
    layernorm: LayerNorm,
    layers: Vec<QFormerLayer>,
    config: QFormerConfig,
}

impl QFormer {
    /// The Q-Former under `vb` (`qformer`) and `query_tokens` `[1, Q, H]`.
    pub fn load(
        vb: VarBuilder,
        query_tokens: Tensor,
        c: &QFormerConfig,
    ) -> candle_core::Result<Self> {
        let h = c.hidden_size;
        let emb = vb.pp("embeddings");
        let layers = vb.pp("encoder.layer");
        Ok(Self {
            query_tokens,
            word_embeddings: emb.get((c.vocab_size, h), "word_embeddings.weight")?,
            position_embeddings: emb
                .get((c.max_position_embeddings, h), "position_embeddings.weight")?,
            layernorm: candle_nn::layer_norm(h, c.layer_norm_eps, emb.pp("layernorm"))?,
            layers: (0..c.num_hidden_layers)
                .map(|i| QFormerLayer::load(layers.pp(i), c, i))
                .collect::<candle_core::Result<_>>()?,
            config: c.clone(),
        })
    }

    /// The query outputs `[B, Q, H]` of each row's instruction ids
    /// (`qformer_input_ids`, at most `max_position_embeddings` each, every
    /// id below the vocabulary size) over its image features `image`
    /// `[B, N, E]`; the instructions are right-padded and masked, so a row
    /// equals itself alone.
    pub fn forward(&self, ids: &[&[u32]], image: &Tensor) -> candle_core::Result<Tensor> {
        let device = image.device();
        let b = ids.len();
        let (_, q, h) = self.query_tokens.dims3()?;
        let l = ids.iter().map(|i| i.len()).max().unwrap_or(0);
        if l > self.config.max_position_embeddings {
            candle_core::bail!(
                "{l} Q-Former tokens: it has {} positions",
                self.config.max_position_embeddings
            );
        }
        let queries = self.query_tokens.broadcast_as((b, q, h))?;
        let x = if l == 0 {
            queries.contiguous()?
        } else {
            let padded: Vec<u32> = ids
                .iter()
                .flat_map(|row| {
                    row.iter()
                        .copied()
                        .chain(std::iter::repeat_n(0, l - row.len()))
                })
                .collect();
            let index = Tensor::from_vec(padded, b * l, device)?;
            let words = self
                .word_embeddings
                .index_select(&index, 0)?
                .reshape((b, l, h))?;
            let text = words.broadcast_add(&self.position_embeddings.narrow(0, 0, l)?)?;
            Tensor::cat(&[&queries, &text], 1)?
        };
        let mut x = self.layernorm.forward(&x)?;
        let keep: Vec<u8> = ids
            .iter()
            .flat_map(|row| {
                std::iter::repeat_n(1u8, q + row.len()).chain(std::iter::repeat_n(0, l - row.len()))
            })
            .collect();
        let mask = additive_mask(&Tensor::from_vec(keep, (b, q + l), device)?, false)?;
        for layer in &self.layers {
            x = layer.forward(&x, &mask, image, q)?;
        }
        x.narrow(1, 0, q)
    }
}
