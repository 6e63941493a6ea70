//! Parity with Sa2VA's own remote code (`Sa2VAChatModel.predict_forward`
//! of bytedance/Sa2VA's `projects/llava_sam2/hf/models/`) on the golden
//! fixture `tests/fixtures/sa2va.tar.xz` (its README names the code's
//! commit, the command and every shim): a tiny random-weight `sa2va_chat`
//! checkpoint in the layout `convert_to_hf.py` writes (InternViT with
//! LayerNorm and qkv biases, pixel shuffle 0.5, `mlp1`, a Qwen2 decoder with
//! GQA and tied embeddings; SAM2 stubbed), prompted as `predict_forward`
//! prompts (`<image>` + prompt in the `qwen_chat` template, 1 to 12 tiles
//! plus the thumbnail); and one with Sa2VA-4B's `phi3_chat` template, the
//! 6B tower's qk-norm and RMSNorm without qkv biases, `select_layer` -2
//! and an untied head.
//!
//! Checked at float32: pixel values (every tile) exactly, ids identical,
//! every decoder hidden state within 1e-4 + 1e-4 relative, the greedy ids
//! identical and the hidden states at the generated positions within the
//! same tolerance; a batch of mixed image sizes equals one by one.

use std::sync::OnceLock;

use candle_core::{DType, Device};
use embed_server::models::internvl::InternVl;
use embed_server::models::sa2va;
use embed_server::models::vlm::VlmInput;
use embed_server::models::{ChatVlm, EmbedModel};

mod chat;
mod common;
mod composed;

use chat::check_batch_equals_one_by_one;
use common::{Case, Fixture};
use composed::check_case;

/// `<repo>/.deps/fixtures/sa2va` (or `$PROMPTLAM_SA2VA_FIXTURES`), where
/// `make setup` unpacks `tests/fixtures/sa2va.tar.xz`.
fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| Fixture::golden("sa2va"))
}

/// The checkpoints: `qwen_chat` on the 300M tower's layout, and Sa2VA-4B's
/// `phi3_chat` on the 6B tower's (qk-norm, RMSNorm) at layer -2, untied.
const KINDS: [&str; 2] = ["sa2va", "sa2va-phi3"];

fn load_kind(kind: &str) -> InternVl {
    sa2va::load(&fixture().dir.join(kind), &Device::Cpu, DType::F32)
        .unwrap_or_else(|e| panic!("loading {kind}: {e}"))
}

fn load() -> InternVl {
    load_kind("sa2va")
}

#[test]
fn every_case_matches_the_remote_code() {
    for kind in KINDS {
        let model = load_kind(kind);
        let cases: Vec<&Case> = fixture()
            .cases
            .cases
            .iter()
            .filter(|c| c.model == kind)
            .collect();
        assert!(
            cases.iter().any(|c| c.generated),
            "{kind}: no generated case"
        );
        let worst = cases
            .iter()
            .map(|c| check_case(&model, fixture(), c))
            .fold(0f32, f32::max);
        eprintln!("{kind}: largest hidden-state difference {worst:e}");
        assert_eq!(model.info().model_type, "sa2va_chat");
    }
}

#[test]
fn the_prompt_is_the_image_text_then_the_prompt_in_qwen_chat() {
    let model = load();
    let input = model.process(&fixture().image("frame"), "Hi").unwrap();
    let n = input.tiles.pixel_values.dim(0).unwrap() * model.config().tokens_per_tile();
    let context = input
        .input_ids
        .iter()
        .filter(|&&t| t == model.config().common.image_token_id)
        .count();
    assert_eq!(context, n);
    let markers = model.markers();
    for text in ["<image>", "<img>", "</img>", "<IMG_CONTEXT>"] {
        assert!(markers.check(&format!("a {text} b")).is_err(), "{text}");
    }
}

#[test]
fn images_give_one_tile_and_several() {
    let model = load();
    let tiles: std::collections::BTreeSet<usize> = ["frame", "small", "wide", "tall", "one"]
        .iter()
        .map(|name| {
            let input = model.process(&fixture().image(name), "Hi").unwrap();
            input.tiles.pixel_values.dim(0).unwrap()
        })
        .collect();
    assert!(
        tiles.contains(&1) && tiles.iter().any(|&n| n > 2),
        "{tiles:?}"
    );
}

#[test]
fn mixed_image_sizes_in_a_batch_equal_one_by_one() {
    for kind in KINDS {
        batch_equals_one_by_one(kind);
    }
}

fn batch_equals_one_by_one(kind: &str) {
    let model = load_kind(kind);
    let f = fixture();
    let items: Vec<VlmInput> = [
        ("wide", "What is the robot doing?"),
        ("small", "Hi"),
        ("tall", "Focus on the robot arm."),
        ("one", "Hi"),
    ]
    .iter()
    .map(|(img, p)| model.process(&f.image(img), p).unwrap())
    .collect();
    check_batch_equals_one_by_one(&model, &items, &[3, 5, 4, 2], 0.0, kind);
}

#[test]
fn parameter_count_is_the_served_tensors() {
    for kind in KINDS {
        served_tensors(kind);
    }
}

fn served_tensors(kind: &str) {
    let model = load_kind(kind);
    let path = fixture().dir.join(kind).join("model.safetensors");
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let served: usize = tensors
        .iter()
        .filter(|(name, _)| {
            !name.starts_with("grounding_encoder.") && !name.starts_with("text_hidden_fcs.")
        })
        .map(|(_, t)| t.elem_count())
        .sum();
    assert!(tensors.keys().any(|n| n.starts_with("text_hidden_fcs.")));
    assert_eq!(model.config().parameter_count(), served);
}

/// `StopWordStoppingCriteria`: the answer ends once its decoded text, line
/// breaks dropped, ends with a stop word (`qwen_chat`'s `<|im_end|>` and
/// `<|endoftext|>`), even spelt in pieces; or at the tokenizer's EOS.
#[test]
fn answers_end_at_the_templates_stop_words_as_text() {
    let model = load();
    let tokenizer =
        tokenizers::Tokenizer::from_file(fixture().dir.join("sa2va/tokenizer.json")).unwrap();
    let ids = |text: &str| tokenizer.encode(text, false).unwrap().get_ids().to_vec();
    let pieces = |parts: &[&str]| parts.iter().flat_map(|p| ids(p)).collect::<Vec<u32>>();
    let eos = tokenizer.token_to_id("<|im_end|>").unwrap();
    assert!(model.ends_answer(&[ids("robot")[0], eos]));
    assert!(model.ends_answer(&pieces(&["the arm", "<|endoftext|>"])));
    assert!(model.ends_answer(&pieces(&["arm <|", "im_", "\n", "end|>"])));
    assert!(!model.ends_answer(&pieces(&["arm <|", "im_"])));
    assert!(!model.ends_answer(&pieces(&["<|im_end|> and more"])));
    assert!(!model.ends_answer(&[]));
}
