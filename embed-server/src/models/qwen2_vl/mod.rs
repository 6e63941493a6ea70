//! The Qwen-VL family (`qwen2_vl`, `qwen2_5_vl`): Qwen2-VL, Qwen2.5-VL and
//! their fine-tunes (Cosmos-Reason1, MiMo-VL, VLM2Vec-V2 as a LoRA adapter).
//!
//! An item is an image and a prompt: the prompt is the checkpoint's own chat
//! template around one user turn (image, then text), the image becomes
//! merged vision tokens in place of `<|image_pad|>`, and the Qwen2 decoder
//! runs over the sequence with multimodal rotary positions (M-RoPE). The
//! `hidden_states` are the decoder's, as transformers returns them.
//!
//! Weights load lazily in either naming the checkpoints carry: the hub's
//! (`model.layers.*`, `visual.*`) or that of transformers >= 4.52
//! (`model.language_model.*`, `model.visual.*`). The decoder is the shared
//! [`crate::models::decoder`] (candle-transformers' `qwen2` takes 1-D
//! positions from a sequence offset, which M-RoPE cannot use).

mod config;
mod processor;
mod vision;

use std::path::Path;

use candle_core::{DType, Device, IndexOp, Tensor};
use image::DynamicImage;

pub use config::{Generation, QwenVlConfig};
pub use processor::{ImagePatches, QwenImageProcessor, smart_resize};

use super::chat::{ImagePrompter, ImageSlot, ImageText};
use super::chat_vlm::{ChatLm, ChatVlm};
use super::decoder::{Decoder, RopeAngles};
use super::lora::{Adapter, LoraInfo};
use super::text::generation_eos;
use super::text::rope::{mrope_angles, mrope_positions};
use super::weights::LazySafetensors;
use super::{ImageMarkers, ImageSize, ModelError, ModelInfo, Result, read_json};
use vision::VisionTower;

/// The Qwen-VL processor's video placeholder (`video_token`), which it
/// expands like the image's.
const VIDEO_TOKEN: &str = "<|video_pad|>";

/// One item, processed.
#[derive(Debug, Clone)]
pub struct QwenVlInput {
    /// The prompt's ids with the image tokens expanded.
    pub input_ids: Vec<u32>,
    /// `(t, h, w)` M-RoPE position of every id.
    pub positions: Vec<[u32; 3]>,
    /// The position of the first generated token (`max + 1`).
    pub next_position: u32,
    pub image: ImagePatches,
}

impl QwenVlInput {
    pub fn seq_len(&self) -> usize {
        self.input_ids.len()
    }
}

pub struct QwenVl {
    config: QwenVlConfig,
    images: QwenImageProcessor,
    prompter: ImagePrompter,
    vision: VisionTower,
    lm: ChatLm,
    inv_freq: Vec<f32>,
    info: ModelInfo,
}

/// A weight's name in the hub layout, from a module path of either layout.
fn hub_name(name: &str) -> String {
    if let Some(rest) = name.strip_prefix("model.language_model.") {
        return format!("model.{rest}");
    }
    if let Some(rest) = name.strip_prefix("model.visual.") {
        return format!("visual.{rest}");
    }
    name.to_string()
}

/// A hub-layout name in the layout of transformers >= 4.52.
fn module_name(name: &str) -> String {
    if let Some(rest) = name.strip_prefix("visual.") {
        return format!("model.visual.{rest}");
    }
    if let Some(rest) = name.strip_prefix("model.") {
        return format!("model.language_model.{rest}");
    }
    name.to_string()
}

impl QwenVl {
    /// The checkpoint in `dir`, with `adapter` merged into it when given.
    pub fn load(
        dir: &Path,
        adapter: Option<&Adapter>,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        let config_path = dir.join("config.json");
        let config = QwenVlConfig::from_value(&read_json(&config_path)?).map_err(|message| {
            ModelError::Config {
                path: config_path.clone(),
                message,
            }
        })?;
        let images = QwenImageProcessor::load(dir)?;
        let v = &config.vision;
        if (
            images.patch_size,
            images.merge_size,
            images.temporal_patch_size,
        ) != (v.patch_size, v.spatial_merge_size, v.temporal_patch_size)
        {
            return Err(ModelError::Config {
                path: dir.to_path_buf(),
                message: format!(
                    "the processor's patch/merge/temporal sizes {:?} differ from the vision tower's {:?}",
                    (
                        images.patch_size,
                        images.merge_size,
                        images.temporal_patch_size
                    ),
                    (v.patch_size, v.spatial_merge_size, v.temporal_patch_size)
                ),
            });
        }
        let mut prompter = ImagePrompter::load(dir, config.image_token_id, ImageSlot::Token)?;
        // `get_rope_index` finds images by their vision-start token, and
        // the processor expands the video placeholder as it does the image's.
        prompter.reserve_ids([config.vision_start_token_id]);
        prompter.reserve([VIDEO_TOKEN]);
        let lazy = LazySafetensors::open(dir)?;
        let new_names = lazy.names().any(|n| n.starts_with("model.visual."));
        let to_file = move |hub: &str| {
            if new_names {
                module_name(hub)
            } else {
                hub.to_string()
            }
        };
        let (backend, lora): (
            Box<dyn candle_nn::var_builder::SimpleBackend>,
            Option<LoraInfo>,
        ) = match adapter {
            Some(a) => {
                let (b, info) = a.merged(Box::new(lazy), |path| to_file(&hub_name(path)))?;
                (b, Some(info))
            }
            None => (Box::new(lazy), None),
        };
        let vb = candle_nn::VarBuilder::from_backend(backend, dtype, device.clone())
            .rename_f(move |name| to_file(name));
        let vision = VisionTower::load(&config.vision, vb.pp("visual"), dtype)?;
        let decoder = Decoder::load(&config.text.decoder, vb.pp("model"), vb.clone())?;
        let eos = generation_eos(dir)?.unwrap_or_else(|| config.text.eos_token_ids.clone());
        let parameters = config.parameter_count();
        tracing::info!(
            parameters,
            gib = (parameters * dtype.size_in_bytes()) as f64 / (1u64 << 30) as f64,
            "Qwen-VL weights"
        );
        // The largest square image the processor keeps.
        let side = (images.max_pixels as f64).sqrt() as u32;
        let (h, w) = images.target_size(side, side)?;
        let unit = v.patch_size * v.spatial_merge_size;
        let info = ModelInfo {
            model_type: config.model_type.clone(),
            hidden_size: config.text.decoder.hidden_size,
            num_hidden_states: decoder.num_layers() + 1,
            image_size: ImageSize {
                height: h as usize,
                width: w as usize,
            },
            num_image_tokens: (h as usize / unit) * (w as usize / unit),
            promptable: true,
            text_only: false,
            has_text_tower: false,
            text: None,
            can_generate: true,
            otter: None,
            lora,
        };
        let max_positions = config.text.max_position_embeddings;
        Ok(Self {
            inv_freq: config.text.inverse_frequencies(),
            config,
            images,
            prompter,
            vision,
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

    pub fn config(&self) -> &QwenVlConfig {
        &self.config
    }

    pub fn image_processor(&self) -> &QwenImageProcessor {
        &self.images
    }

    /// The processor's outputs for one image and prompt (CPU only).
    pub fn process(&self, image: &DynamicImage, prompt: &str) -> Result<QwenVlInput> {
        let v = &self.config.vision;
        let patches = self.images.process(image, v.in_channels)?;
        let m = v.spatial_merge_size;
        let tokens = patches.num_tokens(m);
        let input_ids = self.prompter.ids(prompt, &ImageText::Repeated(tokens))?;
        let grid = (patches.grid.1 / m, patches.grid.2 / m);
        let (positions, next_position) =
            mrope_positions(&input_ids, self.config.image_token_id, &[grid])?;
        Ok(QwenVlInput {
            input_ids,
            positions,
            next_position,
            image: patches,
        })
    }

    fn check(&self, item: &QwenVlInput) -> Result<()> {
        let vocab = self.lm.decoder.vocab_size();
        if let Some(id) = item.input_ids.iter().find(|&&i| i as usize >= vocab) {
            return Err(ModelError::InvalidInput(format!(
                "token id {id} outside the vocabulary of {vocab}"
            )));
        }
        let (t, h, w) = item.image.grid;
        let m = self.config.vision.spatial_merge_size;
        if t != 1
            || h % m != 0
            || w % m != 0
            || item.image.pixel_values.dims() != [h * w, self.config.vision.patch_values()]
            || item.positions.len() != item.input_ids.len()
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
        let section = self.config.mrope_section;
        Ok(mrope_angles(
            &self.inv_freq,
            section,
            positions,
            b,
            t,
            &self.lm.device,
        )?)
    }

    /// Embeddings (hidden state 0) of a right-padded batch, the image
    /// features in place of the image tokens, and its rotary angles.
    fn embed_batch(&self, batch: &[&QwenVlInput]) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        if batch.is_empty() {
            return Err(ModelError::InvalidInput("empty batch".into()));
        }
        for item in batch {
            self.check(item)?;
        }
        let m = self.config.vision.spatial_merge_size;
        let pixels: Vec<&Tensor> = batch.iter().map(|i| &i.image.pixel_values).collect();
        let grids: Vec<(usize, usize)> = batch
            .iter()
            .map(|i| (i.image.grid.1, i.image.grid.2))
            .collect();
        let features = self.vision.forward(&pixels, &grids)?;
        let s = batch.iter().map(|i| i.seq_len()).max().unwrap_or(0);
        let d = self.config.text.decoder.hidden_size;
        let mut rows = Vec::with_capacity(batch.len());
        let mut positions = Vec::with_capacity(batch.len() * s);
        for (item, feats) in batch.iter().zip(&features) {
            let ids = &item.input_ids;
            let start = ids
                .iter()
                .position(|&i| i == self.config.image_token_id)
                .ok_or_else(|| ModelError::InvalidInput("no image tokens".into()))?;
            let n = item.image.num_tokens(m);
            let text = self.lm.decoder.embed(ids)?.to_dtype(self.lm.dtype)?;
            let mut parts = vec![text.i(..start)?, feats.to_dtype(self.lm.dtype)?];
            if start + n < ids.len() {
                parts.push(text.i(start + n..)?);
            }
            if ids.len() < s {
                parts.push(Tensor::zeros(
                    (s - ids.len(), d),
                    self.lm.dtype,
                    &self.lm.device,
                )?);
            }
            rows.push(Tensor::cat(&parts, 0)?);
            positions.extend_from_slice(&item.positions);
            positions.extend(std::iter::repeat_n([0u32; 3], s - ids.len()));
        }
        let x = Tensor::stack(&rows, 0)?;
        let rope = self.mrope(&positions, batch.len(), s)?;
        let lengths = batch.iter().map(|i| i.seq_len()).collect();
        Ok((x, rope, lengths))
    }
}

impl ChatVlm for QwenVl {
    type Input = QwenVlInput;

    fn markers(&self) -> &ImageMarkers {
        self.prompter.markers()
    }

    fn lm(&self) -> &ChatLm {
        &self.lm
    }

    fn model_info(&self) -> &ModelInfo {
        &self.info
    }

    fn process(&self, image: &DynamicImage, prompt: &str) -> Result<QwenVlInput> {
        QwenVl::process(self, image, prompt)
    }

    fn seq_len(input: &QwenVlInput) -> usize {
        input.seq_len()
    }

    fn embed_prompts(&self, batch: &[&QwenVlInput]) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        self.embed_batch(batch)
    }

    fn step_angles(&self, rows: &[&QwenVlInput], step: usize) -> Result<RopeAngles> {
        // After the prompt every axis advances together.
        let positions: Vec<[u32; 3]> = rows
            .iter()
            .map(|r| [r.next_position + step as u32; 3])
            .collect();
        self.mrope(&positions, rows.len(), 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_weight_namings_map_onto_each_other() {
        for hub in [
            "visual.blocks.0.attn.qkv.weight",
            "model.layers.3.mlp.up_proj.weight",
            "lm_head.weight",
        ] {
            assert_eq!(hub_name(&module_name(hub)), hub);
        }
        assert_eq!(
            module_name("model.norm.weight"),
            "model.language_model.norm.weight"
        );
        assert_eq!(
            hub_name("model.visual.merger.mlp.0.bias"),
            "visual.merger.mlp.0.bias"
        );
    }
}
