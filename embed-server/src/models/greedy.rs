//! Batched greedy decoding with a KV cache, for every family that answers.
//!
//! One prompt pass over the right-padded batch fills the cache for every
//! row; then each step feeds every live row's last token at that row's own
//! next position, with the other rows' padding masked out of its keys. A
//! row leaves the batch (its cache rows are dropped) after EOS, at its
//! `max_new_tokens`, or once its request gives up, so each row computes
//! exactly what it would alone. Plain argmax: no sampling, no repetition
//! penalty (whatever `generation_config.json` says).

use candle_core::{DType, Device, IndexOp, Tensor};

use super::{Answer, ModelError, Result, Taps};

/// A greedy answer.
#[derive(Debug, Clone)]
pub struct Generated {
    /// The generated ids, ending with EOS when the model emitted it.
    pub token_ids: Vec<u32>,
    /// `[n, vocab]` `f32`: the logits each token was chosen from.
    pub logits: Tensor,
    /// One tensor `[n, D]` per tap: the `hidden_states` at the positions of
    /// the generated tokens, as one forward over prompt + answer gives them.
    /// This is what the `generated` source pools.
    pub hidden_states: Vec<Tensor>,
    /// The prompt's length in tokens.
    pub prompt_len: usize,
}

/// A cache whose batch rows can be dropped.
pub(crate) trait RowCache: Default {
    fn select_rows(&mut self, rows: &Tensor) -> candle_core::Result<()>;
}

impl RowCache for super::decoder::KvCache {
    fn select_rows(&mut self, rows: &Tensor) -> candle_core::Result<()> {
        super::decoder::KvCache::select_rows(self, rows)
    }
}

/// What a family provides to be decoded greedily.
pub(crate) trait GreedyDecoder {
    type Input;
    type Cache: RowCache;

    fn device(&self) -> &Device;
    fn dtype(&self) -> DType;
    fn hidden_size(&self) -> usize;
    fn logits_size(&self) -> usize;
    fn num_hidden_states(&self) -> usize;
    /// Positions the model has (prompt + answer must fit).
    fn max_positions(&self) -> usize;
    fn prompt_len(&self, input: &Self::Input) -> usize;
    fn is_eos(&self, token: u32) -> bool;
    /// Whether the answer so far is finished: by default, when its last
    /// token is an EOS.
    fn ends_answer(&self, answer: &[u32]) -> bool {
        answer.last().is_some_and(|&t| self.is_eos(t))
    }
    /// The prompt pass over the right-padded `batch`, filling `cache`: the
    /// final (normed) states `[B, S, D]`.
    fn prefill(&self, batch: &[&Self::Input], cache: &mut Self::Cache) -> Result<Tensor>;
    /// Decoding step `step` (0-based): `tokens[b]` fed for `rows[b]`, whose
    /// prompts were padded to `padded`. Returns the tapped states `[B, 1, D]`
    /// and the final state `[B, 1, D]`.
    fn step(
        &self,
        rows: &[&Self::Input],
        tokens: &[u32],
        step: usize,
        padded: usize,
        cache: &mut Self::Cache,
        taps: &Taps,
    ) -> Result<(Vec<Tensor>, Tensor)>;
    /// Logits `[N, vocab]` of final states `[N, D]`.
    fn logits(&self, h: &Tensor) -> Result<Tensor>;
    /// Tokens the answer's token `index` (0-based) may not be, their logits
    /// set to `-inf` (Moondream bars its answer marker after the first);
    /// none by default.
    fn barred_tokens(&self, _index: usize) -> Vec<u32> {
        Vec::new()
    }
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

/// Greedy answers for `batch`, decoded together; per row its answer with
/// the tapped hidden states, or why it has none (too long for the model's
/// positions, or cancelled).
pub(crate) fn generate<M: GreedyDecoder>(
    model: &M,
    batch: &[Answer<'_, M::Input>],
    taps: &Taps,
) -> Result<Vec<Result<Generated>>> {
    taps.check(model.num_hidden_states())?;
    let max_len = model.max_positions();
    let mut results: Vec<Option<Result<Generated>>> = (0..batch.len()).map(|_| None).collect();
    let mut rows = Vec::new();
    for (at, answer) in batch.iter().enumerate() {
        let prompt_len = model.prompt_len(answer.input);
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
        decode(model, batch, &mut rows, taps, &mut results)?;
    }
    Ok(results
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(ModelError::InvalidInput("a row was not run".into()))))
        .collect())
}

/// Decodes `rows` (all live, in batch order) into `results`.
fn decode<M: GreedyDecoder>(
    model: &M,
    batch: &[Answer<'_, M::Input>],
    rows: &mut Vec<Row>,
    taps: &Taps,
    results: &mut [Option<Result<Generated>>],
) -> Result<()> {
    let inputs: Vec<&M::Input> = rows.iter().map(|r| batch[r.at].input).collect();
    let mut cache = M::Cache::default();
    let last = model.prefill(&inputs, &mut cache)?;
    let padded = last.dim(1)?;
    // The final state at each row's last prompt position: `[B, D]`.
    let mut next = Tensor::cat(
        &rows
            .iter()
            .enumerate()
            .map(|(b, r)| last.i((b, r.prompt_len - 1..r.prompt_len)))
            .collect::<candle_core::Result<Vec<_>>>()?,
        0,
    )?;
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
        let step_logits = bar(
            model.logits(&next)?.to_dtype(DType::F32)?,
            &model.barred_tokens(step),
        )?;
        let tokens = step_logits.argmax(1)?.to_vec1::<u32>()?;
        let live: Vec<&M::Input> = rows.iter().map(|r| batch[r.at].input).collect();
        let (tapped, last) = model.step(&live, &tokens, step, padded, &mut cache, taps)?;
        let mut done = vec![false; rows.len()];
        for (i, row) in rows.iter_mut().enumerate() {
            row.token_ids.push(tokens[i]);
            row.logits.push(step_logits.i(i)?);
            for (all, h) in row.states.iter_mut().zip(&tapped) {
                all.push(h.i((i, 0))?);
            }
            done[i] =
                model.ends_answer(&row.token_ids) || row.token_ids.len() >= row.max_new_tokens;
        }
        next = last.i((.., 0))?;
        step += 1;
        if done.iter().any(|&d| d) {
            for (row, _) in rows.iter_mut().zip(&done).filter(|(_, d)| **d) {
                results[row.at] = Some(finish(model, row));
            }
            let keep: Vec<bool> = done.iter().map(|d| !d).collect();
            next = retain(rows, &keep, next, &mut cache)?;
        }
    }
    Ok(())
}

/// `logits` `[B, V]` with the columns of `barred` at `-inf`.
fn bar(logits: Tensor, barred: &[u32]) -> Result<Tensor> {
    if barred.is_empty() {
        return Ok(logits);
    }
    let v = logits.dim(1)?;
    let mut add = vec![0f32; v];
    for &t in barred {
        if let Some(x) = add.get_mut(t as usize) {
            *x = f32::NEG_INFINITY;
        }
    }
    let add = Tensor::from_vec(add, (1, v), logits.device())?;
    Ok(logits.broadcast_add(&add)?)
}

fn finish<M: GreedyDecoder>(model: &M, row: &Row) -> Result<Generated> {
    let stack = |rows: &[Tensor], width: usize, dtype: DType| {
        if rows.is_empty() {
            Tensor::zeros((0, width), dtype, model.device())
        } else {
            Tensor::stack(rows, 0)
        }
    };
    let hidden_states = row
        .states
        .iter()
        .map(|rows| stack(rows, model.hidden_size(), model.dtype()))
        .collect::<candle_core::Result<Vec<_>>>()?;
    Ok(Generated {
        token_ids: row.token_ids.clone(),
        logits: stack(&row.logits, model.logits_size(), DType::F32)?,
        hidden_states,
        prompt_len: row.prompt_len,
    })
}

/// Keeps the rows where `keep` holds: in `rows`, in the cache, and in the
/// next-step states `next` `[B, D]`, which it returns narrowed.
fn retain<C: RowCache>(
    rows: &mut Vec<Row>,
    keep: &[bool],
    next: Tensor,
    cache: &mut C,
) -> Result<Tensor> {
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

/// Per row, its answer's tapped states as a one-row batch (`[1, n, D]`).
pub(crate) fn as_hidden_states(
    answers: Vec<Result<Generated>>,
    taps: &Taps,
) -> Vec<Result<super::BatchHiddenStates>> {
    answers
        .into_iter()
        .map(|answer| {
            let g = answer?;
            let n = g.token_ids.len();
            let layers = g
                .hidden_states
                .into_iter()
                .map(|h| h.unsqueeze(0))
                .collect::<candle_core::Result<Vec<_>>>()?;
            super::BatchHiddenStates::right_padded(taps.clone(), layers, &[n])
        })
        .collect()
}
