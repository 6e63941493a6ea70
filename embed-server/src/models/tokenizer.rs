//! Tokenisation for the text towers, from a checkpoint's `tokenizer.json`
//! and the pad token named in its `tokenizer_config.json`.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use tokenizers::{Tokenizer, TruncationParams};

use super::{ModelError, Result, TextPadding, read_json};

/// Token ids and padding mask for a batch of prompts, both `u32` `[B, L]` on
/// the CPU; `lengths[b]` counts the real tokens of prompt `b`.
#[derive(Debug, Clone)]
pub struct TextBatch {
    pub input_ids: Tensor,
    pub attention_mask: Tensor,
    pub lengths: Vec<usize>,
    /// Whether prompt `b` was longer than the tower takes and was cut.
    pub truncated: Vec<bool>,
}

pub(crate) struct TextTokenizer {
    tokenizer: Tokenizer,
    pad_id: u32,
    padding: TextPadding,
    max_length: usize,
}

impl TextTokenizer {
    pub fn load(dir: &Path, padding: TextPadding, max_length: usize) -> Result<Self> {
        let err = |message: String| ModelError::Tokenizer {
            dir: dir.to_path_buf(),
            message,
        };
        let mut tokenizer = Tokenizer::from_file(dir.join("tokenizer.json"))
            .map_err(|e| err(format!("reading tokenizer.json: {e}")))?;
        tokenizer.with_padding(None);
        tokenizer
            .with_truncation(Some(TruncationParams {
                max_length,
                ..Default::default()
            }))
            .map_err(|e| err(e.to_string()))?;
        let config = read_json(&dir.join("tokenizer_config.json"))?;
        let pad_token = match config.get("pad_token") {
            Some(serde_json::Value::String(s)) => Some(s.as_str()),
            Some(serde_json::Value::Object(o)) => o.get("content").and_then(|c| c.as_str()),
            _ => None,
        }
        .ok_or_else(|| err("tokenizer_config.json names no pad_token".into()))?;
        let pad_id = tokenizer
            .token_to_id(pad_token)
            .ok_or_else(|| err(format!("pad token `{pad_token}` is not in the vocabulary")))?;
        Ok(Self {
            tokenizer,
            pad_id,
            padding,
            max_length,
        })
    }

    pub fn encode(&self, prompts: &[&str]) -> Result<TextBatch> {
        if prompts.is_empty() {
            return Err(ModelError::InvalidInput("no prompts".into()));
        }
        let mut rows = Vec::with_capacity(prompts.len());
        let mut truncated = Vec::with_capacity(prompts.len());
        for prompt in prompts {
            let encoding = self
                .tokenizer
                .encode(*prompt, true)
                .map_err(|e| ModelError::InvalidInput(format!("tokenizing {prompt:?}: {e}")))?;
            truncated.push(!encoding.get_overflowing().is_empty());
            rows.push(encoding.get_ids().to_vec());
        }
        let lengths: Vec<usize> = rows.iter().map(Vec::len).collect();
        let width = match self.padding {
            TextPadding::Longest => lengths.iter().copied().max().unwrap_or(0),
            TextPadding::MaxLength => self.max_length,
        };
        let mut ids = Vec::with_capacity(rows.len() * width);
        let mut mask = Vec::with_capacity(rows.len() * width);
        for row in &rows {
            ids.extend_from_slice(row);
            ids.resize(ids.len() + width - row.len(), self.pad_id);
            mask.extend(std::iter::repeat_n(1u32, row.len()));
            mask.resize(mask.len() + width - row.len(), 0);
        }
        let shape = (rows.len(), width);
        Ok(TextBatch {
            input_ids: Tensor::from_vec(ids, shape, &Device::Cpu)?,
            attention_mask: Tensor::from_vec(mask, shape, &Device::Cpu)?,
            lengths,
            truncated,
        })
    }
}

/// Validate text-tower inputs and move them to `device`: ids as `u32`, the
/// padding mask as 0/1 `u32`, both `[B, L]` with `0 < L <= max_length` and
/// every id below `vocab_size`.
pub(crate) fn text_inputs(
    input_ids: &Tensor,
    attention_mask: &Tensor,
    max_length: usize,
    vocab_size: usize,
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let bad = |m: String| Err(ModelError::InvalidInput(m));
    let (b, l) = match input_ids.dims() {
        &[b, l] if b > 0 && l > 0 => (b, l),
        dims => return bad(format!("input_ids must be [B>0, L>0], got {dims:?}")),
    };
    if attention_mask.dims() != [b, l] {
        return bad(format!(
            "attention_mask {:?} does not match input_ids [{b}, {l}]",
            attention_mask.dims()
        ));
    }
    if l > max_length {
        return bad(format!(
            "{l} tokens, the text tower takes at most {max_length}"
        ));
    }
    if !input_ids.dtype().is_int() || !attention_mask.dtype().is_int() {
        return bad("input_ids and attention_mask must be integer tensors".into());
    }
    let ids = input_ids
        .to_dtype(DType::I64)?
        .flatten_all()?
        .to_vec1::<i64>()?;
    if let Some(id) = ids
        .iter()
        .find(|&&id| id < 0 || id as u64 >= vocab_size as u64)
    {
        return bad(format!(
            "token id {id} outside the vocabulary of {vocab_size}"
        ));
    }
    let mask = attention_mask
        .to_dtype(DType::I64)?
        .flatten_all()?
        .to_vec1::<i64>()?;
    if mask.iter().any(|&m| m != 0 && m != 1) {
        return bad("attention_mask must hold only 0 and 1".into());
    }
    let ids: Vec<u32> = ids.into_iter().map(|id| id as u32).collect();
    let mask: Vec<u32> = mask.into_iter().map(|m| m as u32).collect();
    Ok((
        Tensor::from_vec(ids, (b, l), device)?,
        Tensor::from_vec(mask, (b, l), device)?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[i64], b: usize, l: usize) -> Tensor {
        Tensor::from_vec(v.to_vec(), (b, l), &Device::Cpu).unwrap()
    }

    #[test]
    fn text_inputs_are_validated() {
        let ok = text_inputs(
            &t(&[1, 2, 3, 0], 2, 2),
            &t(&[1, 1, 1, 0], 2, 2),
            4,
            5,
            &Device::Cpu,
        )
        .unwrap();
        assert_eq!(ok.0.to_vec2::<u32>().unwrap(), vec![vec![1, 2], vec![3, 0]]);
        assert_eq!(ok.1.to_vec2::<u32>().unwrap(), vec![vec![1, 1], vec![1, 0]]);
        let cases = [
            (t(&[1, 2, 3, 0], 2, 2), t(&[1, 1, 1, 0], 1, 4), 4, 5),
            (t(&[1, 2, 3, 0], 2, 2), t(&[1, 1, 1, 0], 2, 2), 1, 5),
            (t(&[1, 2, 3, 5], 2, 2), t(&[1, 1, 1, 0], 2, 2), 4, 5),
            (t(&[1, 2, 3, -1], 2, 2), t(&[1, 1, 1, 0], 2, 2), 4, 5),
            (t(&[1, 2, 3, 0], 2, 2), t(&[1, 2, 1, 0], 2, 2), 4, 5),
            (t(&[], 0, 2), t(&[], 0, 2), 4, 5),
        ];
        for (ids, mask, max_len, vocab) in cases {
            assert!(matches!(
                text_inputs(&ids, &mask, max_len, vocab, &Device::Cpu),
                Err(ModelError::InvalidInput(_))
            ));
        }
        let floats = Tensor::zeros((1, 2), DType::F32, &Device::Cpu).unwrap();
        assert!(text_inputs(&floats, &floats, 4, 5, &Device::Cpu).is_err());
    }
}
