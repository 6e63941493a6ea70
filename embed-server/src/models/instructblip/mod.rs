//! InstructBLIP (`instructblip`, transformers'
//! `InstructBlipForConditionalGeneration`; Salesforce/instructblip-vicuna-7b):
//! the image through the EVA ViT ([`vision`]: class token, learned
//! positions, fused `qkv`, `post_layernorm`); the [`qformer`]'s learned
//! queries read it by cross-attention, conditioned on the instruction
//! through the Q-Former's own tokenizer; `language_projection` maps the
//! query outputs to the language model's width, and they take the places
//! of the `num_query_tokens` image tokens the [`processor`] puts before the
//! prompt (`ChatLm::merge_image_features`, transformers' `masked_scatter`).
//! The language model is the shared decoder with its text config (Vicuna:
//! Llama) and 1-D positions; every one of its hidden states is tapped, and
//! greedy answers come from [`ChatVlm`].
//!
//! Its image features depend on the prompt, which `vlm::Composed`'s image
//! path does not see, hence its own [`ChatVlm`] impl over the same parts.
//!
//! Weights: the hub's names are transformers' module paths
//! (`vision_model.*`, `query_tokens`, `qformer.*`, `language_projection.*`,
//! `language_model.model.*`, `language_model.lm_head.*`: the class has no
//! conversion map), and transformers 5 saves the same names.

mod config;
mod processor;
mod qformer;
mod vision;

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use image::DynamicImage;

pub use config::{BlipVisionConfig, InstructBlipConfig, QFormerConfig};
pub use processor::{InstructBlipInput, InstructBlipProcessor};
use qformer::QFormer;
use vision::BlipVisionTower;

use super::chat_vlm::{ChatLm, ChatVlm};
use super::decoder::{Decoder, RopeAngles};
use super::layers::Linear;
use super::text::generation_eos;
use super::vlm::rope_1d;
use super::weights::lazy_weights;
use super::{ImageMarkers, ImageSize, ModelError, ModelInfo, Result, read_config};

/// A loaded InstructBLIP checkpoint.
pub struct InstructBlip {
    config: InstructBlipConfig,
    processor: InstructBlipProcessor,
    tower: BlipVisionTower,
    qformer: QFormer,
    language_projection: Linear,
    lm: ChatLm,
    inv_freq: Vec<f32>,
    info: ModelInfo,
}

impl InstructBlip {
    pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        let config = read_config(dir, InstructBlipConfig::from_value)?;
        let processor = InstructBlipProcessor::load(
            dir,
            config.image_token_id,
            config.qformer.max_position_embeddings,
        )?;
        let fail = |message: String| ModelError::Config {
            path: dir.join("config.json"),
            message,
        };
        let side = config.vision.image_size as u32;
        if processor.size != (side, side) {
            return Err(fail(format!(
                "the processor makes {:?}-px images; the vision tower takes {side}",
                processor.size
            )));
        }
        if processor.num_query_tokens != config.num_query_tokens {
            return Err(fail(format!(
                "the processor places {} image tokens; the Q-Former has {} queries",
                processor.num_query_tokens, config.num_query_tokens
            )));
        }
        let vb = lazy_weights(dir, device, dtype)?;
        let tower = BlipVisionTower::load(vb.pp("vision_model"), &config.vision)?;
        let q = &config.qformer;
        let query_tokens = vb.get((1, config.num_query_tokens, q.hidden_size), "query_tokens")?;
        let qformer = QFormer::load(vb.pp("qformer"), query_tokens, q)?;
        let d = config.text.decoder.hidden_size;
        let language_projection =
            candle_nn::linear(q.hidden_size, d, vb.pp("language_projection"))?.into();
        let lm_vb = vb.pp("language_model");
        let decoder = Decoder::load(&config.text.decoder, lm_vb.pp("model"), lm_vb)?;
        let eos = generation_eos(dir)?.unwrap_or_else(|| config.text.eos_token_ids.clone());
        let parameters = config.parameter_count();
        tracing::info!(
            model_type = config.model_type,
            parameters,
            gib = (parameters * dtype.size_in_bytes()) as f64 / (1u64 << 30) as f64,
            "weights"
        );
        let info = ModelInfo {
            model_type: config.model_type.clone(),
            hidden_size: d,
            num_hidden_states: decoder.num_layers() + 1,
            image_size: ImageSize {
                height: side as usize,
                width: side as usize,
            },
            num_image_tokens: config.num_query_tokens,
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
            tower,
            qformer,
            language_projection,
            info,
        })
    }

    pub fn config(&self) -> &InstructBlipConfig {
        &self.config
    }

    /// Each item's image features `[num_query_tokens, D]`: the batch's
    /// images through the tower at once, the Q-Former over them with each
    /// item's instruction, and the language projection.
    fn image_features(&self, batch: &[&InstructBlipInput]) -> Result<Tensor> {
        let side = self.config.vision.image_size;
        let q = &self.config.qformer;
        for item in batch {
            if item.pixel_values.dims() != [1, 3, side, side] {
                return Err(ModelError::InvalidInput(format!(
                    "pixel values {:?} for one image of {side} px",
                    item.pixel_values.dims()
                )));
            }
            if let Some(id) = item
                .qformer_input_ids
                .iter()
                .find(|&&i| i as usize >= q.vocab_size)
            {
                return Err(ModelError::InvalidInput(format!(
                    "Q-Former token id {id} outside its vocabulary of {}",
                    q.vocab_size
                )));
            }
        }
        let pixels: Vec<&Tensor> = batch.iter().map(|i| &i.pixel_values).collect();
        let pixels = Tensor::cat(&pixels, 0)?
            .to_device(&self.lm.device)?
            .to_dtype(self.lm.dtype)?;
        let image = self.tower.forward(&pixels)?;
        let ids: Vec<&[u32]> = batch
            .iter()
            .map(|i| i.qformer_input_ids.as_slice())
            .collect();
        let queries = self.qformer.forward(&ids, &image)?;
        Ok(self.language_projection.forward(&queries)?)
    }

    fn check_ids(&self, item: &InstructBlipInput) -> Result<()> {
        let vocab = self.lm.decoder.vocab_size();
        match item.input_ids.iter().find(|&&i| i as usize >= vocab) {
            Some(id) => Err(ModelError::InvalidInput(format!(
                "token id {id} outside the vocabulary of {vocab}"
            ))),
            None => Ok(()),
        }
    }
}

impl ChatVlm for InstructBlip {
    type Input = InstructBlipInput;

    fn markers(&self) -> &ImageMarkers {
        self.processor.markers()
    }

    fn lm(&self) -> &ChatLm {
        &self.lm
    }

    fn model_info(&self) -> &ModelInfo {
        &self.info
    }

    fn process(&self, image: &DynamicImage, prompt: &str) -> Result<InstructBlipInput> {
        self.processor.process(image, prompt)
    }

    fn seq_len(input: &InstructBlipInput) -> usize {
        input.seq_len()
    }

    /// The prompts' embeddings, each row's query outputs in place of its
    /// image tokens, at positions `0..` of the padded batch.
    fn embed_prompts(
        &self,
        batch: &[&InstructBlipInput],
    ) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        if batch.is_empty() {
            return Err(ModelError::InvalidInput("empty batch".into()));
        }
        for item in batch {
            self.check_ids(item)?;
        }
        let features = self.image_features(batch)?;
        let features: Vec<Tensor> = (0..batch.len())
            .map(|b| features.get(b))
            .collect::<candle_core::Result<_>>()?;
        let ids = batch.iter().map(|i| i.input_ids.as_slice());
        let x = self
            .lm
            .merge_image_features(ids.zip(&features), self.config.image_token_id)?;
        let lengths: Vec<usize> = batch.iter().map(|i| i.seq_len()).collect();
        let rope = rope_1d(&self.inv_freq, &lengths, None, &self.lm.device)?;
        Ok((x, rope, lengths))
    }

    fn step_angles(&self, rows: &[&InstructBlipInput], step: usize) -> Result<RopeAngles> {
        let lengths: Vec<usize> = rows.iter().map(|i| i.seq_len()).collect();
        rope_1d(&self.inv_freq, &lengths, Some(step), &self.lm.device)
    }
}
