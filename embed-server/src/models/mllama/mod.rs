//! Llama-3.2-Vision (`mllama`, `MllamaForConditionalGeneration`): the image
//! tiled by [`processor`], the tiled vision model of [`vision`], a linear
//! projector, and a Llama-3.1 decoder (RoPE `llama3`) whose
//! `cross_attention_layers` attend to the projected image states instead
//! of to the sequence (the shared decoder's cross-attention layer kind).
//! Images do not enter the sequence: the template's single `<|image|>` is
//! an ordinary embedded id (the table has 8 rows past the head's
//! vocabulary). Queries from the image token on see the image's real
//! tiles; the ones before it attend to every image state alike (their
//! additive mask zeroed, as transformers' `cross_attention_mask *=
//! full_text_row_masked_out_mask` leaves it) and lose the cross layers' MLP
//! branch. Answers continue with the prompt's last row of that mask. Every
//! layer, cross-attention ones included, is an entry of `hidden_states`.

mod config;
mod processor;
mod vision;

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::Linear;
use image::DynamicImage;

pub use config::{MllamaConfig, MllamaVisionConfig};
pub use processor::{MllamaImage, MllamaProcessor, supported_aspect_ratios};

use super::chat::{ImagePrompter, ImageSlot, ImageText};
use super::chat_vlm::{ChatLm, ChatVlm};
use super::decoder::{CrossAttention, Decoder, RopeAngles};
use super::text::generation_eos;
use super::{ImageMarkers, ImageSize, ModelError, ModelInfo, Result, read_config, vlm};
use vision::VisionModel;

/// One item, processed.
#[derive(Debug, Clone)]
pub struct MllamaInput {
    /// The rendered prompt's ids, one `<|image|>` among them.
    pub input_ids: Vec<u32>,
    pub image: MllamaImage,
    /// Where the image token sits: queries from here on see the image.
    pub image_at: usize,
}

/// A loaded Mllama checkpoint.
pub struct Mllama {
    config: MllamaConfig,
    processor: MllamaProcessor,
    prompter: ImagePrompter,
    vision: VisionModel,
    projector: Linear,
    lm: ChatLm,
    inv_freq: Vec<f32>,
    info: ModelInfo,
}

impl Mllama {
    pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        let config = read_config(dir, MllamaConfig::from_value)?;
        let processor = MllamaProcessor::load(dir)?;
        let fail = |message: String| ModelError::Config {
            path: dir.to_path_buf(),
            message,
        };
        let v = &config.vision;
        if processor.tile as usize != v.image_size {
            return Err(fail(format!(
                "the processor makes {} px tiles; the vision model takes {} px",
                processor.tile, v.image_size
            )));
        }
        if processor.max_image_tiles != v.max_num_tiles {
            return Err(fail(format!(
                "the processor makes up to {} tiles; the vision model takes {}",
                processor.max_image_tiles, v.max_num_tiles
            )));
        }
        let ids = supported_aspect_ratios(processor.max_image_tiles).len();
        if ids > v.supported_aspect_ratios.len() {
            return Err(fail(format!(
                "the processor gives {ids} aspect ratios; the vision model embeds {}",
                v.supported_aspect_ratios.len()
            )));
        }
        let mut prompter = ImagePrompter::load(dir, config.image_token_id, ImageSlot::Token)?;
        // The template writes `<|begin_of_text|>` itself, so the processor
        // tokenises without special tokens (`apply_chat_template` does).
        prompter.set_special_tokens(false);
        let probe = prompter.ids("Describe the image.", &ImageText::Repeated(1))?;
        if probe.first() != Some(&config.bos_token_id) {
            return Err(fail(
                "the chat template must begin with the tokenizer's BOS, as the released one does"
                    .into(),
            ));
        }
        let vb = vlm::weights(dir, "patch_embedding.weight", device, dtype)?;
        let vision = VisionModel::load(&config.vision, vb.pp("model.vision_tower"))?;
        let projector = candle_nn::linear(
            config.vision.vision_output_dim,
            config.text.decoder.hidden_size,
            vb.pp("model.multi_modal_projector"),
        )?;
        let decoder = Decoder::load_with(
            &config.text.decoder,
            &config.extras,
            vb.pp("model.language_model"),
            vb.clone(),
        )?;
        let eos = generation_eos(dir)?.unwrap_or_else(|| config.text.eos_token_ids.clone());
        let parameters = config.parameter_count();
        tracing::info!(
            model_type = "mllama",
            parameters,
            gib = (parameters * dtype.size_in_bytes()) as f64 / (1u64 << 30) as f64,
            "weights"
        );
        let side = config.vision.image_size;
        let info = ModelInfo {
            model_type: "mllama".into(),
            hidden_size: config.text.decoder.hidden_size,
            num_hidden_states: decoder.num_layers() + 1,
            image_size: ImageSize {
                height: side,
                width: side,
            },
            num_image_tokens: 1,
            promptable: true,
            text_only: false,
            has_text_tower: false,
            text: None,
            can_generate: true,
            otter: None,
            lora: None,
        };
        Ok(Self {
            inv_freq: config.text.inverse_frequencies(),
            lm: ChatLm {
                decoder,
                eos,
                max_positions: config.text.max_position_embeddings,
                device: device.clone(),
                dtype,
            },
            config,
            processor,
            prompter,
            vision,
            projector,
            info,
        })
    }

    pub fn config(&self) -> &MllamaConfig {
        &self.config
    }

    pub fn processor(&self) -> &MllamaProcessor {
        &self.processor
    }

    /// The processor's outputs for one image and prompt (CPU only).
    pub fn process(&self, image: &DynamicImage, prompt: &str) -> Result<MllamaInput> {
        let image = self.processor.process(image)?;
        let input_ids = self.prompter.ids(prompt, &ImageText::Repeated(1))?;
        let token = self.config.image_token_id;
        let at: Vec<usize> = input_ids
            .iter()
            .enumerate()
            .filter(|&(_, &id)| id == token)
            .map(|(i, _)| i)
            .collect();
        match at.as_slice() {
            [image_at] => Ok(MllamaInput {
                image_at: *image_at,
                input_ids,
                image,
            }),
            _ => Err(ModelError::InvalidInput(format!(
                "the prompt holds {} image tokens; one image takes one",
                at.len()
            ))),
        }
    }

    /// The projected image states `[B, tiles × N, D]` of a batch.
    fn image_states(&self, batch: &[&MllamaInput]) -> Result<Tensor> {
        let pixels: Vec<&Tensor> = batch.iter().map(|i| &i.image.pixel_values).collect();
        let pixels = Tensor::stack(&pixels, 0)?
            .to_device(&self.lm.device)?
            .to_dtype(self.lm.dtype)?;
        let ids: Vec<u32> = batch
            .iter()
            .map(|i| i.image.aspect_ratio_id as u32)
            .collect();
        let tiles: Vec<usize> = batch.iter().map(|i| i.image.num_tiles).collect();
        let states = self.vision.forward(&pixels, &ids, &tiles)?;
        let (b, t, n, _) = states.dims4()?;
        let projected = self.projector.forward(&states)?;
        Ok(projected.reshape((b, t * n, ()))?)
    }

    /// The cross-attention mask `[B, 1, T, tiles × N]` and row gates
    /// `[B, T, 1]` of `rows` at their own positions `positions(row)`
    /// (`T` per row).
    fn cross_mask(
        &self,
        rows: &[&MllamaInput],
        t: usize,
        positions: impl Fn(&MllamaInput) -> Vec<usize>,
    ) -> Result<(Tensor, Tensor)> {
        let tiles = self.config.vision.max_num_tiles;
        let n = self.config.vision.tokens_per_tile();
        let width = tiles * n;
        let mut mask = Vec::with_capacity(rows.len() * t * width);
        let mut gates = Vec::with_capacity(rows.len() * t);
        for row in rows {
            for q in positions(row) {
                if q >= row.image_at {
                    let real = row.image.num_tiles * n;
                    mask.extend((0..width).map(|k| if k < real { 0f32 } else { f32::MIN }));
                    gates.push(1f32);
                } else {
                    // A row that sees no tile: its mask zeroed (every state
                    // alike), its MLP branch dropped.
                    mask.extend(std::iter::repeat_n(0f32, width));
                    gates.push(0f32);
                }
            }
        }
        let device = &self.lm.device;
        let mask = Tensor::from_vec(mask, (rows.len(), 1, t, width), device)?;
        let gates = Tensor::from_vec(gates, (rows.len(), t, 1), device)?.to_dtype(self.lm.dtype)?;
        Ok((mask, gates))
    }

    /// 1-D rotary angles of the prompts padded to the longest (`step`
    /// `None`), or of each row's decoding step `step`.
    fn angles(&self, rows: &[&MllamaInput], step: Option<usize>) -> Result<RopeAngles> {
        let (positions, t): (Vec<u32>, usize) = match step {
            None => {
                let s = rows.iter().map(|i| i.input_ids.len()).max().unwrap_or(0);
                (rows.iter().flat_map(|_| 0..s as u32).collect(), s)
            }
            Some(step) => (
                rows.iter()
                    .map(|r| (r.input_ids.len() + step) as u32)
                    .collect(),
                1,
            ),
        };
        Ok(RopeAngles::from_positions(
            &self.inv_freq,
            &positions,
            rows.len(),
            t,
            &self.lm.device,
        )?)
    }
}

impl ChatVlm for Mllama {
    type Input = MllamaInput;

    fn lm(&self) -> &ChatLm {
        &self.lm
    }

    fn model_info(&self) -> &ModelInfo {
        &self.info
    }

    fn process(&self, image: &DynamicImage, prompt: &str) -> Result<MllamaInput> {
        Mllama::process(self, image, prompt)
    }

    fn markers(&self) -> &ImageMarkers {
        self.prompter.markers()
    }

    fn seq_len(input: &MllamaInput) -> usize {
        input.input_ids.len()
    }

    /// The prompt plus the image states: every tile's tokens go through
    /// the vision model and are attended by each cross-attention layer.
    fn cost_tokens(&self, input: &MllamaInput) -> usize {
        let v = &self.config.vision;
        input.input_ids.len() + v.max_num_tiles * v.tokens_per_tile()
    }

    fn embed_prompts(&self, batch: &[&MllamaInput]) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        if batch.is_empty() {
            return Err(ModelError::InvalidInput("empty batch".into()));
        }
        let vocab = self.lm.decoder.vocab_size();
        let s = batch.iter().map(|i| i.input_ids.len()).max().unwrap_or(0);
        let mut rows = Vec::with_capacity(batch.len());
        for item in batch {
            if let Some(id) = item.input_ids.iter().find(|&&i| i as usize >= vocab) {
                return Err(ModelError::InvalidInput(format!(
                    "token id {id} outside the embedding table of {vocab}"
                )));
            }
            let e = self
                .lm
                .decoder
                .embed(&item.input_ids)?
                .to_dtype(self.lm.dtype)?;
            rows.push(e.pad_with_zeros(0, 0, s - item.input_ids.len())?);
        }
        let lengths = batch.iter().map(|i| i.input_ids.len()).collect();
        Ok((Tensor::stack(&rows, 0)?, self.angles(batch, None)?, lengths))
    }

    fn step_angles(&self, rows: &[&MllamaInput], step: usize) -> Result<RopeAngles> {
        self.angles(rows, Some(step))
    }

    /// The prompt pass: the image states and every position's mask (a
    /// padding position takes its row's last); a decoding step: the mask
    /// of the position it continues from, as transformers repeats the
    /// prompt's last row.
    fn cross_attention(
        &self,
        rows: &[&MllamaInput],
        step: Option<usize>,
    ) -> Result<Option<CrossAttention>> {
        Ok(Some(match step {
            None => {
                let s = rows.iter().map(|i| i.input_ids.len()).max().unwrap_or(0);
                let (mask, gates) = self.cross_mask(rows, s, |r| {
                    let last = r.input_ids.len().saturating_sub(1);
                    (0..s).map(|i| i.min(last)).collect()
                })?;
                CrossAttention {
                    states: Some(self.image_states(rows)?),
                    mask,
                    rows: gates,
                }
            }
            Some(_) => {
                let (mask, gates) =
                    self.cross_mask(rows, 1, |r| vec![r.input_ids.len().saturating_sub(1)])?;
                CrossAttention {
                    states: None,
                    mask,
                    rows: gates,
                }
            }
        }))
    }
}
