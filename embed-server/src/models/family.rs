//! What a family is to the rest of the server: [`EmbedModel`], the
//! [`ModelInfo`] it declares, the items it prepares and the hidden states it
//! returns. Every family imports this module; it imports no family.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use image::DynamicImage;
use serde::Serialize;
use utoipa::ToSchema;

use super::error::{ModelError, Result};
use super::lora::LoraInfo;
use super::markers::ImageMarkers;
use crate::pooling::{Reduce, Source};
use crate::preprocess::{ImageProcessor, ProcessorKind};

/// `(height, width)` in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct ImageSize {
    pub height: usize,
    pub width: usize,
}

/// How a batch of prompts is padded (always on the right), mirroring how each
/// family is used with transformers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum TextPadding {
    /// To the longest prompt of the batch (`padding=True`): CLIP.
    Longest,
    /// To `max_length` (`padding="max_length"`), as SigLIP was trained.
    MaxLength,
}

/// What `source: otter` gives, for `/info`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct OtterInfo {
    /// Width of the features: CLIP's joint space (`projection_dim`).
    pub projection_dim: usize,
    /// Text-token rows averaged: OTTER's 15 first positions, or all the text
    /// tower takes when fewer.
    pub text_tokens: usize,
    /// The softmax temperature over patches.
    pub temperature: f64,
}

/// What a text tower takes and gives.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, ToSchema)]
pub struct TextTowerInfo {
    pub hidden_size: usize,
    /// Length of the text tower's `hidden_states` (layers + 1).
    pub num_hidden_states: usize,
    /// Prompts are truncated to this many tokens (`max_position_embeddings`).
    pub max_length: usize,
    pub padding: TextPadding,
}

/// What a loaded model is, for `/info` and for request validation.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct ModelInfo {
    /// `model_type` from `config.json`, as written there.
    pub model_type: String,
    /// Width of the hidden states an image gives: the vision tower's, or for
    /// promptable models the language model's.
    pub hidden_size: usize,
    /// Length of the `hidden_states` an image gives (layers + 1): valid
    /// `layer` values are `-num_hidden_states..num_hidden_states`.
    pub num_hidden_states: usize,
    /// Size of the pixel values [`EmbedModel::preprocess`] produces; for
    /// promptable models the size of one crop (an image gives several).
    pub image_size: ImageSize,
    /// Tokens per image in the vision hidden states; for promptable models
    /// per crop.
    pub num_image_tokens: usize,
    /// Whether an item is an image and a prompt together, run through the
    /// language model (Molmo), rather than an image or a prompt alone.
    pub promptable: bool,
    /// Whether an item is a prompt alone (T5): no image is taken, the image
    /// fields are 0, and `hidden_size`/`num_hidden_states` are the text
    /// tower's.
    pub text_only: bool,
    pub has_text_tower: bool,
    /// Present exactly when `has_text_tower`.
    pub text: Option<TextTowerInfo>,
    /// Whether the model can produce a greedy answer (`source: generated`).
    pub can_generate: bool,
    /// OTTER's text-aware features (`source: otter`), for CLIP checkpoints
    /// with both towers.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub otter: Option<OtterInfo>,
    /// The LoRA adapter merged into the weights at load, if any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lora: Option<LoraInfo>,
}

impl ModelInfo {
    /// The sources this model serves besides `prompt` and `generated`, as
    /// the rules the service checks a request against.
    pub fn extra_sources(&self) -> Vec<SourceRule> {
        self.otter
            .iter()
            .map(|otter| SourceRule {
                source: Source::Otter,
                width: otter.projection_dim,
                image_and_prompt: true,
                reduce: Some(Reduce::Mean),
                last_layer_only: true,
            })
            .collect()
    }
}

/// A source a family serves beyond its towers' hidden states (`prompt`)
/// and greedy answers (`generated`): what its vectors are and what a
/// request for it must be. The service checks requests against these, so
/// it names no family.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SourceRule {
    pub source: Source,
    /// Width of its vectors.
    pub width: usize,
    /// An item is an image and its prompt together (every other source of
    /// a model that is not promptable takes one or the other).
    pub image_and_prompt: bool,
    /// The one `reduce` its rows are pooled with, if it takes one only.
    pub reduce: Option<Reduce>,
    /// It reads the last entry of `hidden_states` only.
    pub last_layer_only: bool,
}

/// One request item after preprocessing (on the CPU pool), ready to batch:
/// the family's own input type, the tower that runs it, and its length.
#[derive(Debug, Clone)]
pub struct Prepared<I> {
    pub input: I,
    pub tower: Tower,
    /// Positions the item adds to a batch (its cost).
    pub tokens: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Tower {
    Vision,
    Text,
    /// The language model of a promptable model, over image + prompt.
    Language,
    /// Both towers of a CLIP model over an image and its prompt, to OTTER's
    /// text-aware features (`source: otter`).
    TextAware,
}

impl Tower {
    pub const ALL: [Tower; 4] = [
        Tower::Vision,
        Tower::Text,
        Tower::Language,
        Tower::TextAware,
    ];
}

/// Which entries of the `hidden_states` tuple a forward keeps: resolved,
/// sorted, distinct indices. Families drop every other entry as soon as it
/// is used and stop after the deepest tap, so a request for one layer does
/// not hold (or compute) the whole tuple.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Taps(Vec<usize>);

impl Taps {
    pub fn new(indices: impl IntoIterator<Item = usize>) -> Self {
        let mut v: Vec<usize> = indices.into_iter().collect();
        v.sort_unstable();
        v.dedup();
        Self(v)
    }

    /// Every entry of a tuple of `count`.
    pub fn all(count: usize) -> Self {
        Self((0..count).collect())
    }

    pub fn indices(&self) -> &[usize] {
        &self.0
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    pub fn contains(&self, index: usize) -> bool {
        self.0.binary_search(&index).is_ok()
    }

    /// The deepest entry asked for.
    pub fn deepest(&self) -> Option<usize> {
        self.0.last().copied()
    }

    /// Both sets together.
    pub fn union(&self, other: &Taps) -> Taps {
        Taps::new(self.0.iter().chain(&other.0).copied())
    }

    /// Checks every index against a tuple of `count`.
    pub fn check(&self, count: usize) -> Result<()> {
        match self.deepest() {
            Some(d) if d >= count => Err(ModelError::InvalidInput(format!(
                "hidden state {d} asked for; the model has {count}"
            ))),
            _ => Ok(()),
        }
    }
}

/// Runs a stack of `layers` over `first` (hidden state 0), keeping the
/// tapped hidden states (entry `i` is the output of layer `i - 1`) and
/// stopping after the deepest tap.
pub(crate) fn run_tapped<L>(
    layers: &[L],
    first: Tensor,
    taps: &Taps,
    mut forward: impl FnMut(&L, &Tensor) -> candle_core::Result<Tensor>,
) -> candle_core::Result<Vec<Tensor>> {
    let mut kept = Vec::with_capacity(taps.indices().len());
    let deepest = match taps.deepest() {
        Some(d) => d.min(layers.len()),
        None => return Ok(kept),
    };
    let mut x = first;
    for i in 0..=deepest {
        if i > 0 {
            x = forward(&layers[i - 1], &x)?;
        }
        if taps.contains(i) {
            kept.push(x.clone());
        }
    }
    Ok(kept)
}

/// The tapped entries of a batch's `hidden_states` (`[B, T, D]` each, in the
/// order of `taps`) and which positions are real (`mask` `[B, T]` `u8`,
/// 1 = token, 0 = padding).
#[derive(Debug, Clone)]
pub struct BatchHiddenStates {
    pub taps: Taps,
    pub layers: Vec<Tensor>,
    pub mask: Tensor,
}

impl BatchHiddenStates {
    /// Right-padded rows: row `b` is real on positions `0..lengths[b]`.
    pub fn right_padded(taps: Taps, layers: Vec<Tensor>, lengths: &[usize]) -> Result<Self> {
        let t = match layers.first() {
            Some(l) => l.dim(1)?,
            None => return Err(ModelError::InvalidInput("no hidden states".into())),
        };
        let mut m = Vec::with_capacity(lengths.len() * t);
        for &len in lengths {
            m.extend((0..t).map(|i| u8::from(i < len)));
        }
        let mask = Tensor::from_vec(m, (lengths.len(), t), layers[0].device())?;
        Self::new(taps, layers, mask)
    }

    /// Checks that there is one tensor per tap.
    pub fn new(taps: Taps, layers: Vec<Tensor>, mask: Tensor) -> Result<Self> {
        if taps.indices().len() != layers.len() {
            return Err(ModelError::InvalidInput(format!(
                "{} hidden states for {} taps",
                layers.len(),
                taps.indices().len()
            )));
        }
        Ok(Self { taps, layers, mask })
    }

    /// Entry `index` of the `hidden_states` tuple, when it was tapped.
    pub fn layer(&self, index: usize) -> Option<&Tensor> {
        let at = self.taps.indices().binary_search(&index).ok()?;
        self.layers.get(at)
    }

    /// Real positions of each row.
    pub fn lengths(&self) -> Result<Vec<usize>> {
        let sums = self.mask.to_dtype(DType::U32)?.sum(1)?.to_vec1::<u32>()?;
        Ok(sums.into_iter().map(|n| n as usize).collect())
    }
}

/// One greedy answer to compute: the item, its length limit, and whether its
/// request still wants it (asked before every decoding step; once it says
/// no, the row is dropped from the batch).
pub struct Answer<'a, I> {
    pub input: &'a I,
    pub max_new_tokens: usize,
    pub keep_going: &'a (dyn Fn() -> bool + Sync),
}

/// One loaded model of any family, shared between the preprocessing pool
/// and the inference thread. `Input` is the family's own prepared item.
///
/// A family implements `prepare` (CPU, any thread), `forward` (the
/// inference thread; a batch always goes to one [`Tower`]) and, when it can
/// answer, `generate`. Pooling, batching, validation and HTTP are the
/// service's; the family only computes the tapped hidden states.
pub trait EmbedModel: Send + Sync + 'static {
    type Input: Send + Sync + 'static;

    fn info(&self) -> &ModelInfo;

    /// Turns one request item (an image, a prompt, or both) into model input.
    fn prepare(
        &self,
        image: Option<&DynamicImage>,
        prompt: Option<&str>,
    ) -> Result<Prepared<Self::Input>>;

    /// The strings this family's processor reads as image layout; the
    /// service refuses a prompt holding any of them before `prepare`.
    /// Families whose processor places images by searching the text must
    /// list theirs; the default (none) is for families without any.
    fn image_markers(&self) -> &ImageMarkers {
        ImageMarkers::none()
    }

    /// The most positions a prompt can fill (its tokens, image tokens
    /// included, for families that refuse longer ones; the truncation length
    /// for text towers). The service bounds prompt bytes by it before any
    /// rendering or tokenising; 0 when the model takes no prompt.
    fn max_prompt_tokens(&self) -> usize {
        self.info().text.as_ref().map_or(0, |t| t.max_length)
    }

    /// Estimated peak working memory of `item`'s forward beyond the
    /// weights, in bytes, keeping `kept` hidden states and answering with up
    /// to `new_tokens` tokens: the batcher's cost against
    /// `--max-batch-memory` ([`crate::memory::item_bytes`] over the item's
    /// positions at the model's width, heads of 64 dimensions).
    fn working_bytes(&self, item: &Prepared<Self::Input>, kept: usize, new_tokens: usize) -> usize {
        let info = self.info();
        let cached = if new_tokens > 0 {
            info.num_hidden_states.saturating_sub(1)
        } else {
            0
        };
        crate::memory::item_bytes(
            item.tokens.saturating_add(new_tokens),
            info.hidden_size,
            kept,
            cached,
            info.hidden_size / 64,
        )
    }

    /// The tapped hidden states of a batch of prepared items of one tower.
    fn forward(
        &self,
        tower: Tower,
        batch: &[&Self::Input],
        taps: &Taps,
    ) -> Result<BatchHiddenStates>;

    /// Greedy answers to a batch of items, decoded together: per row, the
    /// tapped hidden states at the answer's positions (`[1, n, D]`, EOS
    /// included when emitted), or [`ModelError::Cancelled`] for a row whose
    /// request gave up. Only models with `info().can_generate` answer.
    fn generate(
        &self,
        batch: &[Answer<'_, Self::Input>],
        taps: &Taps,
    ) -> Result<Vec<Result<BatchHiddenStates>>> {
        let _ = (batch, taps);
        Err(ModelError::NotGenerative {
            model_type: self.info().model_type.clone(),
        })
    }
}

/// For families whose every item is an image and a prompt together: both
/// parts, or why not.
pub(crate) fn image_and_prompt<'a>(
    info: &ModelInfo,
    image: Option<&'a DynamicImage>,
    prompt: Option<&'a str>,
) -> Result<(&'a DynamicImage, &'a str)> {
    match (image, prompt) {
        (Some(image), Some(prompt)) => Ok((image, prompt)),
        _ => Err(ModelError::NeedsImageAndPrompt {
            model_type: info.model_type.clone(),
        }),
    }
}

/// A processed image + prompt for the language model, refused when longer
/// than its `max_tokens` positions.
pub(crate) fn language_item<I>(input: I, len: usize, max_tokens: usize) -> Result<Prepared<I>> {
    if len > max_tokens {
        return Err(ModelError::PromptTooLong { max_tokens });
    }
    Ok(Prepared {
        input,
        tower: Tower::Language,
        tokens: len,
    })
}

/// Promptable families run only the language tower.
pub(crate) fn expect_language(info: &ModelInfo, tower: Tower) -> Result<()> {
    if tower == Tower::Language {
        Ok(())
    } else {
        Err(ModelError::NeedsImageAndPrompt {
            model_type: info.model_type.clone(),
        })
    }
}

pub(crate) fn no_text_tower(info: &ModelInfo) -> ModelError {
    ModelError::NoTextTower {
        model_type: info.model_type.clone(),
    }
}

/// `preprocessor_config.json` of `dir`, which must produce one fixed size.
pub(crate) fn load_processor(
    dir: &Path,
    kind: ProcessorKind,
) -> Result<(ImageProcessor, ImageSize)> {
    let path = dir.join("preprocessor_config.json");
    let processor = ImageProcessor::from_file(&path, kind)?;
    let (height, width) = processor.output_size().ok_or_else(|| ModelError::Config {
        path,
        message: "the processor's output size depends on the image (shortest-edge resize, no center crop)".into(),
    })?;
    let size = ImageSize {
        height: height as usize,
        width: width as usize,
    };
    Ok((processor, size))
}

/// Move pixel values to the model and check their shape.
pub(crate) fn prepare_pixels(
    pixel_values: &Tensor,
    size: ImageSize,
    device: &Device,
    dtype: DType,
) -> Result<Tensor> {
    match pixel_values.dims() {
        &[b, 3, h, w] if b > 0 && h == size.height && w == size.width => {
            Ok(pixel_values.to_device(device)?.to_dtype(dtype)?)
        }
        dims => Err(ModelError::InvalidInput(format!(
            "pixel_values must be [B>0, 3, {}, {}], got {dims:?}",
            size.height, size.width
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_shapes_are_checked() {
        let size = ImageSize {
            height: 4,
            width: 6,
        };
        let ok = Tensor::zeros((2, 3, 4, 6), DType::F32, &Device::Cpu).unwrap();
        assert!(prepare_pixels(&ok, size, &Device::Cpu, DType::F32).is_ok());
        for dims in [
            vec![3, 4, 6],
            vec![2, 3, 6, 4],
            vec![2, 1, 4, 6],
            vec![0, 3, 4, 6],
        ] {
            let t = Tensor::zeros(dims.as_slice(), DType::F32, &Device::Cpu).unwrap();
            assert!(matches!(
                prepare_pixels(&t, size, &Device::Cpu, DType::F32),
                Err(ModelError::InvalidInput(_))
            ));
        }
    }
}
