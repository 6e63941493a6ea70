//! SAIL (ByteDance-Seed/SAIL-7B), a single transformer for vision and
//! language run by custom code (GitHub ByteDance-Seed/SAIL's
//! `modeling_sail.py` and `example.py`), not a transformers class.
//!
//! There is no vision encoder: the image is cut into raw patches
//! ([`processor`]), and `model.vis_embed` (one bias-free linear layer) adds
//! each patch to the embedding of its `<vpatch>` token. The decoder is
//! Mistral's ([`crate::models::text`], on the shared one) rotated by 3-D
//! M-RoPE with sections 0/32/32 (the image's patches at `(start, start +
//! row, start + col)`, text after it resuming past the grid's longer side),
//! and the image block (`<vision>` ... `</vision>`) attends bidirectionally,
//! as example.py's prefix mask has it: that pass has no sliding window, so
//! the block's tokens see each other whatever the window, which bounds only
//! what the text sees behind it.
//!
//! The checkpoint's `config.json` is a plain `mistral` one: the registry
//! sends every `mistral` checkpoint here, and [`Sail::load`] tells a SAIL
//! checkpoint by its `model.vis_embed.weight`, refusing a text-only Mistral.
//! Weights keep the checkpoint's names (`model.embed_tokens`,
//! `model.layers.*`, `model.vis_embed`, `model.norm`, `lm_head`).

mod config;
mod processor;

use std::ops::Range;
use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder};
use image::DynamicImage;

pub use config::{HEAD_DIM, MROPE_SECTION, SailConfig};
pub use processor::{MAX_PATCHES, SailImage, SailPrompter, image_patches, resized_size};

use super::chat_vlm::{ChatLm, ChatVlm};
use super::decoder::{Decoder, RopeAngles};
use super::text::generation_eos;
use super::text::rope::{mrope_angles, mrope_positions};
use super::weights::LazySafetensors;
use super::{ImageMarkers, ImageSize, ModelError, ModelInfo, Result, read_config};

/// The weight that makes a `mistral` checkpoint SAIL's.
const VIS_EMBED: &str = "model.vis_embed.weight";

/// One item, processed.
#[derive(Debug, Clone)]
pub struct SailInput {
    /// The prompt's ids, the image block first.
    pub input_ids: Vec<u32>,
    /// `(t, h, w)` M-RoPE position of every id.
    pub positions: Vec<[u32; 3]>,
    /// The position of the first generated token (`max + 1`).
    pub next_position: u32,
    pub image: SailImage,
}

impl SailInput {
    pub fn seq_len(&self) -> usize {
        self.input_ids.len()
    }

    /// `<vision>`, the patches and `</vision>`: example.py's prefix.
    pub fn image_block(&self) -> Range<usize> {
        0..self.image.num_patches() + 2
    }
}

/// A loaded SAIL checkpoint.
pub struct Sail {
    config: SailConfig,
    prompter: SailPrompter,
    vis_embed: Linear,
    lm: ChatLm,
    inv_freq: Vec<f32>,
    info: ModelInfo,
}

impl Sail {
    pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        let config = read_config(dir, SailConfig::from_value)?;
        let lazy = LazySafetensors::open(dir)?;
        if !lazy.names().any(|n| n == VIS_EMBED) {
            return Err(ModelError::Config {
                path: dir.to_path_buf(),
                message: format!(
                    "a `mistral` checkpoint without `{VIS_EMBED}` is a text-only Mistral, which is not served; SAIL's is"
                ),
            });
        }
        let prompter = SailPrompter::load(dir)?;
        let vb = VarBuilder::from_backend(Box::new(lazy), dtype, device.clone());
        let d = config.text.decoder.hidden_size;
        let vis_embed =
            candle_nn::linear_no_bias(config.patch_values(), d, vb.pp("model.vis_embed"))?;
        let decoder = Decoder::load(&config.text.decoder, vb.pp("model"), vb.clone())?;
        let vocab = decoder.vocab_size();
        for (token, id) in [
            ("<vision>", prompter.begin_id),
            ("<vpatch>", prompter.patch_id),
            ("</vision>", prompter.end_id),
        ] {
            if id as usize >= vocab {
                return Err(ModelError::Config {
                    path: dir.to_path_buf(),
                    message: format!("`{token}` (id {id}) is outside the vocabulary of {vocab}"),
                });
            }
        }
        let eos = generation_eos(dir)?.unwrap_or_else(|| config.text.eos_token_ids.clone());
        let parameters = config.parameter_count();
        tracing::info!(
            parameters,
            gib = (parameters * dtype.size_in_bytes()) as f64 / (1u64 << 30) as f64,
            "SAIL weights"
        );
        // The largest square image: the patch cap's side.
        let p = config.vision_patch_size;
        let side = ((MAX_PATCHES as f64).sqrt() as usize * p) as u32;
        let (w, h) = resized_size(side, side, p)?;
        let info = ModelInfo {
            model_type: config.model_type.clone(),
            hidden_size: d,
            num_hidden_states: decoder.num_layers() + 1,
            image_size: ImageSize {
                height: h as usize,
                width: w as usize,
            },
            num_image_tokens: (h as usize / p) * (w as usize / p) + 2,
            promptable: true,
            text_only: false,
            has_text_tower: false,
            text: None,
            can_generate: true,
            otter: None,
            lora: None,
        };
        let max_positions = config.text.max_position_embeddings;
        Ok(Self {
            inv_freq: config.text.inverse_frequencies(),
            config,
            prompter,
            vis_embed,
            lm: ChatLm {
                decoder,
                eos,
                max_positions,
                device: device.clone(),
                dtype,
            },
            info,
        })
    }

    pub fn config(&self) -> &SailConfig {
        &self.config
    }

    /// The processor's outputs for one image and prompt (CPU only).
    pub fn process(&self, image: &DynamicImage, prompt: &str) -> Result<SailInput> {
        let image = image_patches(image, self.config.vision_patch_size)?;
        let input_ids = self.prompter.ids(prompt, image.num_patches())?;
        let (positions, next_position) =
            mrope_positions(&input_ids, self.prompter.patch_id, &[image.grid])?;
        Ok(SailInput {
            input_ids,
            positions,
            next_position,
            image,
        })
    }

    fn check(&self, item: &SailInput) -> Result<()> {
        let vocab = self.lm.decoder.vocab_size();
        if let Some(id) = item.input_ids.iter().find(|&&i| i as usize >= vocab) {
            return Err(ModelError::InvalidInput(format!(
                "token id {id} outside the vocabulary of {vocab}"
            )));
        }
        let n = item.image.num_patches();
        if item.image.pixel_values.dims() != [n, self.config.patch_values()]
            || item.positions.len() != item.input_ids.len()
            || item.input_ids.len() <= n + 2
        {
            return Err(ModelError::InvalidInput(format!(
                "pixel values {:?} do not fit the grid {:?}",
                item.image.pixel_values.dims(),
                item.image.grid
            )));
        }
        Ok(())
    }

    /// M-RoPE angles `[B, T, hd/2]` of `positions` (row-major `B x T`).
    fn mrope(&self, positions: &[[u32; 3]], b: usize, t: usize) -> Result<RopeAngles> {
        Ok(mrope_angles(
            &self.inv_freq,
            MROPE_SECTION,
            positions,
            b,
            t,
            &self.lm.device,
        )?)
    }

    /// Embeddings (hidden state 0) of a right-padded batch: each `<vpatch>`
    /// token's embedding plus its patch through `vis_embed`; and the rotary
    /// angles.
    fn embed_batch(&self, batch: &[&SailInput]) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        if batch.is_empty() {
            return Err(ModelError::InvalidInput("empty batch".into()));
        }
        for item in batch {
            self.check(item)?;
        }
        let (device, dtype) = (&self.lm.device, self.lm.dtype);
        let s = batch.iter().map(|i| i.seq_len()).max().unwrap_or(0);
        let mut rows = Vec::with_capacity(batch.len());
        let mut positions = Vec::with_capacity(batch.len() * s);
        for item in batch {
            let ids = &item.input_ids;
            let n = item.image.num_patches();
            let text = self.lm.decoder.embed(ids)?.to_dtype(dtype)?;
            let patches = item.image.pixel_values.to_device(device)?.to_dtype(dtype)?;
            let patches = (text.narrow(0, 1, n)? + self.vis_embed.forward(&patches)?)?;
            let rest = ids.len() - n - 1;
            let row = Tensor::cat(
                &[text.narrow(0, 0, 1)?, patches, text.narrow(0, n + 1, rest)?],
                0,
            )?;
            rows.push(row.pad_with_zeros(0, 0, s - ids.len())?);
            positions.extend_from_slice(&item.positions);
            positions.extend(std::iter::repeat_n([0u32; 3], s - ids.len()));
        }
        let x = Tensor::stack(&rows, 0)?;
        let rope = self.mrope(&positions, batch.len(), s)?;
        let lengths = batch.iter().map(|i| i.seq_len()).collect();
        Ok((x, rope, lengths))
    }
}

impl ChatVlm for Sail {
    type Input = SailInput;

    fn markers(&self) -> &ImageMarkers {
        self.prompter.markers()
    }

    fn lm(&self) -> &ChatLm {
        &self.lm
    }

    fn model_info(&self) -> &ModelInfo {
        &self.info
    }

    fn process(&self, image: &DynamicImage, prompt: &str) -> Result<SailInput> {
        Sail::process(self, image, prompt)
    }

    fn seq_len(input: &SailInput) -> usize {
        input.seq_len()
    }

    fn embed_prompts(&self, batch: &[&SailInput]) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        self.embed_batch(batch)
    }

    fn step_angles(&self, rows: &[&SailInput], step: usize) -> Result<RopeAngles> {
        // After the prompt every axis advances together.
        let positions: Vec<[u32; 3]> = rows
            .iter()
            .map(|r| [r.next_position + step as u32; 3])
            .collect();
        self.mrope(&positions, rows.len(), 1)
    }

    fn attention_blocks(&self, rows: &[&SailInput]) -> Vec<Vec<Range<usize>>> {
        rows.iter().map(|r| vec![r.image_block()]).collect()
    }

    fn blocks_outrun_window(&self) -> bool {
        true
    }
}
