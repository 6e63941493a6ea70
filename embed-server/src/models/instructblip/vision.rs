//! The EVA / BLIP vision tower as transformers' `InstructBlipVisionModel`
//! computes it: the patch convolution (with bias), a class token before
//! the patches, learned absolute positions (no pre-norm), CLIP's pre-norm
//! encoder layers with q, k, v fused into one `qkv` and the out projection
//! named `projection` ([`EncoderLayer::load_fused`]), then `post_layernorm`
//! over every token: the `image_embeds` the Q-Former cross-attends to.
//! Images reach it at its `image_size`, so the positions are never
//! interpolated.

use candle_core::{Module, Tensor};
use candle_nn::{LayerNorm, VarBuilder};

use super::config::BlipVisionConfig;
use crate::models::layers::{EncoderDims, EncoderLayer, PatchEmbed};

pub struct BlipVisionTower {
    patch_embedding: PatchEmbed,
    class_embedding: Tensor,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    post_layernorm: LayerNorm,
}

impl BlipVisionTower {
    /// The tower under `vb` (`vision_model`).
    pub fn load(vb: VarBuilder, c: &BlipVisionConfig) -> candle_core::Result<Self> {
        let d = c.hidden_size;
        let emb = vb.pp("embeddings");
        let g = c.grid();
        let dims = EncoderDims {
            hidden_size: d,
            intermediate_size: c.intermediate_size,
            num_attention_heads: c.num_attention_heads,
            layer_norm_eps: c.layer_norm_eps,
            hidden_act: c.hidden_act,
        };
        let layers = vb.pp("encoder.layers");
        Ok(Self {
            patch_embedding: PatchEmbed::load(
                emb.pp("patch_embedding"),
                3,
                d,
                (c.patch_size, c.patch_size),
                true,
            )?,
            class_embedding: emb.get((1, 1, d), "class_embedding")?,
            position_embedding: emb.get((1, g * g + 1, d), "position_embedding")?,
            layers: (0..c.num_hidden_layers)
                .map(|i| EncoderLayer::load_fused(layers.pp(i), dims, c.qkv_bias))
                .collect::<candle_core::Result<_>>()?,
            post_layernorm: candle_nn::layer_norm(d, c.layer_norm_eps, vb.pp("post_layernorm"))?,
        })
    }

    /// `last_hidden_state` `[B, 1 + patches, D]` of `pixels` `[B, 3, s, s]`:
    /// the last layer's output through `post_layernorm`.
    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let patches = self.patch_embedding.forward(pixels)?;
        let (b, _, d) = patches.dims3()?;
        let cls = self.class_embedding.broadcast_as((b, 1, d))?;
        let x = Tensor::cat(&[&cls, &patches], 1)?.broadcast_add(&self.position_embedding)?;
        let state = self
            .layers
            .iter()
            .try_fold(x, |x, layer| layer.forward(&x, None))?;
        self.post_layernorm.forward(&state)
    }
}
