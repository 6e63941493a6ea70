//! Molmo's image encoder (`model.vision_backbone.image_vit`): a CLIP
//! ViT-L/14-336 that takes crops already cut into flattened patches.
//!
//! Not candle-transformers' `clip`: Molmo reads two inner blocks
//! (`vit_layers`) and feeds pre-cut patches, which its encoder cannot do.

use candle_core::{Module, Tensor};
use candle_nn::{LayerNorm, Linear, VarBuilder};

use super::VisionConfig;
use crate::models::Activation;
use crate::models::layers::Attention;

/// `resblocks.{i}`: pre-norm attention and MLP, each with a residual.
struct ResBlock {
    attention_norm: LayerNorm,
    attention: Attention,
    ffn_norm: LayerNorm,
    w1: Linear,
    w2: Linear,
    act: Activation,
}

impl ResBlock {
    fn load(c: &VisionConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let e = c.image_emb_dim;
        let inner = c.image_num_heads * c.image_head_dim;
        let attn = vb.pp("attention");
        let ff = vb.pp("feed_forward");
        Ok(Self {
            attention_norm: candle_nn::layer_norm(e, c.image_norm_eps, vb.pp("attention_norm"))?,
            attention: Attention::new(
                candle_nn::linear(e, inner, attn.pp("wq"))?,
                candle_nn::linear(e, inner, attn.pp("wk"))?,
                candle_nn::linear(e, inner, attn.pp("wv"))?,
                candle_nn::linear(inner, e, attn.pp("wo"))?,
                c.image_num_heads,
                c.image_head_dim,
            )?,
            ffn_norm: candle_nn::layer_norm(e, c.image_norm_eps, vb.pp("ffn_norm"))?,
            w1: candle_nn::linear(e, c.image_mlp_dim, ff.pp("w1"))?,
            w2: candle_nn::linear(c.image_mlp_dim, e, ff.pp("w2"))?,
            act: c.image_mlp_activations,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = (x + self
            .attention
            .forward(&self.attention_norm.forward(x)?, None)?)?;
        let h = self.ffn_norm.forward(&x)?;
        let h = self.w2.forward(&self.act.forward(&self.w1.forward(&h)?)?)?;
        x + h
    }
}

pub(crate) struct VisionTransformer {
    patch_embedding: Linear,
    class_embedding: Tensor,
    positional_embedding: Tensor,
    pre_ln: LayerNorm,
    blocks: Vec<ResBlock>,
}

impl VisionTransformer {
    /// Loads only the blocks up to the deepest one `needed` (block indices):
    /// later blocks cannot change the features Molmo uses.
    pub fn load(c: &VisionConfig, needed: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let e = c.image_emb_dim;
        let patch_dim = c.image_patch_size * c.image_patch_size * 3;
        let blocks = (0..=needed)
            .map(|i| ResBlock::load(c, vb.pp("transformer.resblocks").pp(i)))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self {
            patch_embedding: candle_nn::linear_no_bias(patch_dim, e, vb.pp("patch_embedding"))?,
            class_embedding: vb.get(e, "class_embedding")?,
            positional_embedding: vb.get((c.image_num_pos, e), "positional_embedding")?,
            pre_ln: candle_nn::layer_norm(e, c.image_norm_eps, vb.pp("pre_ln"))?,
            blocks,
        })
    }

    /// Crops `[N, patches, patch_dim]` to the pre-LN embeddings and the
    /// output of every loaded block, each `[N, 1 + patches, E]`.
    pub fn forward(&self, crops: &Tensor) -> candle_core::Result<(Tensor, Vec<Tensor>)> {
        let (n, _, _) = crops.dims3()?;
        let x = self.patch_embedding.forward(crops)?;
        let e = self.class_embedding.dim(0)?;
        let cls = self
            .class_embedding
            .reshape((1, 1, e))?
            .broadcast_as((n, 1, e))?
            .to_dtype(x.dtype())?;
        let x = Tensor::cat(&[&cls, &x], 1)?;
        let x = x.broadcast_add(&self.positional_embedding.unsqueeze(0)?)?;
        let embed = self.pre_ln.forward(&x)?;
        let mut outputs: Vec<Tensor> = Vec::with_capacity(self.blocks.len());
        for block in &self.blocks {
            let next = block.forward(outputs.last().unwrap_or(&embed))?;
            outputs.push(next);
        }
        Ok((embed, outputs))
    }
}
