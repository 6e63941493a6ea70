//! The checks every chat-VLM parity test runs on the shared decoder
//! (`ChatVlm`): one case against its references, and a batch of mixed
//! image sizes against its items alone.

use std::collections::HashMap;

use candle_core::{IndexOp, Tensor};
use embed_server::models::greedy::Generated;
use embed_server::models::{Answer, ChatVlm, Taps};

use crate::common::{BATCH_TOL, TOL, excess, ids};

/// A chat VLM's prompt pass over `input` — every hidden state — and, with
/// `answer` (its `max_new_tokens`), its greedy ids and the hidden states at
/// the answer's positions, against the references `r` of case `name`:
/// within [`TOL`] + [`TOL`] relative. Returns the largest absolute
/// difference of the prompt's states.
pub fn check_chat_case<M: ChatVlm>(
    model: &M,
    input: &M::Input,
    r: &HashMap<String, Tensor>,
    name: &str,
    answer: Option<usize>,
) -> f32 {
    let n = model.num_hidden_states();
    let states = model.tapped_hidden_states(&[input], &Taps::all(n)).unwrap();
    let mut worst = 0f32;
    for i in 0..n {
        let ours = states.layer(i).unwrap().i(0).unwrap();
        let reference = &r[&format!("hidden_states.{i}")];
        let d = excess(&ours, reference, TOL);
        assert!(d <= TOL, "{name}: hidden_states[{i}] off by {d}");
        worst = worst.max(excess(&ours, reference, 0.0));
    }
    if let Some(max_new_tokens) = answer {
        let keep_going = || true;
        let answer = Answer {
            input,
            max_new_tokens,
            keep_going: &keep_going,
        };
        let g = model
            .generate_batch(&[answer], &Taps::all(n))
            .unwrap()
            .pop()
            .unwrap()
            .unwrap();
        assert_eq!(g.token_ids, ids(&r["generated_ids"]), "{name}: greedy ids");
        for i in 0..n {
            let d = excess(&g.hidden_states[i], &r[&format!("generated.{i}")], TOL);
            assert!(d <= TOL, "{name}: generated hidden_states[{i}] off by {d}");
        }
    }
    worst
}

/// A batch of `items` (mixed image sizes and lengths) equals each item run
/// alone, within [`BATCH_TOL`] (+ `rel` relative): every prompt hidden
/// state, and the greedy answers of `max_new_tokens[b]` tokens decoded
/// together (ids identical). Returns the batched answers.
pub fn check_batch_equals_one_by_one<M: ChatVlm>(
    model: &M,
    items: &[M::Input],
    max_new_tokens: &[usize],
    rel: f32,
    what: &str,
) -> Vec<Generated> {
    let n = model.num_hidden_states();
    let taps = Taps::all(n);
    let refs: Vec<&M::Input> = items.iter().collect();
    let batch = model.tapped_hidden_states(&refs, &taps).unwrap();
    let lengths = batch.lengths().unwrap();
    for (b, item) in items.iter().enumerate() {
        let len = M::seq_len(item);
        assert_eq!(lengths[b], len, "{what}: row {b} length");
        let single = model.tapped_hidden_states(&[item], &taps).unwrap();
        for i in 0..n {
            let ours = batch.layer(i).unwrap().i((b, ..len)).unwrap();
            let d = excess(&ours, &single.layer(i).unwrap().i(0).unwrap(), rel);
            assert!(d <= BATCH_TOL, "{what}: row {b} layer {i} off by {d}");
        }
    }
    let keep_going = || true;
    let answers: Vec<Answer<'_, M::Input>> = items
        .iter()
        .zip(max_new_tokens)
        .map(|(input, &max_new_tokens)| Answer {
            input,
            max_new_tokens,
            keep_going: &keep_going,
        })
        .collect();
    assert_eq!(answers.len(), items.len(), "{what}: one limit per item");
    let together: Vec<Generated> = model
        .generate_batch(&answers, &taps)
        .unwrap()
        .into_iter()
        .map(|g| g.unwrap())
        .collect();
    for (answer, got) in answers.iter().zip(&together) {
        let alone = model
            .generate_batch(std::slice::from_ref(answer), &taps)
            .unwrap()
            .pop()
            .unwrap()
            .unwrap();
        assert_eq!(got.token_ids, alone.token_ids, "{what}: batched greedy ids");
        for (x, y) in got.hidden_states.iter().zip(&alone.hidden_states) {
            let d = excess(x, y, rel);
            assert!(
                d <= BATCH_TOL,
                "{what}: batched generated states off by {d}"
            );
        }
    }
    together
}
