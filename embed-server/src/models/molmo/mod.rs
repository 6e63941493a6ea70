//! Molmo v1 (`MolmoForCausalLM`, HF remote code): Molmo-7B-D and GraspMolmo
//! (Qwen2-style decoder), Molmo-7B-O (OLMo-style decoder).
//!
//! The pipeline: [`Molmo::process`] turns an image and a prompt into the
//! reference processor's outputs ([`MolmoInputs`]); the ViT encodes every
//! crop, the connector pools 2x2 patches and projects them, and the pooled
//! features are *added* to the `<im_patch>` token embeddings at
//! `image_input_idx`; the decoder then runs over the whole sequence.
//! [`Molmo::hidden_states`] returns transformers' `hidden_states` tuple for a
//! padded batch, [`Molmo::generate`] decodes greedily with a KV cache.
//!
//! The remote code hard-codes the vision side; `config.json` may override it
//! with `FullMolmoConfig`-style keys (`vision_backbone`, `vit_layers`, ...),
//! which the parity fixtures use for their tiny models.

mod connector;
mod generate;
mod llm;
mod processor;
mod resize;
mod vision;

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use image::DynamicImage;
use serde::Deserialize;

pub use generate::Generated;
pub use processor::{MolmoInputs, MolmoProcessor, ProcessorConfig, SpecialTokens, prompt_text};

use super::Activation;
use super::layers::additive_mask;
use super::{
    Answer, BatchHiddenStates, EmbedModel, ImageMarkers, ImageSize, ModelError, ModelInfo,
    Prepared, Result, Taps, Tower, expect_language, image_and_prompt, language_item, parse_config,
    read_json,
};
use connector::Connector;
use llm::Llm;
use vision::VisionTransformer;

/// `vision_backbone`: the ViT. Defaults are what `MolmoForCausalLM`
/// hard-codes (CLIP ViT-L/14-336 without its last layer).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct VisionConfig {
    pub image_default_input_size: [usize; 2],
    pub image_patch_size: usize,
    pub image_pos_patch_size: usize,
    pub image_emb_dim: usize,
    pub image_num_heads: usize,
    pub image_num_key_value_heads: usize,
    pub image_num_layers: usize,
    pub image_head_dim: usize,
    pub image_mlp_dim: usize,
    pub image_mlp_activations: Activation,
    pub image_dropout_rate: f64,
    pub image_num_pos: usize,
    pub image_norm_eps: f64,
    pub attention_dropout: f64,
    pub residual_dropout: f64,
    pub initializer_range: f64,
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            image_default_input_size: [336, 336],
            image_patch_size: 14,
            image_pos_patch_size: 14,
            image_emb_dim: 1024,
            image_num_heads: 16,
            image_num_key_value_heads: 16,
            image_num_layers: 23,
            image_head_dim: 64,
            image_mlp_dim: 4096,
            image_mlp_activations: Activation::QuickGelu,
            image_dropout_rate: 0.0,
            image_num_pos: 577,
            image_norm_eps: 1e-5,
            attention_dropout: 0.0,
            residual_dropout: 0.0,
            initializer_range: 0.02,
        }
    }
}

impl VisionConfig {
    /// Patches per crop side.
    pub fn grid(&self) -> usize {
        self.image_default_input_size[0] / self.image_patch_size.max(1)
    }
}

/// How RoPE pairs dimensions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RopeImpl {
    /// Rotate-half: `(j, j + hd/2)`.
    Llama,
    /// Adjacent pairs `(2j, 2j + 1)`.
    Interleave,
}

/// The decoder's keys of `config.json` (`MolmoConfig`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct LlmConfig {
    pub hidden_size: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: Option<usize>,
    pub num_hidden_layers: usize,
    /// Width of the fused `ff_proj` (value and gate): the SwiGLU inner width
    /// is half of it.
    pub intermediate_size: usize,
    pub vocab_size: usize,
    pub embedding_size: Option<usize>,
    pub additional_vocab_size: usize,
    pub layer_norm_eps: f64,
    pub layer_norm_type: String,
    pub max_position_embeddings: usize,
    pub rope_theta: f64,
    pub rope_impl: RopeImpl,
    pub qkv_bias: bool,
    pub attention_layer_norm: bool,
    pub norm_after: bool,
    pub clip_qkv: Option<f64>,
    pub weight_tying: bool,
}

impl Default for LlmConfig {
    fn default() -> Self {
        Self {
            hidden_size: 4096,
            num_attention_heads: 32,
            num_key_value_heads: None,
            num_hidden_layers: 32,
            intermediate_size: 11008,
            vocab_size: 50304,
            embedding_size: None,
            additional_vocab_size: 128,
            layer_norm_eps: 1e-5,
            layer_norm_type: "rms".into(),
            max_position_embeddings: 2048,
            rope_theta: 10000.0,
            rope_impl: RopeImpl::Llama,
            qkv_bias: false,
            attention_layer_norm: false,
            norm_after: false,
            clip_qkv: None,
            weight_tying: false,
        }
    }
}

impl LlmConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads.max(1)
    }

    pub fn kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    /// Rows of `wte.embedding` (and of the LM head).
    pub fn embedding_size(&self) -> usize {
        self.embedding_size.unwrap_or(self.vocab_size)
    }
}

/// `config.json` of a Molmo checkpoint.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct MolmoConfig {
    #[serde(flatten)]
    pub llm: LlmConfig,
    pub vision_backbone: VisionConfig,
    /// Indices into the ViT block outputs (negative from the end), whose
    /// outputs are concatenated in this order.
    pub vit_layers: Vec<i64>,
    pub image_pooling_2d: String,
    pub image_projector: String,
    pub image_padding_embed: String,
    pub image_pooling_h: usize,
    pub image_pooling_w: usize,
}

impl Default for MolmoConfig {
    fn default() -> Self {
        Self {
            llm: LlmConfig::default(),
            vision_backbone: VisionConfig::default(),
            vit_layers: vec![-2, -9],
            image_pooling_2d: "attention-meanq".into(),
            image_projector: "mlp".into(),
            image_padding_embed: "pad_and_partial_pad".into(),
            image_pooling_h: 2,
            image_pooling_w: 2,
        }
    }
}

impl MolmoConfig {
    /// The `vit_layers` as block indices.
    fn vit_blocks(&self) -> std::result::Result<Vec<usize>, String> {
        let n = self.vision_backbone.image_num_layers as i64;
        self.vit_layers
            .iter()
            .map(|&l| {
                let i = if l < 0 { n + l } else { l };
                if (0..n).contains(&i) {
                    Ok(i as usize)
                } else {
                    Err(format!("vit_layers entry {l} is outside {n} ViT layers"))
                }
            })
            .collect()
    }

    /// What this port implements (every released Molmo v1 checkpoint).
    fn validate(&self, processor: &ProcessorConfig) -> std::result::Result<(), String> {
        let fixed = [
            (
                "image_pooling_2d",
                &self.image_pooling_2d,
                "attention-meanq",
            ),
            ("image_projector", &self.image_projector, "mlp"),
            (
                "image_padding_embed",
                &self.image_padding_embed,
                "pad_and_partial_pad",
            ),
            ("layer_norm_type", &self.llm.layer_norm_type, "rms"),
        ];
        for (key, got, want) in fixed {
            if got != want {
                return Err(format!("{key} `{got}` is not supported (only `{want}`)"));
            }
        }
        let l = &self.llm;
        if l.num_attention_heads == 0
            || !l.hidden_size.is_multiple_of(l.num_attention_heads)
            || l.kv_heads() == 0
            || !l.num_attention_heads.is_multiple_of(l.kv_heads())
            || !l.head_dim().is_multiple_of(2)
        {
            return Err(
                "hidden_size / num_attention_heads / num_key_value_heads do not divide".into(),
            );
        }
        let v = &self.vision_backbone;
        if v.image_num_key_value_heads == 0
            || !v
                .image_num_heads
                .is_multiple_of(v.image_num_key_value_heads)
        {
            return Err("image_num_heads must be a multiple of image_num_key_value_heads".into());
        }
        let g = v.grid();
        if v.image_num_pos != g * g + 1 {
            return Err(format!(
                "image_num_pos {} != {g}x{g} patches + CLS (positional interpolation is not implemented)",
                v.image_num_pos
            ));
        }
        if self.image_pooling_h == 0
            || self.image_pooling_w == 0
            || !g.is_multiple_of(self.image_pooling_h)
            || !g.is_multiple_of(self.image_pooling_w)
        {
            return Err(format!(
                "{g} patches per side do not split into pooling windows"
            ));
        }
        if self.vit_layers.is_empty() {
            return Err("vit_layers is empty".into());
        }
        self.vit_blocks()?;
        let tokens = (g / self.image_pooling_h) * (g / self.image_pooling_w);
        if processor.base_image_input_size != v.image_default_input_size
            || processor.image_patch_size != v.image_patch_size
            || processor.image_token_length_h * processor.image_token_length_w != tokens
        {
            return Err("preprocessor_config.json does not match the vision backbone".into());
        }
        Ok(())
    }
}

pub struct Molmo {
    config: MolmoConfig,
    processor: MolmoProcessor,
    vit: VisionTransformer,
    vit_blocks: Vec<usize>,
    connector: Connector,
    llm: Llm,
    info: ModelInfo,
    device: Device,
    dtype: DType,
}

impl Molmo {
    /// `config.json`, the safetensors (single or sharded), `tokenizer.json`,
    /// `tokenizer_config.json` and, when present, `preprocessor_config.json`
    /// in `dir`. Weights are converted to `dtype` one tensor at a time.
    pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        let config_path = dir.join("config.json");
        let config: MolmoConfig = parse_config(read_json(&config_path)?, &config_path)?;
        let processor = MolmoProcessor::load(dir)?;
        config
            .validate(processor.config())
            .map_err(|message| ModelError::Config {
                path: config_path.clone(),
                message,
            })?;
        let vb = crate::models::weights::lazy_weights(dir, device, dtype)?;
        let vit_blocks = config.vit_blocks().map_err(|message| ModelError::Config {
            path: config_path.clone(),
            message,
        })?;
        let deepest = vit_blocks.iter().copied().max().unwrap_or(0);
        let backbone = vb.pp("model.vision_backbone");
        let vit =
            VisionTransformer::load(&config.vision_backbone, deepest, backbone.pp("image_vit"))?;
        let connector = Connector::load(&config, backbone)?;
        let llm = Llm::load(&config.llm, vb.pp("model.transformer"), device)?;
        let [height, width] = config.vision_backbone.image_default_input_size;
        let info = ModelInfo {
            model_type: "molmo".into(),
            hidden_size: config.llm.hidden_size,
            num_hidden_states: llm.num_layers() + 1,
            image_size: ImageSize { height, width },
            num_image_tokens: processor.config().tokens_per_crop(),
            promptable: true,
            text_only: false,
            has_text_tower: false,
            text: None,
            can_generate: true,
            otter: None,
            lora: None,
        };
        Ok(Self {
            config,
            processor,
            vit,
            vit_blocks,
            connector,
            llm,
            info,
            device: device.clone(),
            dtype,
        })
    }

    pub fn config(&self) -> &MolmoConfig {
        &self.config
    }

    /// The processor, for preprocessing without borrowing the model.
    pub fn processor(&self) -> &MolmoProcessor {
        &self.processor
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Length of the `hidden_states` tuple (decoder layers + 1).
    pub fn num_hidden_states(&self) -> usize {
        self.llm.num_layers() + 1
    }

    /// The processor's outputs for one image and prompt (CPU only).
    pub fn process(&self, image: &DynamicImage, prompt: &str) -> Result<MolmoInputs> {
        self.processor.process(image, prompt)
    }

    /// Projected image features `[T, tokens_per_crop, D]` of one item's
    /// crops, before they are added to the embeddings.
    pub fn image_features(&self, inputs: &MolmoInputs) -> Result<Tensor> {
        self.check(inputs)?;
        self.encode_images(&inputs.images, &inputs.image_masks)
    }

    fn encode_images(&self, crops: &Tensor, masks: &Tensor) -> Result<Tensor> {
        let crops = crops.to_device(&self.device)?.to_dtype(self.dtype)?;
        let masks = masks.to_device(&self.device)?;
        let (_, blocks) = self.vit.forward(&crops)?;
        let chosen: Vec<&Tensor> = self.vit_blocks.iter().map(|&i| &blocks[i]).collect();
        let features = Tensor::cat(&chosen, 2)?;
        Ok(self.connector.forward(&features, &crops, &masks)?)
    }

    /// Check that `inputs` fit this model.
    fn check(&self, inputs: &MolmoInputs) -> Result<()> {
        let bad = |m: String| Err(ModelError::InvalidInput(m));
        let g = self.config.vision_backbone.grid();
        let p = self.config.vision_backbone.image_patch_size;
        let per_crop = self.processor.config().tokens_per_crop();
        let t = inputs.num_crops();
        if inputs.images.dims() != [t, g * g, p * p * 3]
            || inputs.image_masks.dims() != [t, g * g]
            || inputs.image_input_idx.dims() != [t, per_crop]
        {
            return bad(format!(
                "images {:?}, image_masks {:?}, image_input_idx {:?} do not fit crops of {}x{} patches",
                inputs.images.dims(),
                inputs.image_masks.dims(),
                inputs.image_input_idx.dims(),
                g,
                g
            ));
        }
        let s = inputs.seq_len();
        if s == 0 || s > self.config.llm.max_position_embeddings {
            return bad(format!(
                "{s} tokens; the model takes 1..={}",
                self.config.llm.max_position_embeddings
            ));
        }
        let vocab = self.llm.vocab_size();
        if let Some(id) = inputs.input_ids.iter().find(|&&i| i as usize >= vocab) {
            return bad(format!("token id {id} outside the vocabulary of {vocab}"));
        }
        Ok(())
    }

    /// Embeddings (hidden state 0) of a right-padded batch and the key
    /// padding mask `[B, S]`.
    fn embed_batch(&self, batch: &[&MolmoInputs]) -> Result<(Tensor, Vec<u8>, usize)> {
        if batch.is_empty() {
            return Err(ModelError::InvalidInput("empty batch".into()));
        }
        for item in batch {
            self.check(item)?;
        }
        let s = batch.iter().map(|i| i.seq_len()).max().unwrap_or(0);
        let b = batch.len();
        let mut ids = vec![0u32; b * s];
        let mut keep = vec![0u8; b * s];
        for (r, item) in batch.iter().enumerate() {
            ids[r * s..r * s + item.seq_len()].copy_from_slice(&item.input_ids);
            keep[r * s..r * s + item.seq_len()].fill(1);
        }
        let x = self.llm.embed(&ids, (b, s))?;

        // All crops of the batch in one pass; padding crops are not needed
        // (their features would be dropped by image_input_idx anyway).
        if batch.iter().all(|i| i.num_crops() == 0) {
            return Ok((x, keep, s));
        }
        let crops: Vec<&Tensor> = batch.iter().map(|i| &i.images).collect();
        let masks: Vec<&Tensor> = batch.iter().map(|i| &i.image_masks).collect();
        let features = self.encode_images(&Tensor::cat(&crops, 0)?, &Tensor::cat(&masks, 0)?)?;
        let d = features.dim(2)?;
        let features = features.flatten_to(1)?;
        let mut rows = Vec::new();
        let mut targets = Vec::new();
        let mut row = 0u32;
        for (r, item) in batch.iter().enumerate() {
            let idx = item
                .image_input_idx
                .to_dtype(DType::I64)?
                .flatten_all()?
                .to_vec1::<i64>()?;
            for i in idx {
                if i >= 0 {
                    let i = i as usize;
                    if i >= item.seq_len() {
                        return Err(ModelError::InvalidInput(format!(
                            "image_input_idx {i} past {} tokens",
                            item.seq_len()
                        )));
                    }
                    rows.push(row);
                    targets.push((r * s + i) as u32);
                }
                row += 1;
            }
        }
        let x = if rows.is_empty() {
            x
        } else {
            let n = rows.len();
            let picked = features.index_select(&Tensor::from_vec(rows, n, &self.device)?, 0)?;
            let targets = Tensor::from_vec(targets, n, &self.device)?;
            x.reshape((b * s, d))?
                .index_add(&targets, &picked, 0)?
                .reshape((b, s, d))?
        };
        Ok((x, keep, s))
    }

    /// `position_ids = max(cumsum(mask) - 1, 0)` `[B, S]` and the causal
    /// padding mask `[B, 1, S, S]` of a right-padded batch.
    fn prompt_positions_and_mask(
        &self,
        keep: &[u8],
        b: usize,
        s: usize,
    ) -> Result<(Tensor, Tensor)> {
        let mut positions = Vec::with_capacity(b * s);
        for r in 0..b {
            let mut count = 0u32;
            for &k in &keep[r * s..(r + 1) * s] {
                count += u32::from(k);
                positions.push(count.saturating_sub(1));
            }
        }
        let positions = Tensor::from_vec(positions, (b, s), &self.device)?;
        let keep = Tensor::from_vec(keep.to_vec(), (b, s), &self.device)?;
        Ok((positions, additive_mask(&keep, true)?))
    }

    /// The tapped decoder hidden states for a batch of items of any lengths
    /// and image sizes, right-padded to `S`, the longest item (model dtype
    /// and device). Entry 0 = embeddings with the image features added,
    /// entry `i < L` = input of block `i`, entry `L` = `ln_f` of the last
    /// block's output; blocks past the deepest tap are not run. Row `b`
    /// equals the item run alone on its real positions (`mask`).
    pub fn tapped_hidden_states(
        &self,
        batch: &[&MolmoInputs],
        taps: &Taps,
    ) -> Result<BatchHiddenStates> {
        taps.check(self.num_hidden_states())?;
        let (x, keep, s) = self.embed_batch(batch)?;
        let (positions, mask) = self.prompt_positions_and_mask(&keep, batch.len(), s)?;
        let (layers, _) = self.llm.forward(x, &positions, Some(&mask), None, taps)?;
        let lengths: Vec<usize> = batch.iter().map(|i| i.seq_len()).collect();
        BatchHiddenStates::right_padded(taps.clone(), layers, &lengths)
    }

    /// Every decoder hidden state (`L + 1` entries) of a batch; see
    /// [`Molmo::tapped_hidden_states`].
    pub fn hidden_states(&self, batch: &[&MolmoInputs]) -> Result<BatchHiddenStates> {
        self.tapped_hidden_states(batch, &Taps::all(self.num_hidden_states()))
    }
}

/// Molmo as a served model: every item is an image and a prompt, run through
/// the decoder (`Tower::Language`); there is no standalone vision or text
/// tower to embed with, so an image or a prompt alone is refused (422)
/// rather than guessed at.
impl EmbedModel for Molmo {
    type Input = MolmoInputs;

    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn prepare(
        &self,
        image: Option<&DynamicImage>,
        prompt: Option<&str>,
    ) -> Result<Prepared<MolmoInputs>> {
        let (image, prompt) = image_and_prompt(&self.info, image, prompt)?;
        let inputs = self.process(image, prompt)?;
        let len = inputs.seq_len();
        language_item(inputs, len, self.config.llm.max_position_embeddings)
    }

    fn image_markers(&self) -> &ImageMarkers {
        self.processor.markers()
    }

    fn max_prompt_tokens(&self) -> usize {
        self.config.llm.max_position_embeddings
    }

    fn forward(
        &self,
        tower: Tower,
        batch: &[&MolmoInputs],
        taps: &Taps,
    ) -> Result<BatchHiddenStates> {
        expect_language(&self.info, tower)?;
        self.tapped_hidden_states(batch, taps)
    }

    /// The decoder's hidden states at the positions of the generated tokens
    /// (EOS included when emitted), every row of `batch` decoded together.
    fn generate(
        &self,
        batch: &[Answer<'_, MolmoInputs>],
        taps: &Taps,
    ) -> Result<Vec<Result<BatchHiddenStates>>> {
        Ok(crate::models::greedy::as_hidden_states(
            self.generate_batch(batch, taps)?,
            taps,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::test_support::max_diff;

    const _: () = {
        const fn shared<T: Send + Sync>() {}
        shared::<Molmo>();
        shared::<MolmoProcessor>();
    };

    /// `$PROMPTLAM_MOLMO_FIXTURES`, default `<repo>/.deps/fixtures/molmo`
    /// (`make setup` unpacks it from `tests/fixtures/molmo.tar.xz`).
    fn fixtures() -> std::path::PathBuf {
        let dir = std::env::var_os("PROMPTLAM_MOLMO_FIXTURES")
            .map(std::path::PathBuf::from)
            .unwrap_or_else(|| {
                Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/fixtures/molmo")
            });
        assert!(
            dir.join("README.md").is_file(),
            "Molmo fixtures not found at {}: run `make setup` (it unpacks tests/fixtures/molmo.tar.xz), or set PROMPTLAM_MOLMO_FIXTURES",
            dir.display()
        );
        dir
    }

    #[test]
    fn vit_blocks_match_the_reference_intermediates() {
        let dir = fixtures();
        let m = Molmo::load(&dir.join("tiny-d"), &Device::Cpu, DType::F32).unwrap();
        let p = candle_core::safetensors::load(
            dir.join("expected/processor/synth_320x240.safetensors"),
            &Device::Cpu,
        )
        .unwrap();
        let want = candle_core::safetensors::load(
            dir.join("expected/tiny-d/vision__synth_320x240.safetensors"),
            &Device::Cpu,
        )
        .unwrap();
        let (embed, blocks) = m.vit.forward(&p["images"]).unwrap();
        assert!(max_diff(&embed, &want["vit_embed"]) < 1e-4);
        // Only the blocks up to the deepest of vit_layers [-2, -4] are loaded.
        assert_eq!(blocks.len(), 3);
        for (i, b) in blocks.iter().enumerate() {
            let err = max_diff(b, &want["vit_hidden"].get(i).unwrap());
            assert!(err < 1e-4, "block {i}: {err}");
        }
    }

    /// Parameters of a checkpoint with config `c`, from the shapes the
    /// loaders ask for (every ViT block counted, as checkpoints store them).
    fn parameter_count(c: &MolmoConfig) -> usize {
        let l = &c.llm;
        let d = l.hidden_size;
        let kv = l.kv_heads() * l.head_dim();
        let qkv = d + 2 * kv;
        let ff = l.intermediate_size / 2;
        let block = 2 * d
            + qkv * d
            + if l.qkv_bias { qkv } else { 0 }
            + if l.attention_layer_norm { d + kv } else { 0 }
            + d * d
            + l.intermediate_size * d
            + d * ff;
        let lm_head = if l.weight_tying {
            0
        } else {
            l.embedding_size() * d
        };
        let llm = (l.embedding_size() + l.additional_vocab_size) * d
            + l.num_hidden_layers * block
            + d
            + lm_head;
        let v = &c.vision_backbone;
        let e = v.image_emb_dim;
        let (q, k) = (
            v.image_num_heads * v.image_head_dim,
            v.image_num_key_value_heads * v.image_head_dim,
        );
        let attention = (q + 2 * k) * (e + 1) + e * q + e;
        let mlp = v.image_mlp_dim * (e + 1) + e * v.image_mlp_dim + e;
        let patch = v.image_patch_size * v.image_patch_size * 3;
        let vit = patch * e
            + e
            + v.image_num_pos * e
            + 2 * e
            + v.image_num_layers * (4 * e + attention + mlp);
        let input = c.vit_layers.len() * e;
        let connector = 2 * input + 3 * (e * input + e) + (e * e + e) + 2 * ff * e + d * ff;
        llm + vit + connector
    }

    #[test]
    fn parameter_count_fits_the_fixtures_and_sizes_molmo_7b_d() {
        let dir = fixtures();
        for name in ["tiny-d", "tiny-o"] {
            let path = dir.join(name).join("config.json");
            let c: MolmoConfig = parse_config(read_json(&path).unwrap(), &path).unwrap();
            let stored: usize = candle_core::safetensors::load(
                dir.join(name).join("model.safetensors"),
                &Device::Cpu,
            )
            .unwrap()
            .values()
            .map(Tensor::elem_count)
            .sum();
            assert_eq!(parameter_count(&c), stored, "{name}");
        }
        // allenai/Molmo-7B-D-0924's config.json (Qwen2-7B decoder); the
        // vision side is the hard-coded default.
        let c: MolmoConfig = serde_json::from_str(
            r#"{"hidden_size": 3584, "intermediate_size": 37888, "num_attention_heads": 28,
                "num_key_value_heads": 4, "num_hidden_layers": 28, "vocab_size": 152064,
                "embedding_size": 152064, "additional_vocab_size": 128, "qkv_bias": true,
                "weight_tying": false}"#,
        )
        .unwrap();
        let n = parameter_count(&c);
        assert_eq!(n, 8_021_025_280);
        println!(
            "Molmo-7B-D: {n} parameters, {:.2} GiB at bf16",
            (2 * n) as f64 / (1u64 << 30) as f64
        );
    }

    #[test]
    fn config_defaults_are_molmo_7b() {
        let c: MolmoConfig = serde_json::from_str(r#"{"hidden_size": 3584}"#).unwrap();
        assert_eq!(c.llm.hidden_size, 3584);
        assert_eq!(c.vision_backbone.image_num_layers, 23);
        assert_eq!(c.vit_layers, vec![-2, -9]);
        assert_eq!(c.vit_blocks().unwrap(), vec![21, 14]);
        assert!(c.validate(&ProcessorConfig::default()).is_ok());
        let bad = MolmoConfig {
            vit_layers: vec![-24],
            ..c.clone()
        };
        assert!(bad.validate(&ProcessorConfig::default()).is_err());
        let bad = MolmoConfig {
            image_pooling_2d: "attention".into(),
            ..c
        };
        assert!(bad.validate(&ProcessorConfig::default()).is_err());
    }
}
