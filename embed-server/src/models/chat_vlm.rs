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

use super::decoder::{CrossAttention, Decoder, KvCache, LayerRopes, RopeAngles, SeqIndex};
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
    /// Positions an item costs a batch (`Prepared::tokens`): its sequence,
    /// unless its image adds states outside it (Mllama's cross-attended
    /// tiles).
    fn cost_tokens(&self, input: &Self::Input) -> usize {
        Self::seq_len(input)
    }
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

    /// Whether [`Self::attention_blocks`] see each other past the sliding
    /// window (SAIL's image prefix); by default the window bounds them.
    fn blocks_outrun_window(&self) -> bool {
        false
    }

    /// Whether the greedy answer so far is finished: by default, when its
    /// last token is one of the EOS ids.
    fn ends_answer(&self, answer: &[u32]) -> bool {
        answer.last().is_some_and(|t| self.lm().eos.contains(t))
    }

    /// What the decoder's cross-attention layers attend to, for a family
    /// whose stack has them (Mllama): of the padded prompts (`step` `None`:
    /// the image states and every query's mask) or of decoding step `step`
    /// (the mask alone: the cache holds the image keys and values); none
    /// by default.
    fn cross_attention(
        &self,
        _rows: &[&Self::Input],
        _step: Option<usize>,
    ) -> Result<Option<CrossAttention>> {
        Ok(None)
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
        let index = prompt_index(self, batch, &lengths, x.dim(1)?);
        let sliding = self.sliding_angles(batch, None)?;
        let cross = self.cross_attention(batch, None)?;
        let (layers, _) = run_decoder(self.lm(), x, &rope, sliding, cross, &index, None, taps)?;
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

/// The prompt pass's index: right-padded rows of `lengths` padded to `t`,
/// with the family's attention blocks.
fn prompt_index<M: ChatVlm>(
    model: &M,
    batch: &[&M::Input],
    lengths: &[usize],
    t: usize,
) -> SeqIndex {
    let index = SeqIndex::prompt(lengths, t).with_blocks(model.attention_blocks(batch));
    if model.blocks_outrun_window() {
        index.sparing_blocks_from_window()
    } else {
        index
    }
}

/// The decoder over `x`, its sliding-window layers rotated by `sliding`
/// where the family gives them their own angles, its cross-attention
/// layers (if any) attending as `cross` says.
#[allow(clippy::too_many_arguments)]
fn run_decoder(
    lm: &ChatLm,
    x: Tensor,
    rope: &RopeAngles,
    sliding: Option<RopeAngles>,
    cross: Option<CrossAttention>,
    index: &SeqIndex,
    cache: Option<&mut KvCache>,
    taps: &Taps,
) -> candle_core::Result<(Vec<Tensor>, Option<Tensor>)> {
    let ropes = LayerRopes {
        full: rope,
        sliding: sliding.as_ref().unwrap_or(rope),
    };
    lm.decoder
        .forward_cross(x, &ropes, index, cache, taps, cross.as_ref())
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
        let cost = self.cost_tokens(&input);
        let mut item = language_item(input, len, self.lm().max_positions)?;
        item.tokens = cost;
        Ok(item)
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

    fn ends_answer(&self, answer: &[u32]) -> bool {
        self.0.ends_answer(answer)
    }

    fn prefill(&self, batch: &[&M::Input], cache: &mut KvCache) -> Result<Tensor> {
        let (x, rope, lengths) = self.0.embed_prompts(batch)?;
        let index = prompt_index(self.0, batch, &lengths, x.dim(1)?);
        let sliding = self.0.sliding_angles(batch, None)?;
        let cross = self.0.cross_attention(batch, None)?;
        let (_, last) = run_decoder(
            self.0.lm(),
            x,
            &rope,
            sliding,
            cross,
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
        let cross = self.0.cross_attention(rows, Some(step))?;
        let (tapped, last) = run_decoder(
            self.0.lm(),
            x,
            &rope,
            sliding,
            cross,
            &index,
            Some(cache),
            taps,
        )?;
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
