//! `InstructBlipProcessor` as transformers 5 runs it, with the PIL backend
//! of its image processor (`BlipImageProcessorPil`; the torchvision
//! `BlipImageProcessor` resizes differently): the image converted to RGB,
//! resized to `size` (height × width; an int is a square) with Pillow's
//! BICUBIC unless `resample` says otherwise, rescaled and normalized
//! (OpenAI CLIP's mean and std by default). The prompt is used as written —
//! the checkpoint has no chat template; its model card and LAVIS's
//! `Blip2VicunaInstruct.generate` pass the instruction itself — and goes
//! through two tokenizers: the Q-Former's (`qformer_tokenizer/`, BERT
//! WordPiece, `[CLS] … [SEP]`) gives `qformer_input_ids`; the language
//! model's gives `num_query_tokens` image tokens, then the prompt's ids with
//! its special tokens (the BOS after the image tokens, as the processor puts
//! it). Neither tokenizer pads or truncates.

use std::path::Path;

use candle_core::{Device, Tensor};
use image::DynamicImage;
use tokenizers::Tokenizer;

use crate::models::vlm::{bad, processor_configs};
use crate::models::{ImageMarkers, ModelError, Result};
use crate::preprocess::{ImageProcessor, OPENAI_CLIP_MEAN, OPENAI_CLIP_STD, ProcessorKind};

/// The image token `InstructBlipProcessor` places `num_query_tokens` times.
const IMAGE_TOKEN: &str = "<image>";

/// One image and prompt, processed.
#[derive(Debug, Clone)]
pub struct InstructBlipInput {
    /// The language model's ids: the image tokens, then the prompt's.
    pub input_ids: Vec<u32>,
    /// The Q-Former tokenizer's ids of the prompt.
    pub qformer_input_ids: Vec<u32>,
    /// `[1, 3, height, width]` `f32` on the CPU.
    pub pixel_values: Tensor,
}

impl InstructBlipInput {
    pub fn seq_len(&self) -> usize {
        self.input_ids.len()
    }
}

/// The image processor and both tokenizers of a checkpoint.
pub struct InstructBlipProcessor {
    steps: ImageProcessor,
    /// `(height, width)` of every image.
    pub size: (u32, u32),
    /// Image tokens placed before the prompt (`num_query_tokens`).
    pub num_query_tokens: usize,
    pub image_token_id: u32,
    tokenizer: Tokenizer,
    qformer_tokenizer: Tokenizer,
    /// Positions of the Q-Former: the longest instruction it takes.
    qformer_positions: usize,
    markers: ImageMarkers,
}

/// `dir/tokenizer.json`, without the padding or truncation it may carry
/// (transformers turns both off for a call that asks for neither).
fn tokenizer(dir: &Path) -> Result<Tokenizer> {
    let err = |message: String| ModelError::Tokenizer {
        dir: dir.to_path_buf(),
        message,
    };
    let mut t = Tokenizer::from_file(dir.join("tokenizer.json"))
        .map_err(|e| err(format!("reading tokenizer.json: {e}")))?;
    t.with_padding(None);
    t.with_truncation(None).map_err(|e| err(e.to_string()))?;
    Ok(t)
}

impl InstructBlipProcessor {
    /// From `processor_config.json` (transformers 5: the image processor
    /// under `image_processor`, `num_query_tokens` beside it) or the hub's
    /// `preprocessor_config.json` + `processor_config.json`, the top-level
    /// tokenizer and `qformer_tokenizer/`; `image_token_id` is the config's,
    /// which the tokenizer's image token must be, and `qformer_positions`
    /// the Q-Former's `max_position_embeddings`.
    pub fn load(dir: &Path, image_token_id: u32, qformer_positions: usize) -> Result<Self> {
        let (top, path, mut images) = processor_configs(dir, "an InstructBLIP")?;
        let num_query_tokens = top
            .get("num_query_tokens")
            .and_then(|v| v.as_u64())
            .ok_or_else(|| {
                bad(
                    &dir.join("processor_config.json"),
                    "no num_query_tokens: transformers 5's processor needs it to place the image tokens",
                )
            })? as usize;
        let flag = |key: &str| images.get(key).and_then(|v| v.as_bool());
        for (key, why) in [
            ("do_center_crop", "BLIP's processor has no crop"),
            ("do_pad", "BLIP's processor does not pad"),
        ] {
            if flag(key) == Some(true) {
                return Err(bad(&path, format!("{key} true is not supported: {why}")));
            }
        }
        if flag("do_resize") == Some(false) {
            return Err(bad(
                &path,
                "do_resize false is not supported: the tower takes one image size",
            ));
        }
        let object = images
            .as_object_mut()
            .ok_or_else(|| bad(&path, "not a JSON object"))?;
        // `null` is the class default.
        object.retain(|_, v| !v.is_null());
        // BlipImageProcessorPil's defaults: 384 px, BICUBIC, OpenAI CLIP's
        // statistics; an int size is a square (`default_to_square`).
        match object.get("size").cloned() {
            None => {
                object.insert(
                    "size".into(),
                    serde_json::json!({"height": 384, "width": 384}),
                );
            }
            Some(serde_json::Value::Number(n)) => {
                object.insert("size".into(), serde_json::json!({"height": n, "width": n}));
            }
            Some(serde_json::Value::Object(o))
                if !(o.contains_key("height") && o.contains_key("width")) =>
            {
                return Err(bad(&path, "size needs a height and a width"));
            }
            Some(_) => {}
        }
        object.entry("resample").or_insert(3.into());
        object
            .entry("image_mean")
            .or_insert(serde_json::json!(OPENAI_CLIP_MEAN));
        object
            .entry("image_std")
            .or_insert(serde_json::json!(OPENAI_CLIP_STD));
        for key in ["image_processor_type", "do_center_crop", "crop_size"] {
            object.remove(key);
        }
        let steps = ImageProcessor::from_json(&images.to_string(), ProcessorKind::Siglip)?;
        let size = steps
            .output_size()
            .ok_or_else(|| bad(&path, "the resize must give one size"))?;
        let tokenizer = tokenizer(dir)?;
        let qformer_tokenizer = self::tokenizer(&dir.join("qformer_tokenizer"))?;
        // The token transformers 5's processor expands: `<image>`, added as
        // a special token where the tokenizer has none (a tokenizer naming
        // its own `image_token` makes that processor fail).
        let image_token = IMAGE_TOKEN;
        let tokenizer_path = dir.join("tokenizer.json");
        let id = tokenizer.token_to_id(image_token);
        if id != Some(image_token_id) {
            return Err(bad(
                &tokenizer_path,
                format!(
                    "the tokenizer's image token `{image_token}` is {id:?}, not the config's image_token_index {image_token_id}"
                ),
            ));
        }
        Ok(Self {
            steps,
            size,
            num_query_tokens,
            image_token_id,
            tokenizer,
            qformer_tokenizer,
            qformer_positions,
            markers: ImageMarkers::new([image_token]),
        })
    }

    /// What a prompt must not hold: the image token, which the tokenizer
    /// would read as one more image position.
    pub fn markers(&self) -> &ImageMarkers {
        &self.markers
    }

    /// The pixel values `[1, 3, height, width]` of one image.
    pub fn pixels(&self, image: &DynamicImage) -> Result<Tensor> {
        let (w, h) = (image.width(), image.height());
        if w == 0 || h == 0 {
            return Err(ModelError::UnservableImage(format!(
                "the image is {w}x{h}: it has no pixels"
            )));
        }
        Ok(self
            .steps
            .preprocess(image)?
            .unsqueeze(0)?
            .to_device(&Device::Cpu)?)
    }

    /// The processor's outputs for one image and prompt.
    pub fn process(&self, image: &DynamicImage, prompt: &str) -> Result<InstructBlipInput> {
        let encode = |t: &Tokenizer| {
            t.encode(prompt, true)
                .map(|e| e.get_ids().to_vec())
                .map_err(|e| ModelError::InvalidInput(format!("tokenizing the prompt: {e}")))
        };
        let qformer_input_ids = encode(&self.qformer_tokenizer)?;
        if qformer_input_ids.len() > self.qformer_positions {
            return Err(ModelError::PromptTooLong {
                max_tokens: self.qformer_positions,
            });
        }
        let text = encode(&self.tokenizer)?;
        let mut input_ids = vec![self.image_token_id; self.num_query_tokens];
        input_ids.extend(text);
        Ok(InstructBlipInput {
            input_ids,
            qformer_input_ids,
            pixel_values: self.pixels(image)?,
        })
    }
}
