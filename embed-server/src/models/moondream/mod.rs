//! Moondream-2 (`vikhyatk/moondream2`, the 2025 revisions: `model_type`
//! `moondream1`, `architectures` `HfMoondream`), which runs its own code
//! (github.com/vikhyat/moondream, `moondream/torch/`), not a transformers
//! class: overlapping 378 px crops ([`processor`]) through a SigLIP-style
//! ViT and the stitched, pooled projection ([`vision`]), 729 features per
//! image; a Phi-1.5-style text model on the shared decoder.
//!
//! The prompt is the code's, not a chat template: `encode_image` puts
//! `bos_id` before the image's features, and `query` (reasoning off) then
//! the `templates.query` prefix ids, the question's ids
//! (`tokenizer.encode(question).ids`), the suffix ids, and the suffix ids
//! again (at the 2025-06 commits the suffix is both in the prompt list and
//! appended after it). BOS and the image attend to each other
//! bidirectionally (`attn_mask`'s prefix block); the rest is causal. Greedy
//! answers stop at `eos_id` and, after their first token, never pick
//! `answer_id`, as `_generate_answer` masks it.
//!
//! The code returns no `hidden_states`; they are defined as transformers
//! does: the embeddings, each block's output, the last after `post_ln`.
//! Weights keep `HfMoondream`'s names: `model.vision.*`, `model.text.wte`,
//! `model.text.blocks.{i}.{ln, attn.qkv, attn.proj, mlp.fc1, mlp.fc2}`,
//! `model.text.post_ln`, `model.text.lm_head` (the `model.region.*` heads
//! are never read).

mod config;
mod processor;
mod vision;

use std::ops::Range;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use image::DynamicImage;

pub use config::{Moondream2Config, MoondreamConfig, QueryTemplate};
pub use processor::{Crops, OverlapCrops, normalise};
pub use vision::Vision;

use super::chat_vlm::{ChatLm, ChatVlm};
use super::decoder::{Decoder, RopeAngles};
use super::weights::LazySafetensors;
use super::{ImageMarkers, ModelError, ModelInfo, Result, read_config};

/// One item: its token ids and its image's crops.
#[derive(Debug, Clone)]
pub struct MoondreamInput {
    /// BOS, then the query's ids; the image's features go right after BOS.
    pub input_ids: Vec<u32>,
    pub crops: Crops,
    /// Features the image gives: one crop's patches.
    pub image_tokens: usize,
}

/// A loaded Moondream-2 checkpoint.
pub struct Moondream {
    config: Moondream2Config,
    processor: OverlapCrops,
    tokenizer: tokenizers::Tokenizer,
    markers: ImageMarkers,
    vision: Vision,
    lm: ChatLm,
    inv_freq: Vec<f32>,
    info: ModelInfo,
}

/// The decoder's names (`text.*`, `lm_head.*`) in `HfMoondream`'s file.
fn hub_name(name: &str) -> String {
    let Some(rest) = name.strip_prefix("text.") else {
        return match name.strip_prefix("lm_head.") {
            Some(p) => format!("model.text.lm_head.{p}"),
            None => name.to_string(),
        };
    };
    if rest == "embed_tokens.weight" {
        return "model.text.wte".into();
    }
    if let Some(p) = rest.strip_prefix("norm.") {
        return format!("model.text.post_ln.{p}");
    }
    let Some(layer) = rest.strip_prefix("layers.") else {
        return name.to_string();
    };
    const MODULES: [(&str, &str); 5] = [
        ("input_layernorm.", "ln."),
        ("self_attn.qkv_proj.", "attn.qkv."),
        ("self_attn.o_proj.", "attn.proj."),
        ("mlp.up_proj.", "mlp.fc1."),
        ("mlp.down_proj.", "mlp.fc2."),
    ];
    let (index, module) = layer.split_once('.').unwrap_or((layer, ""));
    for (ours, theirs) in MODULES {
        if let Some(p) = module.strip_prefix(ours) {
            return format!("model.text.blocks.{index}.{theirs}{p}");
        }
    }
    name.to_string()
}

impl Moondream {
    pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        let config = read_config(dir, Moondream2Config::from_value)?;
        let tokenizer_path = dir.join("tokenizer.json");
        let tokenizer =
            tokenizers::Tokenizer::from_file(&tokenizer_path).map_err(|e| ModelError::Tokenizer {
                dir: dir.to_path_buf(),
                message: format!(
                    "{e} (the 2025-06 code reads the `moondream/starmie-v1` tokenizer: put its tokenizer.json in the checkpoint)"
                ),
            })?;
        let c = &config.config;
        let vocab = c.text.vocab_size;
        let t = &c.tokenizer;
        let format_ids = [t.bos_id, t.eos_id, t.answer_id]
            .into_iter()
            .chain(config.query.prefix.iter().copied())
            .chain(config.query.suffix.iter().copied());
        if let Some(id) = format_ids.into_iter().find(|&i| i as usize >= vocab) {
            return Err(ModelError::Config {
                path: dir.join("config.json"),
                message: format!(
                    "token id {id} of the prompt format is outside the vocabulary of {vocab}"
                ),
            });
        }
        // The 2025-06 format's BOS is the tokenizer's special id 0; the
        // earlier revisions' GPT-2 tokenizer (another prompt format) has
        // plain text there.
        let special = tokenizer.get_added_tokens_decoder();
        if !special.get(&t.bos_id).is_some_and(|a| a.special) {
            return Err(ModelError::Config {
                path: tokenizer_path,
                message: format!(
                    "token {} (bos_id) is not a special token: a tokenizer of the revisions before 2025-06, whose prompt format is not served",
                    t.bos_id
                ),
            });
        }
        // A prompt holding a special token's text would get that token:
        // the format's markers (and every other special token) are refused.
        let markers = ImageMarkers::new(
            special
                .values()
                .filter(|t| t.special)
                .map(|t| t.content.clone()),
        );
        let lazy = LazySafetensors::open(dir)?;
        let vb = VarBuilder::from_backend(Box::new(lazy), dtype, device.clone());
        let vision = Vision::load(vb.pp("model.vision"), &c.vision)?;
        let decoder_config = config.decoder();
        let text = vb.clone().rename_f(hub_name);
        let decoder = Decoder::load(&decoder_config, text.pp("text"), text.clone())?;
        let parameters = config.parameter_count();
        tracing::info!(
            model_type = config.model_type,
            parameters,
            gib = (parameters * dtype.size_in_bytes()) as f64 / (1u64 << 30) as f64,
            "weights"
        );
        let info = ModelInfo {
            model_type: config.model_type.clone(),
            hidden_size: c.text.dim,
            num_hidden_states: decoder.num_layers() + 1,
            image_size: config.crop_size(),
            num_image_tokens: config.image_tokens(),
            promptable: true,
            text_only: false,
            has_text_tower: false,
            text: None,
            can_generate: true,
            otter: None,
            lora: None,
        };
        Ok(Self {
            processor: OverlapCrops::new(&c.vision),
            inv_freq: config.inverse_frequencies(),
            lm: ChatLm {
                decoder,
                eos: vec![t.eos_id],
                max_positions: c.text.max_context,
                device: device.clone(),
                dtype,
            },
            tokenizer,
            markers,
            vision,
            info,
            config,
        })
    }

    pub fn config(&self) -> &Moondream2Config {
        &self.config
    }

    pub fn processor(&self) -> &OverlapCrops {
        &self.processor
    }

    /// `[bos] + prefix + encode(question) + suffix + suffix` (see the
    /// module's doc).
    pub fn prompt_ids(&self, question: &str) -> Result<Vec<u32>> {
        let encoding = self
            .tokenizer
            .encode(question, true)
            .map_err(|e| ModelError::InvalidInput(format!("tokenizing the prompt: {e}")))?;
        let q = &self.config.query;
        let mut ids = vec![self.config.config.tokenizer.bos_id];
        ids.extend(&q.prefix);
        ids.extend(encoding.get_ids());
        ids.extend(&q.suffix);
        ids.extend(&q.suffix);
        Ok(ids)
    }

    fn image_tokens(&self) -> usize {
        self.config.image_tokens()
    }

    /// Each item's image features `[tokens, D]`: one tower pass over every
    /// crop of the batch, then each image's projection.
    fn features(&self, batch: &[&MoondreamInput]) -> Result<Vec<Tensor>> {
        let side = self.config.config.vision.crop_size;
        for item in batch {
            let (rows, cols) = item.crops.tiling;
            if item.crops.pixel_values.dims() != [1 + rows * cols, 3, side, side] {
                return Err(ModelError::InvalidInput(format!(
                    "pixel values {:?} for a {rows}x{cols} grid of {side} px crops",
                    item.crops.pixel_values.dims()
                )));
            }
        }
        let pixels: Vec<&Tensor> = batch.iter().map(|i| &i.crops.pixel_values).collect();
        let pixels = Tensor::cat(&pixels, 0)?
            .to_device(&self.lm.device)?
            .to_dtype(self.lm.dtype)?;
        let encoded = self.vision.encode(&pixels)?;
        let mut at = 0;
        let mut features = Vec::with_capacity(batch.len());
        for item in batch {
            let n = item.crops.pixel_values.dim(0)?;
            features.push(
                self.vision
                    .project(&encoded.narrow(0, at, n)?, item.crops.tiling)?,
            );
            at += n;
        }
        Ok(features)
    }

    /// 1-D rotary angles of the prompts padded to the longest (`step`
    /// `None`), or of each row's decoding step.
    fn angles(&self, rows: &[&MoondreamInput], step: Option<usize>) -> Result<RopeAngles> {
        let (positions, t): (Vec<u32>, usize) = match step {
            None => {
                let s = rows.iter().map(|r| Self::seq_len(r)).max().unwrap_or(0);
                (rows.iter().flat_map(|_| 0..s as u32).collect(), s)
            }
            Some(step) => (
                rows.iter()
                    .map(|r| (Self::seq_len(r) + step) as u32)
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

impl ChatVlm for Moondream {
    type Input = MoondreamInput;

    fn lm(&self) -> &ChatLm {
        &self.lm
    }

    fn model_info(&self) -> &ModelInfo {
        &self.info
    }

    fn process(&self, image: &DynamicImage, prompt: &str) -> Result<MoondreamInput> {
        Ok(MoondreamInput {
            input_ids: self.prompt_ids(prompt)?,
            crops: self.processor.process(image)?,
            image_tokens: self.image_tokens(),
        })
    }

    fn markers(&self) -> &ImageMarkers {
        &self.markers
    }

    fn seq_len(input: &MoondreamInput) -> usize {
        input.input_ids.len() + input.image_tokens
    }

    /// `[bos, image features, query ids]` per row, zero rows after it.
    fn embed_prompts(&self, batch: &[&MoondreamInput]) -> Result<(Tensor, RopeAngles, Vec<usize>)> {
        if batch.is_empty() {
            return Err(ModelError::InvalidInput("empty batch".into()));
        }
        let vocab = self.lm.decoder.vocab_size();
        for item in batch {
            if item.input_ids.is_empty() || item.image_tokens != self.image_tokens() {
                return Err(ModelError::InvalidInput(format!(
                    "an item of {} ids and {} image tokens; the model places {} after BOS",
                    item.input_ids.len(),
                    item.image_tokens,
                    self.image_tokens()
                )));
            }
            if let Some(id) = item.input_ids.iter().find(|&&i| i as usize >= vocab) {
                return Err(ModelError::InvalidInput(format!(
                    "token id {id} outside the vocabulary of {vocab}"
                )));
            }
        }
        let features = self.features(batch)?;
        let lengths: Vec<usize> = batch.iter().map(|i| Self::seq_len(i)).collect();
        let s = lengths.iter().copied().max().unwrap_or(0);
        let mut rows = Vec::with_capacity(batch.len());
        for ((item, feats), &n) in batch.iter().zip(&features).zip(&lengths) {
            let text = self
                .lm
                .decoder
                .embed(&item.input_ids)?
                .to_dtype(self.lm.dtype)?;
            let row = Tensor::cat(
                &[
                    &text.narrow(0, 0, 1)?,
                    &feats.to_dtype(self.lm.dtype)?,
                    &text.narrow(0, 1, item.input_ids.len() - 1)?,
                ],
                0,
            )?;
            rows.push(row.pad_with_zeros(0, 0, s - n)?);
        }
        let x = Tensor::stack(&rows, 0)?;
        Ok((x, self.angles(batch, None)?, lengths))
    }

    fn step_angles(&self, rows: &[&MoondreamInput], step: usize) -> Result<RopeAngles> {
        self.angles(rows, Some(step))
    }

    /// BOS and the image: `MoondreamModel.attn_mask`'s prefix block.
    fn attention_blocks(&self, rows: &[&MoondreamInput]) -> Vec<Vec<Range<usize>>> {
        let prefix = 1 + self.image_tokens();
        vec![vec![0..prefix]; rows.len()]
    }

    /// `_generate_answer` sets `answer_id`'s logit to `-inf` for every
    /// token after the first.
    fn barred_tokens(&self, index: usize) -> Vec<u32> {
        if index == 0 {
            Vec::new()
        } else {
            vec![self.config.config.tokenizer.answer_id]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::hub_name;

    #[test]
    fn decoder_names_map_onto_hf_moondream_names() {
        for (ours, theirs) in [
            ("text.embed_tokens.weight", "model.text.wte"),
            ("text.norm.bias", "model.text.post_ln.bias"),
            ("lm_head.bias", "model.text.lm_head.bias"),
            (
                "text.layers.3.input_layernorm.weight",
                "model.text.blocks.3.ln.weight",
            ),
            (
                "text.layers.0.self_attn.qkv_proj.bias",
                "model.text.blocks.0.attn.qkv.bias",
            ),
            (
                "text.layers.1.self_attn.o_proj.weight",
                "model.text.blocks.1.attn.proj.weight",
            ),
            (
                "text.layers.12.mlp.up_proj.weight",
                "model.text.blocks.12.mlp.fc1.weight",
            ),
            (
                "text.layers.2.mlp.down_proj.bias",
                "model.text.blocks.2.mlp.fc2.bias",
            ),
        ] {
            assert_eq!(hub_name(ours), theirs);
        }
    }
}
