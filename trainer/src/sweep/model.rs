//! What a sweep records of its model, so that sweeps made anywhere (one
//! per model, on a cluster or in turn on one machine) can be compared
//! later without a server: its name and revision (which tell two sweeps of
//! the same model apart from sweeps of different ones), its kind (the
//! paper compares image encoders, chat VLMs and embedding VLMs), and the
//! short label the cross-model tables and figures use.

use serde::{Deserialize, Serialize};

use crate::encode::ServedModel;

/// The classes of model the paper's benchmark compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// Not promptable (CLIP, DINOv2): one `noprompt` entry per layer × reduce.
    ImageEncoder,
    /// A chat VLM that takes a prompt but cannot generate an answer here.
    Promptable,
    /// A chat VLM that takes a prompt and generates (`source: generated`).
    Generative,
    /// An embedding VLM (VLM2Vec, E5-V, UniME): trained for promptable
    /// embeddings. The server cannot tell one from a chat VLM, so the sweep
    /// is told (`--embedding-vlm`).
    Embedding,
}

impl ModelKind {
    /// The kind of `model`; `embedding` when the user says it is an
    /// embedding VLM.
    pub fn of(model: &ServedModel, embedding: bool) -> Self {
        if embedding {
            Self::Embedding
        } else if !model.promptable {
            Self::ImageEncoder
        } else if model.can_generate {
            Self::Generative
        } else {
            Self::Promptable
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::ImageEncoder => "image encoder",
            Self::Promptable => "chat VLM (promptable)",
            Self::Generative => "chat VLM (generative)",
            Self::Embedding => "embedding VLM",
        }
    }
}

/// The served model, as the plan header records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelRecord {
    /// `/info`'s name: the hub id or folder the server was started with.
    pub name: String,
    pub revision: Option<String>,
    pub model_type: String,
    pub hidden_size: usize,
    pub kind: ModelKind,
    /// The name in tables and figures (`--label`, else [`short_name`]).
    pub label: String,
}

impl ModelRecord {
    pub fn new(model: &ServedModel, embedding: bool, label: Option<&str>) -> Self {
        Self {
            name: model.name.clone(),
            revision: model.revision.clone(),
            model_type: model.model_type.clone(),
            hidden_size: model.hidden_size,
            kind: ModelKind::of(model, embedding),
            label: label.map_or_else(|| short_name(&model.name), str::to_string),
        }
    }
}

/// The last component of a hub id or path (`allenai/Molmo-7B-D-0924` ->
/// `Molmo-7B-D-0924`, `/models/dinov2/` -> `dinov2`), as the paper's
/// figures shorten names.
pub fn short_name(name: &str) -> String {
    let trimmed = name.trim_end_matches(['/', '\\']);
    trimmed
        .rsplit(['/', '\\'])
        .next()
        .filter(|s| !s.is_empty())
        .unwrap_or(trimmed)
        .to_string()
}

/// A folder name for a model: its short name with every character but
/// ASCII letters, digits, `.`, `_` and `-` replaced by `-`.
pub fn slug(name: &str) -> String {
    let slug: String = short_name(name)
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') {
                c
            } else {
                '-'
            }
        })
        .collect();
    match slug.trim_matches('.') {
        "" => "model".to_string(),
        s => s.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_shorten_to_their_last_component_and_slugs_are_folder_safe() {
        assert_eq!(short_name("allenai/Molmo-7B-D-0924"), "Molmo-7B-D-0924");
        assert_eq!(short_name("/tmp/tiny/dinov2/"), "dinov2");
        assert_eq!(short_name("dinov2"), "dinov2");
        assert_eq!(
            slug("Qwen/Qwen2.5-VL-7B-Instruct"),
            "Qwen2.5-VL-7B-Instruct"
        );
        assert_eq!(slug("/m/my model:v1"), "my-model-v1");
        assert_eq!(slug(".."), "model");
        assert_eq!(slug("/"), "model");
    }
}
