//! The one error type of every family, at the bottom of `models`: it names
//! no family, so any module can return it.

use std::path::PathBuf;

use crate::preprocess::PreprocessError;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("parsing {path}: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{path} has no string `model_type`")]
    MissingModelType { path: PathBuf },
    #[error("unsupported model_type `{found}`; supported: {supported}")]
    UnknownModelType {
        found: String,
        /// The registry's `model_type`s, comma-separated.
        supported: String,
    },
    #[error("invalid config {path}: {message}")]
    Config { path: PathBuf, message: String },
    #[error("no weights in {dir}: expected model.safetensors or model.safetensors.index.json")]
    NoWeights { dir: PathBuf },
    #[error("tokenizer in {dir}: {message}")]
    Tokenizer { dir: PathBuf, message: String },
    #[error("model `{model_type}` has no text tower: send an image without a prompt")]
    NoTextTower { model_type: String },
    #[error(
        "model `{model_type}` is not promptable: an item is an image or (for models with a text tower) a prompt, not both"
    )]
    NotPromptable { model_type: String },
    #[error("model `{model_type}` is a text-only encoder: send a prompt without an image")]
    TextOnly { model_type: String },
    #[error("model `{model_type}` is promptable: every item needs an image and a prompt together")]
    NeedsImageAndPrompt { model_type: String },
    #[error(
        "model `{model_type}` has no OTTER text-aware features: source=otter needs a CLIP checkpoint with both towers"
    )]
    NoTextAware { model_type: String },
    #[error("model `{model_type}` is an encoder: it cannot generate (use source=prompt)")]
    NotGenerative { model_type: String },
    /// A prompt holding text the processor would read as an image
    /// placeholder ([`ImageMarkers`](super::ImageMarkers)).
    #[error(
        "the prompt contains `{marker}`, which this model's processor reads as an image placeholder (it would get image tokens without an image); remove or rewrite it"
    )]
    ImageMarkerInPrompt { marker: String },
    #[error("the prompt has more than the {max_tokens} tokens this model takes; shorten it")]
    PromptTooLong { max_tokens: usize },
    #[error(
        "{prompt_tokens} prompt tokens + max_new_tokens {max_new_tokens} exceed the model's {max_positions} positions: ask for at most {}",
        max_positions.saturating_sub(*prompt_tokens)
    )]
    TooManyNewTokens {
        prompt_tokens: usize,
        max_new_tokens: usize,
        max_positions: usize,
    },
    /// The request was abandoned (its client left or its deadline passed)
    /// while the model worked on it.
    #[error("the request was abandoned while the model ran it")]
    Cancelled,
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// An image this family's processor cannot take (e.g. too thin).
    #[error("{0}")]
    UnservableImage(String),
    #[error(transparent)]
    Preprocess(#[from] PreprocessError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, ModelError>;
