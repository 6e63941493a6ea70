//! `MllamaTextConfig`'s defaults and layout (Llama-3.2-Vision's text
//! model): Llama-3.1's blocks without biases, `head_dim` always
//! `hidden / heads`, RoPE theta 500000. Its cross-attention layers
//! (`cross_attention_layers`) are the family's to read: the decoder loads
//! them as another kind of layer (`decoder::DecoderExtras`).

use super::{Arch, Defaults, Layout, RawText};
use crate::models::decoder::{BlockLayout, Projections};
use crate::models::text::rope::RopeDefaults;

pub(super) const ARCH: Arch = Arch {
    model_types: &["mllama_text_model"],
    defaults: Defaults {
        vocab_size: 128256,
        hidden_size: 4096,
        intermediate_size: 14336,
        num_hidden_layers: 40,
        num_attention_heads: 32,
        num_key_value_heads: Some(8),
        max_position_embeddings: 131072,
        eos_token_ids: &[128001],
        reads_head_dim: false,
        rope: RopeDefaults {
            theta: 500000.0,
            ..RopeDefaults::PLAIN
        },
        ..Defaults::LLAMA
    },
    layout,
};

fn layout(t: &RawText, _: &serde_json::Value, layers: usize) -> Result<Layout, String> {
    Ok(Layout {
        block: BlockLayout::LLAMA,
        norm_eps: t.rms_norm_eps.unwrap_or(1e-5),
        qkv_bias: false,
        o_bias: false,
        mlp_bias: false,
        projections: Projections::Separate,
        sliding_windows: vec![None; layers],
        tie_word_embeddings: false,
    })
}
