//! Greedy decoding with a KV cache, issuing the forward calls of the remote
//! `generate_from_batch`: the prompt with its images once, then one token at
//! a time at `position = previous + 1`.
//!
//! Several answers decode together: one prompt pass over the right-padded
//! batch fills the cache for every row, then each step feeds every live
//! row's last token at that row's own next position, with the other rows'
//! padding masked out of its keys. A row leaves the batch (its cache rows
//! are dropped) after EOS, at its `max_new_tokens`, or once its request
//! gives up, so each row computes exactly what it would alone.

use candle_core::{DType, IndexOp, Tensor};

use super::llm::KvCache;
use super::{Molmo, MolmoInputs};
use crate::models::{Answer, ModelError, Result, Taps};

/// A greedy answer.
#[derive(Debug, Clone)]
pub struct Generated {
    /// The generated ids, ending with EOS when the model emitted it.
    pub token_ids: Vec<u32>,
    /// `[n, vocab]` `f32`: the logits each token was chosen from.
    pub logits: Tensor,
    /// One tensor `[n, D]` per tap: the `hidden_states` at the positions of
    /// the generated tokens (token `k` fed at position `prompt_len + k`), as
    /// a forward over prompt + answer would give them. This is what the
    /// `generated` source pools.
    pub hidden_states: Vec<Tensor>,
    /// The prompt's length; token `k` sits at position `prompt_len + k`.
    pub prompt_len: usize,
}

/// A row being decoded.
struct Row {
    /// Its index in the caller's batch.
    at: usize,
    prompt_len: usize,
    max_new_tokens: usize,
    token_ids: Vec<u32>,
    logits: Vec<Tensor>,
    /// Per tap, one `[D]` state per generated token.
    states: Vec<Vec<Tensor>>,
}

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
        taps.check(self.num_hidden_states())?;
        let max_len = self.config.llm.max_position_embeddings;
        let mut results: Vec<Option<Result<Generated>>> = (0..batch.len()).map(|_| None).collect();
        let mut rows = Vec::new();
        for (at, answer) in batch.iter().enumerate() {
            let prompt_len = answer.input.seq_len();
            if prompt_len
                .checked_add(answer.max_new_tokens)
                .is_none_or(|total| total > max_len)
            {
                results[at] = Some(Err(ModelError::TooManyNewTokens {
                    prompt_tokens: prompt_len,
                    max_new_tokens: answer.max_new_tokens,
                    max_positions: max_len,
                }));
            } else if !(answer.keep_going)() {
                results[at] = Some(Err(ModelError::Cancelled));
            } else {
                rows.push(Row {
                    at,
                    prompt_len,
                    max_new_tokens: answer.max_new_tokens,
                    token_ids: Vec::new(),
                    logits: Vec::new(),
                    states: vec![Vec::new(); taps.indices().len()],
                });
            }
        }
        if !rows.is_empty() {
            self.decode(batch, &mut rows, taps, &mut results)?;
        }
        Ok(results
            .into_iter()
            .map(|r| r.unwrap_or_else(|| Err(ModelError::InvalidInput("a row was not run".into()))))
            .collect())
    }

    /// Decodes `rows` (all live, in batch order) into `results`.
    fn decode(
        &self,
        batch: &[Answer<'_, MolmoInputs>],
        rows: &mut Vec<Row>,
        taps: &Taps,
        results: &mut [Option<Result<Generated>>],
    ) -> Result<()> {
        let inputs: Vec<&MolmoInputs> = rows.iter().map(|r| batch[r.at].input).collect();
        let mut cache = KvCache::default();
        let (last, padded) = self.prompt_pass(&inputs, &mut cache)?;
        // The final state at each row's last prompt position: `[B, D]`.
        let mut next = Tensor::cat(
            &rows
                .iter()
                .enumerate()
                .map(|(b, r)| last.i((b, r.prompt_len - 1..r.prompt_len)))
                .collect::<candle_core::Result<Vec<_>>>()?,
            0,
        )?;
        let eos = self.processor.special_tokens().eos;
        let mut step = 0usize;
        while !rows.is_empty() {
            // Rows whose request gave up leave before the step is paid for.
            let gone: Vec<bool> = rows.iter().map(|r| !(batch[r.at].keep_going)()).collect();
            if gone.iter().any(|&g| g) {
                for (row, _) in rows.iter().zip(&gone).filter(|(_, g)| **g) {
                    results[row.at] = Some(Err(ModelError::Cancelled));
                }
                let keep: Vec<bool> = gone.iter().map(|g| !g).collect();
                next = retain(rows, &keep, next, &mut cache)?;
                if rows.is_empty() {
                    break;
                }
            }
            let b = rows.len();
            let step_logits = self.llm.logits(&next)?.to_dtype(DType::F32)?;
            let tokens = step_logits.argmax(1)?.to_vec1::<u32>()?;
            // Feed each row's token at its own next position; its keys are
            // its real prompt positions and every generated one.
            let x = self.llm.embed(&tokens, (b, 1))?;
            let positions: Vec<u32> = rows.iter().map(|r| (r.prompt_len + step) as u32).collect();
            let positions = Tensor::from_vec(positions, (b, 1), &self.device)?;
            let keys = padded + step + 1;
            let mut keep = vec![0u8; b * keys];
            for (i, r) in rows.iter().enumerate() {
                let row = &mut keep[i * keys..(i + 1) * keys];
                row[..r.prompt_len].fill(1);
                row[padded..].fill(1);
            }
            let keep = Tensor::from_vec(keep, (b, keys), &self.device)?;
            let mask = crate::models::layers::additive_mask(&keep, false)?;
            let (tapped, last) =
                self.llm
                    .forward(x, &positions, Some(&mask), Some(&mut cache), taps)?;
            let last = last.ok_or_else(|| ModelError::InvalidInput("no final state".into()))?;
            let mut done = vec![false; b];
            for (i, row) in rows.iter_mut().enumerate() {
                row.token_ids.push(tokens[i]);
                row.logits.push(step_logits.i(i)?);
                for (all, h) in row.states.iter_mut().zip(&tapped) {
                    all.push(h.i((i, 0))?);
                }
                done[i] = tokens[i] == eos || row.token_ids.len() >= row.max_new_tokens;
            }
            next = last.i((.., 0))?;
            step += 1;
            if done.iter().any(|&d| d) {
                for (row, _) in rows.iter_mut().zip(&done).filter(|(_, d)| **d) {
                    results[row.at] = Some(self.finish(row));
                }
                let keep: Vec<bool> = done.iter().map(|d| !d).collect();
                next = retain(rows, &keep, next, &mut cache)?;
            }
        }
        Ok(())
    }

    /// The prompt pass over a right-padded batch, filling `cache`: the final
    /// states `[B, S, D]` and `S`.
    fn prompt_pass(&self, batch: &[&MolmoInputs], cache: &mut KvCache) -> Result<(Tensor, usize)> {
        let (x, keep, s) = self.embed_batch(batch)?;
        let (positions, mask) = self.prompt_positions_and_mask(&keep, batch.len(), s)?;
        let (_, last) =
            self.llm
                .forward(x, &positions, Some(&mask), Some(cache), &Taps::default())?;
        let last = last.ok_or_else(|| ModelError::InvalidInput("no final state".into()))?;
        Ok((last, s))
    }

    fn finish(&self, row: &Row) -> Result<Generated> {
        let d = self.config.llm.hidden_size;
        let stack = |rows: &[Tensor], width: usize, dtype: DType| {
            if rows.is_empty() {
                Tensor::zeros((0, width), dtype, &self.device)
            } else {
                Tensor::stack(rows, 0)
            }
        };
        let hidden_states = row
            .states
            .iter()
            .map(|rows| stack(rows, d, self.dtype))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Generated {
            token_ids: row.token_ids.clone(),
            logits: stack(&row.logits, self.llm.logits_size(), DType::F32)?,
            hidden_states,
            prompt_len: row.prompt_len,
        })
    }
}

/// Keeps the rows where `keep` holds: in `rows`, in the cache, and in the
/// next-step states `next` `[B, D]`, which it returns narrowed.
fn retain(rows: &mut Vec<Row>, keep: &[bool], next: Tensor, cache: &mut KvCache) -> Result<Tensor> {
    let kept: Vec<u32> = (0..rows.len() as u32)
        .filter(|&i| keep[i as usize])
        .collect();
    let mut flags = keep.iter();
    rows.retain(|_| flags.next().copied().unwrap_or(false));
    if kept.is_empty() {
        return Ok(next);
    }
    let index = Tensor::from_vec(kept.clone(), kept.len(), next.device())?;
    cache.select_rows(&index)?;
    Ok(next.index_select(&index, 0)?)
}
