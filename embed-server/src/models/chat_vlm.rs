//! What the composed chat VLMs (Qwen-VL, the LLaVA family, Phi-4-multimodal)
//! share: their language model is the one [`Decoder`], so once a family
//! says how to embed a batch of prompts (its image features merged in) and
//! where each row's answer continues, the prompt pass, the tapped hidden
//! states, greedy decoding and how the server runs them ([`EmbedModel`]:
//! every item an image and a prompt through the decoder) are the same for
//! all of them.

use std::ops::Range;

use candle_core::{DType, Device, Tensor};
use image::DynamicImage;

use super::decoder::{Decoder, KvCache, LayerRopes, RopeAngles, SeqIndex};
use super::greedy::{self, Generated, GreedyDecoder};
use super::{
    Answer, BatchHiddenStates, EmbedModel, ImageMarkers, ModelError, ModelInfo, Prepared, Result,
    Taps, Tower, expect_language, image_and_prompt, language_item,
};

/// The language side every chat VLM holds: the shared decoder and what
/// decoding with it needs.
pub struct ChatLm {
    pub(crate) decoder: Decoder,
    /// Token ids that end an answer.
    pub(crate) eos: Vec<u32>,
    /// Positions the model has (prompt + answer must fit).
    pub(crate) max_positions: usize,
    /// Where and in what dtype the model runs.
    pub(crate) device: Device,
    pub(crate) dtype: DType,
}

impl ChatLm {
    /// Embeddings (hidden state 0) of a right-padded batch: each row's token
    /// embeddings with its image features, in order, in place of its
    /// `image_token`s (as transformers' `masked_scatter`), zero rows after
    /// it up to the longest row.
    pub(crate) fn merge_image_features<'a>(
        &self,
        rows: impl IntoIterator<Item = (&'a [u32], &'a Tensor)>,
        image_token: u32,
    ) -> Result<Tensor> {
        let rows: Vec<_> = rows.into_iter().collect();
        let s = rows.iter().map(|(ids, _)| ids.len()).max().unwrap_or(0);
        let mut merged = Vec::with_capacity(rows.len());
        for (ids, feats) in rows {
            let n = ids.len();
            let count = ids.iter().filter(|&&i| i == image_token).count();
            if count != feats.dim(0)? {
                return Err(ModelError::InvalidInput(format!(
                    "{count} image tokens for {} image features",
                    feats.dim(0)?
                )));
            }
            // Text embeddings, then the features: each position picks its row.
            let mut next = n as u32;
            let index: Vec<u32> = ids
                .iter()
                .enumerate()
                .map(|(i, &id)| {
                    if id == image_token {
                        next += 1;
                        next - 1
                    } else {
                        i as u32
                    }
                })
                .collect();
            let text = self.decoder.embed(ids)?.to_dtype(self.dtype)?;
            let all = Tensor::cat(&[&text, &feats.to_dtype(self.dtype)?], 0)?;
            let row = all.index_select(&Tensor::from_vec(index, n, &self.device)?, 0)?;
            merged.push(row.pad_with_zeros(0, 0, s - n)?);
        }
        Ok(Tensor::stack(&merged, 0)?)
    }
}

/// A chat VLM over the shared decoder.
pub trait ChatVlm: Sized {
    type Input;

    fn lm(&self) -> &ChatLm;
    /// What is served (`EmbedModel::info`).
    fn model_info(&self) -> &ModelInfo;
    /// One item: the image and the prompt through the family's processor
    /// and chat template.
    fn process(&self, image: &DynamicImage, prompt: &str) -> Result<Self::Input>;
    /// The strings its processor reads as image layout
    /// ([`EmbedModel::image_markers`]): every chat VLM places its image by
    /// a placeholder in the rendered text.
    fn markers(&self) -> &ImageMarkers;
    /// Tokens of an item's prompt, image tokens included.
    fn seq_len(input: &Self::Input) -> usize;
    /// Hidden state 0 `[B, S, D]` of the right-padded `batch`, its rotary
    /// angles and each row's length.
    fn embed_prompts(&self, batch: &[&Self::Input]) -> Result<(Tensor, RopeAngles, Vec<usize>)>;
    /// The rotary angles `[B, 1, ..]` of decoding step `step` (0-based) for
    /// `rows`.
    fn step_angles(&self, rows: &[&Self::Input], step: usize) -> Result<RopeAngles>;

    /// The sliding-window layers' own rotary angles, where they differ
    /// (Gemma-3's local RoPE): of the padded prompts (`step` `None`) or of
    /// decoding step `step`; `None`: the same as the other layers'.
    fn sliding_angles(
        &self,
        _rows: &[&Self::Input],
        _step: Option<usize>,
    ) -> Result<Option<RopeAngles>> {
        Ok(None)
    }

    /// Per row, the spans of prompt tokens that also see each other ahead
    /// of themselves (an image's tokens, where the family attends to them
    /// bidirectionally); none by default.
    fn attention_blocks(&self, rows: &[&Self::Input]) -> Vec<Vec<Range<usize>>> {
        vec![Vec::new(); rows.len()]
    }

    fn num_hidden_states(&self) -> usize {
        self.lm().decoder.num_layers() + 1
    }

    /// Tokens the answer's token `index` may not be
    /// ([`GreedyDecoder::barred_tokens`]); none by default.
    fn barred_tokens(&self, _index: usize) -> Vec<u32> {
        Vec::new()
    }

    /// The tapped decoder hidden states of a batch of any image sizes and
    /// lengths, right-padded; row `b` equals the item run alone on its real
    /// positions (`mask`).
    fn tapped_hidden_states(
        &self,
        batch: &[&Self::Input],
        taps: &Taps,
    ) -> Result<BatchHiddenStates> {
        taps.check(self.num_hidden_states())?;
        let (x, rope, lengths) = self.embed_prompts(batch)?;
        let index = SeqIndex::prompt(&lengths, x.dim(1)?).with_blocks(self.attention_blocks(batch));
        let sliding = self.sliding_angles(batch, None)?;
        let (layers, _) = run_decoder(self.lm(), x, &rope, sliding, &index, None, taps)?;
        BatchHiddenStates::right_padded(taps.clone(), layers, &lengths)
    }

    /// Greedy answers with every tapped state ([`decode_greedy`]); a family
    /// with limits of its own checks them first.
    fn generate_batch(
        &self,
        batch: &[Answer<'_, Self::Input>],
        taps: &Taps,
    ) -> Result<Vec<Result<Generated>>> {
        decode_greedy(self, batch, taps)
    }

    /// [`EmbedModel::generate`](super::EmbedModel::generate): the answers'
    /// tapped states.
    fn generate_states(
        &self,
        batch: &[Answer<'_, Self::Input>],
        taps: &Taps,
    ) -> Result<Vec<Result<BatchHiddenStates>>> {
        Ok(greedy::as_hidden_states(
            self.generate_batch(batch, taps)?,
            taps,
        ))
    }
}

/// The decoder over `x`, its sliding-window layers rotated by `sliding`
/// where the family gives them their own angles.
fn run_decoder(
    lm: &ChatLm,
    x: Tensor,
    rope: &RopeAngles,
    sliding: Option<RopeAngles>,
    index: &SeqIndex,
    cache: Option<&mut KvCache>,
    taps: &Taps,
) -> candle_core::Result<(Vec<Tensor>, Option<Tensor>)> {
    match &sliding {
        Some(sliding) => {
            let ropes = LayerRopes {
                full: rope,
                sliding,
            };
            lm.decoder.forward_ropes(x, &ropes, index, cache, taps)
        }
        None => lm.decoder.forward(x, rope, index, cache, taps),
    }
}

/// A chat VLM as the server runs it: every item is an image and a prompt
/// through the decoder (`Tower::Language`).
impl<M> EmbedModel for M
where
    M: ChatVlm + Send + Sync + 'static,
    M::Input: Send + Sync + 'static,
{
    type Input = M::Input;

    fn info(&self) -> &ModelInfo {
        self.model_info()
    }

    fn prepare(
        &self,
        image: Option<&DynamicImage>,
        prompt: Option<&str>,
    ) -> Result<Prepared<M::Input>> {
        let (image, prompt) = image_and_prompt(self.model_info(), image, prompt)?;
        let input = ChatVlm::process(self, image, prompt)?;
        let len = M::seq_len(&input);
        language_item(input, len, self.lm().max_positions)
    }

    fn image_markers(&self) -> &ImageMarkers {
        self.markers()
    }

    fn max_prompt_tokens(&self) -> usize {
        self.lm().max_positions
    }

    fn forward(&self, tower: Tower, batch: &[&M::Input], taps: &Taps) -> Result<BatchHiddenStates> {
        expect_language(self.model_info(), tower)?;
        ChatVlm::tapped_hidden_states(self, batch, taps)
    }

    fn generate(
        &self,
        batch: &[Answer<'_, M::Input>],
        taps: &Taps,
    ) -> Result<Vec<Result<BatchHiddenStates>>> {
        self.generate_states(batch, taps)
    }
}

/// Greedy answers of `model` with every tapped state (see
/// [`greedy::generate`]).
pub(crate) fn decode_greedy<M: ChatVlm>(
    model: &M,
    batch: &[Answer<'_, M::Input>],
    taps: &Taps,
) -> Result<Vec<Result<Generated>>> {
    greedy::generate(&Greedy(model), batch, taps)
}

/// A [`ChatVlm`] as [`greedy::generate`] decodes it.
struct Greedy<'a, M>(pub &'a M);

impl<M: ChatVlm> GreedyDecoder for Greedy<'_, M> {
    type Input = M::Input;
    type Cache = KvCache;

    fn device(&self) -> &Device {
        &self.0.lm().device
    }

    fn dtype(&self) -> DType {
        self.0.lm().dtype
    }

    fn hidden_size(&self) -> usize {
        self.0.lm().decoder.hidden_size()
    }

    fn logits_size(&self) -> usize {
        self.0.lm().decoder.logits_size()
    }

    fn num_hidden_states(&self) -> usize {
        self.0.num_hidden_states()
    }

    fn max_positions(&self) -> usize {
        self.0.lm().max_positions
    }

    fn prompt_len(&self, input: &M::Input) -> usize {
        M::seq_len(input)
    }

    fn is_eos(&self, token: u32) -> bool {
        self.0.lm().eos.contains(&token)
    }

    fn prefill(&self, batch: &[&M::Input], cache: &mut KvCache) -> Result<Tensor> {
        let (x, rope, lengths) = self.0.embed_prompts(batch)?;
        let index =
            SeqIndex::prompt(&lengths, x.dim(1)?).with_blocks(self.0.attention_blocks(batch));
        let sliding = self.0.sliding_angles(batch, None)?;
        let (_, last) = run_decoder(
            self.0.lm(),
            x,
            &rope,
            sliding,
            &index,
            Some(cache),
            &Taps::default(),
        )?;
        last.ok_or_else(|| ModelError::InvalidInput("no final state".into()))
    }

    fn step(
        &self,
        rows: &[&M::Input],
        tokens: &[u32],
        step: usize,
        padded: usize,
        cache: &mut KvCache,
        taps: &Taps,
    ) -> Result<(Vec<Tensor>, Tensor)> {
        let decoder = &self.0.lm().decoder;
        let x = decoder
            .embed(tokens)?
            .to_dtype(self.0.lm().dtype)?
            .reshape((rows.len(), 1, ()))?;
        let rope = self.0.step_angles(rows, step)?;
        let sliding = self.0.sliding_angles(rows, Some(step))?;
        let lengths: Vec<usize> = rows.iter().map(|r| M::seq_len(r)).collect();
        let index = SeqIndex::step(&lengths, padded, step);
        let (tapped, last) =
            run_decoder(self.0.lm(), x, &rope, sliding, &index, Some(cache), taps)?;
        let last = last.ok_or_else(|| ModelError::InvalidInput("no final state".into()))?;
        Ok((tapped, last))
    }

    fn logits(&self, h: &Tensor) -> Result<Tensor> {
        Ok(self.0.lm().decoder.logits(h)?)
    }

    fn barred_tokens(&self, index: usize) -> Vec<u32> {
        self.0.barred_tokens(index)
    }
}
