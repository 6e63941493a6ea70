//! Parity with transformers for the T5 encoder family: tiny random-weight
//! `t5` (relu, few relative-position buckets, an encoder-only checkpoint),
//! `t5` gated-gelu (a whole seq2seq checkpoint, `d_kv * num_heads !=
//! d_model`) and `mt5` (gated-silu over mt5's defaults), made by
//! `tests/parity/make_t5.py` with the .venv transformers (eager attention).
//!
//! Checked at float32: token ids and padding masks identical; every entry of
//! `hidden_states` (the last one after `final_layer_norm`, as transformers
//! reports it) within 1e-4 + 1e-4 relative, from one padded batch of four
//! prompts; each prompt alone equal to its batch row within 1e-5 on its
//! tokens; tapped entries identical to the whole tuple's; images refused.

use std::collections::BTreeMap;

use candle_core::{DType, Device, IndexOp, Tensor};
use embed_server::models::t5::T5;
use embed_server::models::{EmbedModel, ModelError, Taps, Tower};

mod common;

use common::{BATCH_TOL, Case, Fixture, TOL, excess, ids};

fn load(fixture: &Fixture, name: &str) -> T5 {
    let dir = fixture.dir.join(name);
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    T5::load(&dir, &config, &Device::Cpu, DType::F32).unwrap()
}

#[test]
fn t5_encoders_match_transformers() {
    let fixture = Fixture::make("make_t5.py", "t5_parity");
    assert_eq!(
        fixture.cases.max_new_tokens, 0,
        "an encoder generates nothing"
    );
    let mut by_model: BTreeMap<&str, Vec<&Case>> = BTreeMap::new();
    for case in &fixture.cases.cases {
        assert!(case.image.is_empty() && !case.generated, "{}", case.case);
        by_model.entry(&case.model).or_default().push(case);
    }
    assert_eq!(by_model.len(), 3);
    for (name, cases) in by_model {
        let model = load(&fixture, name);
        let info = model.info().clone();
        assert!(info.text_only && !info.promptable);
        let n = info.num_hidden_states;
        let prompts: Vec<&str> = cases.iter().map(|c| c.prompt.as_str()).collect();
        let batch = model.tokenize(&prompts).unwrap();
        let states = model
            .hidden_states(&batch.input_ids, &batch.attention_mask)
            .unwrap();
        assert_eq!(states.len(), n, "{name}");
        let mut worst = 0f32;
        let mut alone_worst = 0f32;
        for (k, case) in cases.iter().enumerate() {
            let refs = fixture.refs(&case.case);
            let row_ids = ids(&batch.input_ids.i(k).unwrap());
            assert_eq!(
                row_ids,
                ids(&refs["input_ids"].i(0).unwrap()),
                "{}",
                case.case
            );
            let mask = ids(&batch.attention_mask.i(k).unwrap());
            assert_eq!(
                mask,
                ids(&refs["attention_mask"].i(0).unwrap()),
                "{}",
                case.case
            );
            for (i, s) in states.iter().enumerate() {
                let want = &refs[&format!("hidden_states.{i}")];
                let got = s.i(k..k + 1).unwrap();
                let d = excess(&got, want, 0.0);
                let over = excess(&got, want, TOL);
                assert!(over <= TOL, "{}: hidden state {i} off by {d:e}", case.case);
                worst = worst.max(d);
            }
            // Alone, on its real tokens.
            let len = batch.lengths[k];
            let one = model.tokenize(&[case.prompt.as_str()]).unwrap();
            let single = model
                .hidden_states(&one.input_ids, &one.attention_mask)
                .unwrap();
            for (b, s) in states.iter().zip(&single) {
                let row = b.i((k..k + 1, 0..len)).unwrap();
                let d = excess(&row, s, 0.0);
                assert!(d <= BATCH_TOL, "{}: batch vs alone {d:e}", case.case);
                alone_worst = alone_worst.max(d);
            }
        }
        // The served path: taps keep exactly their entries.
        let items: Vec<_> = prompts
            .iter()
            .map(|p| model.prepare(None, Some(p)).unwrap())
            .collect();
        assert!(items.iter().all(|p| p.tower == Tower::Text));
        let inputs: Vec<_> = items.iter().map(|p| &p.input).collect();
        for taps in [vec![n - 1], vec![0, n - 2], vec![1, n - 1]] {
            let got = model
                .forward(Tower::Text, &inputs, &Taps::new(taps.clone()))
                .unwrap();
            for (t, g) in taps.iter().zip(&got.layers) {
                assert_eq!(
                    excess(g, &states[*t], 0.0),
                    0.0,
                    "{name} tap {t} of {taps:?}"
                );
            }
            let mask: Tensor = got.mask.to_dtype(DType::U32).unwrap();
            assert_eq!(
                mask.to_vec2::<u32>().unwrap(),
                batch.attention_mask.to_vec2::<u32>().unwrap()
            );
        }
        let image = fixture.image("frame");
        for prompt in [None, Some("open the drawer")] {
            assert!(matches!(
                model.prepare(Some(&image), prompt),
                Err(ModelError::TextOnly { .. })
            ));
        }
        eprintln!(
            "{name:9} {n} hidden states: max abs diff {worst:.2e}, batch vs alone {alone_worst:.2e}"
        );
    }
}
