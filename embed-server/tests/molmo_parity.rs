//! Parity with the Molmo v1 HF remote code on the golden fixtures in
//! `$PROMPTLAM_MOLMO_FIXTURES` (default `<repo>/.deps/fixtures/molmo`, which
//! `make setup` unpacks from `tests/fixtures/molmo.tar.xz`; see its README): tiny random models with the real geometry, run by the
//! reference on CPU in `f32`.
//!
//! Checked: the processor's outputs for every image (ids and
//! `image_input_idx` exact, masks within 1e-6, crops within 2e-4); the real
//! tokenizer's ids; the projected image features; every hidden state, the
//! last logits, the greedy ids, the per-step logits, the hidden states at
//! the generated positions and the pooled vectors of every case, within
//! 1e-4 + 1e-4·|x|; a padded batch against single runs; a bf16 load.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use candle_core::{DType, Device, IndexOp, Tensor};
use embed_server::models::molmo::{Molmo, MolmoInputs, MolmoProcessor, ProcessorConfig};
use embed_server::models::{Answer, ModelError, Taps};
use embed_server::pooling::{Reduce, pool};

mod common;

const TOL: f32 = 1e-4;

fn fixtures() -> PathBuf {
    common::golden_dir("molmo")
}

fn load_st(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn cases() -> &'static serde_json::Value {
    static CASES: OnceLock<serde_json::Value> = OnceLock::new();
    CASES.get_or_init(|| {
        let text = std::fs::read_to_string(fixtures().join("cases.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    })
}

fn model(name: &str) -> &'static Molmo {
    static D: OnceLock<Molmo> = OnceLock::new();
    static O: OnceLock<Molmo> = OnceLock::new();
    let cell = match name {
        "tiny-d" => &D,
        "tiny-o" => &O,
        other => panic!("no model {other}"),
    };
    cell.get_or_init(|| Molmo::load(&fixtures().join(name), &Device::Cpu, DType::F32).unwrap())
}

fn image(name: &str) -> image::DynamicImage {
    let file = cases()["images"][name]["file"].as_str().unwrap();
    image::open(fixtures().join(file)).unwrap()
}

fn f32s(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn i64s(t: &Tensor) -> Vec<i64> {
    t.to_dtype(DType::I64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// Max |a - b|, asserting `|a - b| <= atol + rtol·|b|` everywhere.
fn close(what: &str, got: &Tensor, want: &Tensor, atol: f32, rtol: f32) -> f32 {
    assert_eq!(got.dims(), want.dims(), "{what}: shapes");
    let (g, w) = (f32s(got), f32s(want));
    let mut max = 0f32;
    for (i, (a, b)) in g.iter().zip(&w).enumerate() {
        let d = (a - b).abs();
        assert!(d <= atol + rtol * b.abs(), "{what}[{i}]: {a} vs {b}");
        max = max.max(d);
    }
    max
}

/// The stored processor outputs with the case's ids, as the model takes them.
fn fixture_inputs(case: &serde_json::Value) -> MolmoInputs {
    let dir = fixtures();
    let p = load_st(&dir.join(case["processor_file"].as_str().unwrap()));
    let e = load_st(&dir.join(case["file"].as_str().unwrap()));
    MolmoInputs {
        input_ids: i64s(&e["input_ids"])
            .into_iter()
            .map(|i| i as u32)
            .collect(),
        images: p["images"].clone(),
        image_input_idx: p["image_input_idx"].clone(),
        image_masks: p["image_masks"].clone(),
    }
}

fn model_cases(model: &str) -> Vec<&'static serde_json::Value> {
    cases()["cases"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["model"] == model)
        .collect()
}

#[test]
fn processor_matches_the_reference() {
    let m = model("tiny-d");
    for case in model_cases("tiny-d") {
        let got = m
            .process(
                &image(case["image"].as_str().unwrap()),
                case["prompt"].as_str().unwrap(),
            )
            .unwrap();
        let want = fixture_inputs(case);
        let id = case["id"].as_str().unwrap();
        assert_eq!(got.input_ids, want.input_ids, "{id}: input_ids");
        assert_eq!(
            i64s(&got.image_input_idx),
            i64s(&want.image_input_idx),
            "{id}: image_input_idx"
        );
        let masks = close(
            &format!("{id} masks"),
            &got.image_masks,
            &want.image_masks,
            1e-6,
            0.0,
        );
        let images = close(&format!("{id} images"), &got.images, &want.images, 0.0, 0.0);
        println!("{id}: masks max |diff| {masks:e}, images max |diff| {images:e}");
    }
}

#[test]
fn real_tokenizer_ids_are_exact() {
    let dir = fixtures().join("tokenizer-real");
    let text = std::fs::read_to_string(dir.join("cases.json")).unwrap();
    let cases: serde_json::Value = serde_json::from_str(&text).unwrap();
    let tokenizer = tokenizers::Tokenizer::from_file(dir.join("tokenizer.json")).unwrap();
    let processor =
        MolmoProcessor::new(tokenizer, ProcessorConfig::default(), "<|endoftext|>", None).unwrap();
    let ids = |v: &serde_json::Value| -> Vec<u32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|i| i.as_u64().unwrap() as u32)
            .collect()
    };
    for (name, id) in cases["special_ids"].as_object().unwrap() {
        assert_eq!(
            processor.tokenizer().token_to_id(name),
            Some(id.as_u64().unwrap() as u32)
        );
    }
    let tok = processor.tokenizer();
    for p in cases["prompts"].as_array().unwrap() {
        let text = embed_server::models::molmo::prompt_text(p["prompt"].as_str().unwrap());
        assert_eq!(text, p["text"].as_str().unwrap());
        let enc = tok.encode(text.as_str(), false).unwrap();
        assert_eq!(enc.get_ids(), ids(&p["ids"]).as_slice(), "{text:?}");
    }
    for e in cases["edge_strings"].as_array().unwrap() {
        let text = e["text"].as_str().unwrap();
        let enc = tok.encode(text, false).unwrap();
        assert_eq!(enc.get_ids(), ids(&e["ids"]).as_slice(), "{text:?}");
        let decoded = tok.decode(enc.get_ids(), false).unwrap();
        assert_eq!(decoded, e["decoded"].as_str().unwrap(), "{text:?}");
    }
    let prompts: HashMap<&str, &str> = cases["prompts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["id"].as_str().unwrap(), p["prompt"].as_str().unwrap()))
        .collect();
    for c in cases["processor_cases"].as_array().unwrap() {
        let img = image(c["image"].as_str().unwrap());
        let got = processor
            .process(&img, prompts[c["prompt_id"].as_str().unwrap()])
            .unwrap();
        assert_eq!(got.input_ids, ids(&c["input_ids"]), "{c}");
    }
}

#[test]
fn image_features_match() {
    let dir = fixtures();
    for (model_name, images) in [
        (
            "tiny-d",
            vec!["frame_128", "synth_320x240", "synth_640x480"],
        ),
        ("tiny-o", vec!["synth_320x240"]),
    ] {
        let m = model(model_name);
        for img in images {
            let case = model_cases(model_name)
                .into_iter()
                .find(|c| c["image"] == img)
                .unwrap();
            let want =
                load_st(&dir.join(format!("expected/{model_name}/vision__{img}.safetensors")));
            let got = m.image_features(&fixture_inputs(case)).unwrap();
            let err = close(
                &format!("{model_name} {img}"),
                &got,
                &want["image_features"],
                TOL,
                TOL,
            );
            println!("{model_name} vision__{img}: image_features max |diff| {err:e}");
        }
    }
}

/// Pooled vector `[D]` of `h` `[n, D]` over all its rows.
fn pooled(h: &Tensor, reduce: Reduce) -> Tensor {
    let n = h.dim(0).unwrap();
    let mask = Tensor::ones((1, n), DType::U8, h.device()).unwrap();
    pool(&h.unsqueeze(0).unwrap(), &mask, reduce, false)
        .unwrap()
        .squeeze(0)
        .unwrap()
}

fn check_cases(model_name: &str) {
    let dir = fixtures();
    let m = model(model_name);
    let l = m.num_hidden_states() - 1;
    for case in model_cases(model_name) {
        let id = case["id"].as_str().unwrap();
        let want = load_st(&dir.join(case["file"].as_str().unwrap()));
        let inputs = fixture_inputs(case);
        let out = m.hidden_states(&[&inputs]).unwrap();
        assert_eq!(out.layers.len(), l + 1);
        assert_eq!(out.lengths().unwrap(), vec![inputs.seq_len()]);
        let mut max_hidden = 0f32;
        for (i, h) in out.layers.iter().enumerate() {
            let e = close(
                &format!("{id} hidden_states[{i}]"),
                &h.squeeze(0).unwrap(),
                &want["hidden_states"].get(i).unwrap(),
                TOL,
                TOL,
            );
            max_hidden = max_hidden.max(e);
        }
        // Pooled prompt vectors, through the server's pooling.
        let mask = out.mask.clone();
        let mut max_pooled = 0f32;
        for (layer, tag) in [(l, "L-1"), (l - 1, "L-2")] {
            for (reduce, r) in [(Reduce::Mean, "mean"), (Reduce::Last, "last")] {
                let p = pool(&out.layers[layer], &mask, reduce, false)
                    .unwrap()
                    .squeeze(0)
                    .unwrap();
                let key = format!("pooled.prompt.{r}.{tag}");
                max_pooled =
                    max_pooled.max(close(&format!("{id} {key}"), &p, &want[&key], TOL, TOL));
            }
        }

        let n = want["gen_ids"].dim(0).unwrap();
        let g = m.generate(&inputs, n, &|| true).unwrap();
        let want_ids: Vec<u32> = i64s(&want["gen_ids"])
            .into_iter()
            .map(|i| i as u32)
            .collect();
        assert_eq!(g.token_ids, want_ids, "{id}: gen_ids");
        assert_eq!(g.prompt_len, inputs.seq_len());
        let logits_last = close(
            &format!("{id} logits_last"),
            &g.logits.i(0).unwrap(),
            &want["logits_last"],
            TOL,
            TOL,
        );
        let step_logits = close(
            &format!("{id} gen_step_logits"),
            &g.logits,
            &want["gen_step_logits"],
            TOL,
            TOL,
        );
        // The states that produced each token: the prompt's last position,
        // then the generated tokens but the last.
        let mut max_gen = 0f32;
        for (layer, name) in [(l, "gen_step_hidden_last"), (l - 1, "gen_step_hidden_prev")] {
            let s = inputs.seq_len();
            let first = out.layers[layer].i((0, s - 1..s)).unwrap();
            let rest = g.hidden_states[layer].narrow(0, 0, n - 1).unwrap();
            let steps = Tensor::cat(&[&first, &rest], 0).unwrap();
            max_gen = max_gen.max(close(
                &format!("{id} {name}"),
                &steps,
                &want[name],
                TOL,
                TOL,
            ));
        }
        for (layer, name, tag) in [
            (l, "gen_hidden_last", "L-1"),
            (l - 1, "gen_hidden_prev", "L-2"),
        ] {
            let h = &g.hidden_states[layer];
            max_gen = max_gen.max(close(&format!("{id} {name}"), h, &want[name], TOL, TOL));
            for (reduce, r) in [(Reduce::Mean, "mean"), (Reduce::Last, "last")] {
                let key = format!("pooled.generated.{r}.{tag}");
                max_pooled = max_pooled.max(close(
                    &format!("{id} {key}"),
                    &pooled(h, reduce),
                    &want[&key],
                    TOL,
                    TOL,
                ));
            }
        }
        println!(
            "{id}: hidden max |diff| {max_hidden:e}, logits_last {logits_last:e}, gen_step_logits {step_logits:e}, gen_hidden {max_gen:e}, pooled {max_pooled:e}"
        );
    }
}

#[test]
fn tiny_d_cases_match() {
    check_cases("tiny-d");
}

#[test]
fn tiny_o_cases_match() {
    check_cases("tiny-o");
}

#[test]
fn batches_equal_single_runs() {
    let dir = fixtures();
    let m = model("tiny-d");
    let batch = &cases()["batched"][0];
    let want = load_st(&dir.join(batch["file"].as_str().unwrap()));
    let by_id = |id: &str| {
        cases()["cases"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["id"] == id)
            .unwrap()
    };
    let rows: Vec<&serde_json::Value> = batch["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| by_id(r["case"].as_str().unwrap()))
        .collect();
    let inputs: Vec<MolmoInputs> = rows.iter().map(|c| fixture_inputs(c)).collect();
    let refs: Vec<&MolmoInputs> = inputs.iter().collect();
    let out = m.hidden_states(&refs).unwrap();
    let valid: Vec<usize> = i64s(&want["valid_len"])
        .into_iter()
        .map(|v| v as usize)
        .collect();
    assert_eq!(out.lengths().unwrap(), valid);
    let width = want["input_ids"].dim(1).unwrap();
    assert_eq!(out.layers[0].dims(), &[2, width, 64]);
    // Batched rows equal the single-item fixtures on their valid positions.
    for (r, case) in rows.iter().enumerate() {
        let single = load_st(&dir.join(case["file"].as_str().unwrap()));
        for (i, h) in out.layers.iter().enumerate() {
            let got = h.i((r, 0..valid[r])).unwrap();
            let err = close(
                &format!("batch row {r} [{i}]"),
                &got,
                &single["hidden_states"].get(i).unwrap(),
                TOL,
                TOL,
            );
            assert!(err <= TOL);
        }
        let answer = m.generate(&inputs[r], 8, &|| true).unwrap();
        let want_ids: Vec<u32> = i64s(&want["gen_ids"].get(r).unwrap())
            .into_iter()
            .map(|i| i as u32)
            .collect();
        assert_eq!(answer.token_ids, want_ids);
    }

    // Mixed image sizes (7, 2 and 2 crops) and lengths against one by one.
    let mixed = [
        ("synth_640x480", "gripper"),
        ("frame_128", "focus"),
        ("synth_320x240", "puck"),
    ];
    let prompts: HashMap<&str, &str> = cases()["prompts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["id"].as_str().unwrap(), p["prompt"].as_str().unwrap()))
        .collect();
    let items: Vec<MolmoInputs> = mixed
        .iter()
        .map(|(img, p)| m.process(&image(img), prompts[p]).unwrap())
        .collect();
    let refs: Vec<&MolmoInputs> = items.iter().collect();
    let out = m.hidden_states(&refs).unwrap();
    let mut max = 0f32;
    for (r, item) in items.iter().enumerate() {
        let single = m.hidden_states(&[item]).unwrap();
        assert_eq!(out.lengths().unwrap()[r], item.seq_len());
        for (b, s) in out.layers.iter().zip(&single.layers) {
            let got = b.i((r, 0..item.seq_len())).unwrap();
            max = max.max(close(
                "mixed batch",
                &got,
                &s.squeeze(0).unwrap(),
                1e-5,
                1e-5,
            ));
        }
    }
    println!("mixed batch vs single: max |diff| {max:e}");

    // Batched greedy answers: the same token ids as one by one, hidden states
    // within 1e-5, rows of different lengths and limits leaving the batch at
    // their own step; a row whose request gave up is dropped, the rest go on.
    let limits = [8usize, 3, 6];
    let yes = || true;
    let no = || false;
    let answers: Vec<Answer<'_, MolmoInputs>> = items
        .iter()
        .zip(limits)
        .map(|(input, max_new_tokens)| Answer {
            input,
            max_new_tokens,
            keep_going: &yes,
        })
        .collect();
    let taps = Taps::all(m.num_hidden_states());
    let batched = m.generate_batch(&answers, &taps).unwrap();
    let mut max = 0f32;
    for ((item, limit), got) in items.iter().zip(limits).zip(&batched) {
        let got = got.as_ref().unwrap();
        let alone = m.generate(item, limit, &|| true).unwrap();
        assert_eq!(got.token_ids, alone.token_ids, "token ids");
        assert!(got.token_ids.len() <= limit);
        for (g, a) in got.hidden_states.iter().zip(&alone.hidden_states) {
            max = max.max(close("batched answer", g, a, 1e-5, 1e-5));
        }
        max = max.max(close(
            "batched logits",
            &got.logits,
            &alone.logits,
            1e-5,
            1e-5,
        ));
    }
    println!("batched generation vs single: max |diff| {max:e}");
    let mut answers = answers;
    answers[1].keep_going = &no;
    let dropped = m.generate_batch(&answers, &Taps::new([1])).unwrap();
    assert!(matches!(dropped[1], Err(ModelError::Cancelled)));
    for r in [0, 2] {
        let got = dropped[r].as_ref().unwrap();
        assert_eq!(got.token_ids, batched[r].as_ref().unwrap().token_ids);
        assert_eq!(got.hidden_states.len(), 1, "only the tapped state");
        close(
            "tapped answer",
            &got.hidden_states[0],
            &batched[r].as_ref().unwrap().hidden_states[1],
            1e-5,
            1e-5,
        );
    }
}

#[test]
fn bf16_load_runs_close_to_f32() {
    let dir = fixtures();
    let m = Molmo::load(&dir.join("tiny-d"), &Device::Cpu, DType::BF16).unwrap();
    assert_eq!(m.dtype(), DType::BF16);
    let case = model_cases("tiny-d")[1];
    let want = load_st(&dir.join(case["file"].as_str().unwrap()));
    let inputs = fixture_inputs(case);
    let out = m.hidden_states(&[&inputs]).unwrap();
    for (i, h) in out.layers.iter().enumerate() {
        assert_eq!(h.dtype(), DType::BF16);
        let got = f32s(h);
        assert!(got.iter().all(|v| v.is_finite()), "layer {i} not finite");
        let want = f32s(&want["hidden_states"].get(i).unwrap());
        let scale = want.iter().fold(0f32, |a, b| a.max(b.abs()));
        let err = got
            .iter()
            .zip(&want)
            .fold(0f32, |a, (g, w)| a.max((g - w).abs()));
        println!("bf16 hidden_states[{i}]: max |diff| {err:e} (max |x| {scale})");
        assert!(err <= 0.1 * scale, "layer {i}: {err} vs scale {scale}");
    }
    let g = m.generate(&inputs, 2, &|| true).unwrap();
    assert_eq!(g.token_ids.len(), 2);
}
