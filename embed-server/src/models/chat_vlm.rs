//! What the composed chat VLMs (Qwen-VL, the LLaVA family, Phi-4-multimodal)
//! share: their language model is the one [`Decoder`], so once a family
//! says how to embed a batch of prompts (its image features merged in) and
//! where each row's answer continues, the prompt pass, the tapped hidden
//! states and greedy decoding are the same for all of them.

use candle_core::{DType, Device, Tensor};

use super::decoder::{Decoder, KvCache, RopeAngles, SeqIndex};
use super::greedy::GreedyDecoder;
use super::{BatchHiddenStates, ModelError, Result, Taps};

/// A chat VLM over the shared decoder.
pub(crate) trait ChatVlm {
    type Input;

    fn decoder(&self) -> &Decoder;
    fn device(&self) -> &Device;
    fn dtype(&self) -> DType;
    /// Positions the model has (prompt + answer must fit).
    fn max_positions(&self) -> usize;
    fn eos(&self) -> &[u32];
    /// Tokens of an item's prompt, image tokens included.
    fn seq_len(input: &Self::Input) -> usize;
    /// Hidden state 0 `[B, S, D]` of the right-padded `batch`, its rotary
    /// angles and each row's length.
    fn embed_prompts(&self, batch: &[&Self::Input]) -> Result<(Tensor, RopeAngles, Vec<usize>)>;
    /// The rotary angles `[B, 1, ..]` of decoding step `step` (0-based) for
    /// `rows`.
    fn step_angles(&self, rows: &[&Self::Input], step: usize) -> Result<RopeAngles>;

    fn num_hidden_states(&self) -> usize {
        self.decoder().num_layers() + 1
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
        let index = SeqIndex::prompt(&lengths, x.dim(1)?);
        let (layers, _) = self.decoder().forward(x, &rope, &index, None, taps)?;
        BatchHiddenStates::right_padded(taps.clone(), layers, &lengths)
    }
}

/// A [`ChatVlm`] as [`greedy::generate`](super::greedy::generate) decodes it.
pub(crate) struct Greedy<'a, M>(pub &'a M);

impl<M: ChatVlm> GreedyDecoder for Greedy<'_, M> {
    type Input = M::Input;
    type Cache = KvCache;

    fn device(&self) -> &Device {
        self.0.device()
    }

    fn dtype(&self) -> DType {
        self.0.dtype()
    }

    fn hidden_size(&self) -> usize {
        self.0.decoder().hidden_size()
    }

    fn logits_size(&self) -> usize {
        self.0.decoder().logits_size()
    }

    fn num_hidden_states(&self) -> usize {
        self.0.num_hidden_states()
    }

    fn max_positions(&self) -> usize {
        self.0.max_positions()
    }

    fn prompt_len(&self, input: &M::Input) -> usize {
        M::seq_len(input)
    }

    fn is_eos(&self, token: u32) -> bool {
        self.0.eos().contains(&token)
    }

    fn prefill(&self, batch: &[&M::Input], cache: &mut KvCache) -> Result<Tensor> {
        let (x, rope, lengths) = self.0.embed_prompts(batch)?;
        let index = SeqIndex::prompt(&lengths, x.dim(1)?);
        let (_, last) =
            self.0
                .decoder()
                .forward(x, &rope, &index, Some(cache), &Taps::default())?;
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
        let decoder = self.0.decoder();
        let x = decoder
            .embed(tokens)?
            .to_dtype(self.0.dtype())?
            .reshape((rows.len(), 1, ()))?;
        let rope = self.0.step_angles(rows, step)?;
        let lengths: Vec<usize> = rows.iter().map(|r| M::seq_len(r)).collect();
        let index = SeqIndex::step(&lengths, padded, step);
        let (tapped, last) = decoder.forward(x, &rope, &index, Some(cache), taps)?;
        let last = last.ok_or_else(|| ModelError::InvalidInput("no final state".into()))?;
        Ok((tapped, last))
    }

    fn logits(&self, h: &Tensor) -> Result<Tensor> {
        Ok(self.0.decoder().logits(h)?)
    }
}
