//! Greedy decoding with a KV cache, issuing the forward calls of the remote
//! `generate_from_batch`: the prompt with its images once, then one token at
//! a time at `position = previous + 1`.

use candle_core::{DType, IndexOp, Tensor};

use super::llm::KvCache;
use super::{Molmo, MolmoInputs};
use crate::models::{ModelError, Result};

/// A greedy answer.
#[derive(Debug, Clone)]
pub struct Generated {
    /// The generated ids, ending with EOS when the model emitted it.
    pub token_ids: Vec<u32>,
    /// `[n, vocab]` `f32`: the logits each token was chosen from.
    pub logits: Tensor,
    /// `L + 1` tensors `[n, D]`: the `hidden_states` at the positions of the
    /// generated tokens (token `k` fed at position `prompt_len + k`), as a
    /// forward over prompt + answer would give them. This is what the
    /// `generated` source pools.
    pub hidden_states: Vec<Tensor>,
    /// The prompt's length; token `k` sits at position `prompt_len + k`.
    pub prompt_len: usize,
}

impl Molmo {
    /// Decode up to `max_new_tokens` tokens greedily, stopping after EOS, or
    /// with [`ModelError::Cancelled`] once `keep_going` says no (it is asked
    /// before every step).
    pub fn generate(
        &self,
        inputs: &MolmoInputs,
        max_new_tokens: usize,
        keep_going: &dyn Fn() -> bool,
    ) -> Result<Generated> {
        let prompt_len = inputs.seq_len();
        let max_len = self.config.llm.max_position_embeddings;
        if prompt_len
            .checked_add(max_new_tokens)
            .is_none_or(|total| total > max_len)
        {
            return Err(ModelError::TooManyNewTokens {
                prompt_tokens: prompt_len,
                max_new_tokens,
                max_positions: max_len,
            });
        }
        let mut cache = KvCache::default();
        let prompt = self.prompt_forward(&[inputs], Some(&mut cache))?;
        let final_states = |hs: &[Tensor], at: usize| -> Result<Tensor> {
            let h = hs
                .last()
                .ok_or_else(|| ModelError::InvalidInput("the model has no layers".into()))?;
            Ok(h.i((0, at..at + 1))?)
        };
        let mut next = final_states(&prompt.layers, prompt_len - 1)?;
        let mut token_ids = Vec::new();
        let mut logits = Vec::new();
        let mut states: Vec<Vec<Tensor>> = vec![Vec::new(); self.num_hidden_states()];
        while token_ids.len() < max_new_tokens {
            if !keep_going() {
                return Err(ModelError::Cancelled);
            }
            let step_logits = self.llm.logits(&next)?.to_dtype(DType::F32)?.squeeze(0)?;
            let token = step_logits.argmax(0)?.to_scalar::<u32>()?;
            token_ids.push(token);
            logits.push(step_logits);
            // Feed the token at the next position (the cache length): its
            // hidden states, and the next step's input.
            let x = self.llm.embed(&[token], (1, 1))?;
            let positions = Tensor::new(&[[cache.len() as u32]], &self.device)?;
            let hs = self.llm.forward(x, &positions, None, Some(&mut cache))?;
            for (all, h) in states.iter_mut().zip(&hs) {
                all.push(h.i((0, 0))?);
            }
            if token == self.processor.special_tokens().eos {
                break;
            }
            next = final_states(&hs, 0)?;
        }
        let d = self.config.llm.hidden_size;
        let stack = |rows: &[Tensor], width: usize, dtype: DType| {
            if rows.is_empty() {
                Tensor::zeros((0, width), dtype, &self.device)
            } else {
                Tensor::stack(rows, 0)
            }
        };
        let hidden_states = states
            .iter()
            .map(|rows| stack(rows, d, self.dtype))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let logits = stack(&logits, self.llm.logits_size(), DType::F32)?;
        Ok(Generated {
            token_ids,
            logits,
            hidden_states,
            prompt_len,
        })
    }
}
