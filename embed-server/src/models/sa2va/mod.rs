//! Sa2VA (`sa2va_chat`; ByteDance/Sa2VA-4B) as its remote code
//! (`Sa2VAChatModel.predict_forward` of bytedance/Sa2VA's
//! `projects/llava_sam2/hf/models/`) prompts it with an image: InternVL2.5's
//! model in InternVL's original layout ([`InternVl`]: InternViT on GotOcr2
//! tiles of the tower's side, 1 to 12 of them plus the thumbnail as
//! `preparing_for_generation` fixes them; pixel shuffle 0.5, `mlp1`, a
//! Qwen2 decoder), with Sa2VA's own prompt: `"<image>" + prompt`, its
//! `<image>` replaced by `<img>` + `<IMG_CONTEXT>` per feature + `</img>`,
//! inside the xtuner template `config.json` names (`templates.py`'s
//! `INSTRUCTION`, no system turn) rather than the tokenizer's chat
//! template. An answer ends at the tokenizer's EOS or once its decoded
//! text (line breaks dropped) ends with one of the template's stop words,
//! as `StopWordStoppingCriteria` stops. SAM2 (`grounding_encoder.*`) and
//! `text_hidden_fcs.*` make masks from `[SEG]` states, never embeddings:
//! their weights are never read.

mod config;

use std::path::Path;

use candle_core::{DType, Device};

pub use config::Sa2vaConfig;

use super::chat::{ChatTemplate, ImagePrompter, ImageSlot, token_text};
use super::internvl::InternVl;
use super::{Result, read_config, read_json};

/// What `predict_forward` writes for the image before the prompt.
const IMAGE: &str = "<image>";

/// Loads a Sa2VA checkpoint as the composed InternVL model with Sa2VA's
/// prompt and stops.
pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<InternVl> {
    let config = read_config(dir, Sa2vaConfig::from_value)?;
    let tokenizer_config = dir.join("tokenizer_config.json");
    let eos_text = if tokenizer_config.is_file() {
        token_text(&read_json(&tokenizer_config)?, "eos_token")
    } else {
        String::new()
    };
    let mut eos = Vec::new();
    let (instruction, stop_words) = (config.instruction, config.stop_words);
    let mut model = InternVl::load_with(dir, config.internvl, device, dtype, |image_token, _| {
        let template = ChatTemplate::with_string_content(
            dir.join("config.json"),
            instruction.to_string(),
            IMAGE,
        )?;
        let slot = ImageSlot::StringMarker {
            content: IMAGE,
            marker: IMAGE,
        };
        let prompter = ImagePrompter::with_template(dir, template, image_token, slot)?;
        eos.extend(prompter.token_id(&eos_text));
        Ok(prompter)
    })?;
    model.set_stops(eos, stop_words.iter().map(|w| w.to_string()).collect());
    Ok(model)
}
