//! Greedy decoding for Molmo on the shared loop ([`crate::models::greedy`]),
//! issuing the forward calls of the remote `generate_from_batch`: the prompt
//! with its images once, then one token at a time at `position = previous
//! + 1`.

use candle_core::{DType, Device, Tensor};

use super::llm::KvCache;
use super::{Molmo, MolmoInputs};
use crate::models::greedy::{self, GreedyDecoder};
use crate::models::{Answer, ModelError, Result, Taps};

pub use crate::models::greedy::Generated;

impl Molmo {
    /// One answer of up to `max_new_tokens` tokens with every hidden state,
    /// stopping after EOS, or with [`ModelError::Cancelled`] once
    /// `keep_going` says no (it is asked before every step).
    pub fn generate(
        &self,
        inputs: &MolmoInputs,
        max_new_tokens: usize,
        keep_going: &(dyn Fn() -> bool + Sync),
    ) -> Result<Generated> {
        let answer = Answer {
            input: inputs,
            max_new_tokens,
            keep_going,
        };
        let taps = Taps::all(self.num_hidden_states());
        self.generate_batch(&[answer], &taps)?
            .pop()
            .unwrap_or_else(|| Err(ModelError::InvalidInput("no answer".into())))
    }

    /// Greedy answers for `batch`, decoded together; per row its answer with
    /// the tapped hidden states, or why it has none (too long for the
    /// model's positions, or cancelled).
    pub fn generate_batch(
        &self,
        batch: &[Answer<'_, MolmoInputs>],
        taps: &Taps,
    ) -> Result<Vec<Result<Generated>>> {
        greedy::generate(self, batch, taps)
    }
}

impl GreedyDecoder for Molmo {
    type Input = MolmoInputs;
    type Cache = KvCache;

    fn device(&self) -> &Device {
        &self.device
    }

    fn dtype(&self) -> DType {
        self.dtype
    }

    fn hidden_size(&self) -> usize {
        self.config.llm.hidden_size
    }

    fn logits_size(&self) -> usize {
        self.llm.logits_size()
    }

    fn num_hidden_states(&self) -> usize {
        Molmo::num_hidden_states(self)
    }

    fn max_positions(&self) -> usize {
        self.config.llm.max_position_embeddings
    }

    fn prompt_len(&self, input: &MolmoInputs) -> usize {
        input.seq_len()
    }

    fn is_eos(&self, token: u32) -> bool {
        token == self.processor.special_tokens().eos
    }

    fn prefill(&self, batch: &[&MolmoInputs], cache: &mut KvCache) -> Result<Tensor> {
        let (x, keep, s) = self.embed_batch(batch)?;
        let (positions, mask) = self.prompt_positions_and_mask(&keep, batch.len(), s)?;
        let (_, last) =
            self.llm
                .forward(x, &positions, Some(&mask), Some(cache), &Taps::default())?;
        last.ok_or_else(|| ModelError::InvalidInput("no final state".into()))
    }

    /// Each row's token at its own next position; its keys are its real
    /// prompt positions and every generated one.
    fn step(
        &self,
        rows: &[&MolmoInputs],
        tokens: &[u32],
        step: usize,
        padded: usize,
        cache: &mut KvCache,
        taps: &Taps,
    ) -> Result<(Vec<Tensor>, Tensor)> {
        let b = rows.len();
        let x = self.llm.embed(tokens, (b, 1))?;
        let positions: Vec<u32> = rows.iter().map(|r| (r.seq_len() + step) as u32).collect();
        let positions = Tensor::from_vec(positions, (b, 1), &self.device)?;
        let keys = padded + step + 1;
        let mut keep = vec![0u8; b * keys];
        for (i, r) in rows.iter().enumerate() {
            let row = &mut keep[i * keys..(i + 1) * keys];
            row[..r.seq_len()].fill(1);
            row[padded..].fill(1);
        }
        let keep = Tensor::from_vec(keep, (b, keys), &self.device)?;
        let mask = crate::models::layers::additive_mask(&keep, false)?;
        let (tapped, last) = self
            .llm
            .forward(x, &positions, Some(&mask), Some(cache), taps)?;
        let last = last.ok_or_else(|| ModelError::InvalidInput("no final state".into()))?;
        Ok((tapped, last))
    }

    fn logits(&self, h: &Tensor) -> Result<Tensor> {
        Ok(self.llm.logits(h)?)
    }
}
