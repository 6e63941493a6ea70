//! Model families: image + prompt to hidden states.
//!
//! Every family implements [`EmbedModel`] ([`family`]). Hidden states come
//! back as the whole `hidden_states` tuple that transformers returns with
//! `output_hidden_states=True`: entry 0 is the embeddings output (for CLIP
//! after `pre_layrnorm`, the input of the first encoder layer), entry `i` the
//! output of encoder layer `i`, and the last entry is the last layer's output
//! BEFORE the final LayerNorm (`post_layernorm`, `final_layer_norm`,
//! `layernorm`), which transformers applies only to `last_hidden_state`.
//!
//! This file only declares the modules and re-exports the vocabulary
//! ([`family`], [`error`], [`checkpoint`]); which `config.json` loads which
//! family is [`crate::registry`]'s table.

mod activation;
pub mod attention;
pub mod aya_vision;
pub mod chat;
mod chat_jinja;
mod chat_vlm;
mod checkpoint;
pub mod clip;
mod cpu_ops;
pub mod decoder;
pub mod dinov2;
mod error;
mod family;
pub mod gemma3;
pub mod greedy;
pub mod instructblip;
pub mod internvl;
pub mod janus;
mod layers;
pub mod llava;
pub mod lora;
mod markers;
pub mod mllama;
pub mod molmo;
pub mod moondream;
pub mod otter;
pub mod phi4_mm;
pub mod pixtral;
pub mod qwen2_vl;
pub mod sa2va;
pub mod sail;
pub mod siglip;
pub mod smolvlm;
pub mod t5;
pub mod text;
mod tokenizer;
pub mod towers;
pub mod vlm;
pub(crate) mod weights;

pub use activation::Activation;
pub use chat_vlm::{ChatLm, ChatVlm};
pub(crate) use checkpoint::{load_weights, parse_config, read_config, read_json, weight_files};
pub use error::{ModelError, Result};
pub use family::{
    Answer, BatchHiddenStates, EmbedModel, ImageSize, ModelInfo, OtterInfo, Prepared, SourceRule,
    Taps, TextPadding, TextTowerInfo, Tower,
};
pub(crate) use family::{
    expect_language, image_and_prompt, language_item, load_processor, no_text_tower,
    prepare_pixels, run_tapped,
};
pub use markers::ImageMarkers;
pub use tokenizer::TextBatch;

#[cfg(test)]
mod test_support;
