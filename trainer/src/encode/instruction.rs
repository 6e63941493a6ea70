//! `trainer encode --instruction`: the dataset's task instruction through
//! the served model's text tower, stored as `/instructions/KEY` [D] f32
//! beside the trajectories: UniVLA's language input (`lam.instruction =
//! KEY`). The paper encodes MetaWorld's task instructions with a
//! pretrained T5 encoder; any served text tower (CLIP's, SigLIP's, a text
//! encoder's) gives one vector per instruction here, pooled over its
//! tokens as `reduce` says.
//!
//! A dataset holds one task, so it has one instruction; encoding again
//! with the same model and options finds the key and sends nothing.

use std::path::Path;

use promptlam_env::dataset::write_text;
use serde::Serialize;

use super::key::KeySpec;
use super::{Client, EncodeError, Reduce, Source, data_err, dataset_task};
use crate::data::INSTRUCTIONS_GROUP;
use crate::prompts::PromptSpec;

/// What to embed and how.
#[derive(Debug, Clone)]
pub struct InstructionOptions {
    /// Filled with the dataset's task.
    pub prompt: PromptSpec,
    pub layer: i64,
    pub reduce: Reduce,
}

impl InstructionOptions {
    /// `prompt`, or the task instruction itself.
    pub fn new(prompt: Option<PromptSpec>, layer: i64, reduce: Reduce) -> Self {
        Self {
            prompt: prompt.unwrap_or_else(PromptSpec::instruction),
            layer,
            reduce,
        }
    }
}

/// What one `encode --instruction` did.
#[derive(Debug, Clone, Serialize)]
pub struct InstructionSummary {
    pub key: String,
    pub model: String,
    pub revision: Option<String>,
    /// The instruction as sent.
    pub text: String,
    pub hidden_size: usize,
    /// False when the dataset had the key already.
    pub encoded: bool,
}

#[derive(Serialize)]
struct TextItem<'a> {
    prompt: &'a str,
}

#[derive(Serialize)]
struct TextRequest<'a> {
    items: [TextItem<'a>; 1],
    layer: i64,
    source: &'static str,
    reduce: &'static str,
    normalize: bool,
    encoding: &'static str,
    dtype: &'static str,
}

/// Embeds the task instruction of the dataset at `path` (unless it has the
/// key already) and stores it.
pub fn encode_instruction(
    path: &Path,
    client: &Client,
    options: &InstructionOptions,
) -> Result<InstructionSummary, EncodeError> {
    let err = data_err(path);
    let task = dataset_task(path)?;
    let model = client.model()?;
    let Some(text_tower) = model.text else {
        return Err(EncodeError::Options(format!(
            "the served model `{}` ({}) has no text tower, so it cannot embed the task instruction; serve a text encoder (T5) or a CLIP/SigLIP checkpoint",
            model.name, model.model_type
        )));
    };
    let text = options.prompt.fill(task);
    let spec = KeySpec {
        model: model.name.clone(),
        revision: model.revision.clone(),
        prompt_name: Some(options.prompt.name.clone()),
        prompt: Some(text.clone()),
        layer: options.layer,
        source: Source::Prompt.as_str().into(),
        reduce: options.reduce.as_str().into(),
        image_size: None,
    };
    let key = spec.key();
    let summary = |encoded| InstructionSummary {
        key: key.clone(),
        model: model.name.clone(),
        revision: model.revision.clone(),
        text: text.clone(),
        hidden_size: text_tower.hidden_size,
        encoded,
    };
    let h5 = |e: hdf5::Error| err(e.to_string());
    let file = hdf5::File::open_rw(path).map_err(h5)?;
    let group = if file.link_exists(INSTRUCTIONS_GROUP) {
        file.group(INSTRUCTIONS_GROUP).map_err(h5)?
    } else {
        file.create_group(INSTRUCTIONS_GROUP).map_err(h5)?
    };
    if group.link_exists(&key) {
        return Ok(summary(false));
    }
    let body = serde_json::to_vec(&TextRequest {
        items: [TextItem { prompt: &text }],
        layer: options.layer,
        source: Source::Prompt.as_str(),
        reduce: options.reduce.as_str(),
        normalize: false,
        encoding: "base64",
        dtype: "f32",
    })
    .map_err(|e| EncodeError::Options(e.to_string()))?;
    let vector = client
        .embed(&body, 1, 1, text_tower.hidden_size)?
        .into_iter()
        .next()
        .unwrap_or_default();
    if vector.len() != text_tower.hidden_size || vector.iter().any(|v| !v.is_finite()) {
        return Err(err(format!(
            "the server gave not one finite vector of {} for the instruction",
            text_tower.hidden_size
        )));
    }
    // Under a temporary name, then linked: a crash leaves nothing or all.
    let tmp = format!("{key}.partial");
    if group.link_exists(&tmp) {
        group.unlink(&tmp).map_err(h5)?;
    }
    let ds = group
        .new_dataset::<f32>()
        .shape([vector.len()])
        .create(tmp.as_str())
        .map_err(h5)?;
    ds.write_raw(&vector).map_err(h5)?;
    let attrs = [
        ("model", spec.model.as_str()),
        ("revision", spec.revision.as_deref().unwrap_or("")),
        ("model_type", model.model_type.as_str()),
        ("prompt_name", options.prompt.name.as_str()),
        ("prompt", text.as_str()),
        ("reduce", spec.reduce.as_str()),
    ];
    for (name, value) in attrs {
        write_text(&ds, name, value).map_err(h5)?;
    }
    ds.new_attr::<i64>()
        .create("layer")
        .and_then(|a| a.write_scalar(&options.layer))
        .map_err(h5)?;
    group.relink(&tmp, &key).map_err(h5)?;
    file.flush().map_err(h5)?;
    Ok(summary(true))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_instruction_is_the_tasks_description() {
        let options = InstructionOptions::new(None, -1, Reduce::Mean);
        assert_eq!(options.prompt.name, "instruction");
        assert_eq!(
            options.prompt.fill(promptlam_env::Task::DrawerOpen),
            "open the drawer"
        );
        let custom = InstructionOptions::new(Some("[task-obj]".parse().unwrap()), -2, Reduce::Last);
        assert_eq!(custom.prompt.fill(promptlam_env::Task::Push), "puck");
    }
}
