//! Parity with SAIL's own code (GitHub ByteDance-Seed/SAIL's
//! `modeling_sail.py` + `example.py`, run by `tests/parity/make_sail.py`)
//! on the golden fixtures `make setup` unpacks from
//! `tests/fixtures/sail.tar.xz` (see its README: the commit, the command,
//! the shims): a checkpoint with GQA, untied head, 8-pixel patches and a
//! sliding window shorter than its image blocks and prompts, and one with a
//! single head, tied embeddings, no window and 4-pixel patches; images the
//! resize rule enlarges and stretches, one with alpha.
//!
//! Checked at float32: pixel values (the raw patches) exactly, the patch
//! grid, ids and M-RoPE positions identical, every decoder hidden state
//! within 1e-4 + 1e-4 relative, the greedy ids identical and the hidden
//! states at the generated positions within the same tolerance; the resize
//! rule's sizes for large images and its cap; a batch of mixed image sizes
//! equals one by one.

use std::sync::OnceLock;

use candle_core::{DType, Device, Tensor};
use embed_server::models::ChatVlm;
use embed_server::models::sail::{Sail, SailInput, resized_size};
use serde::Deserialize;

mod chat;
mod common;

use chat::{check_batch_equals_one_by_one, check_chat_case};
use common::{Case, Fixture, excess, ids};

/// `$PROMPTLAM_SAIL_FIXTURES`, or `<repo>/.deps/fixtures/sail`, where
/// `make setup` unpacks `tests/fixtures/sail.tar.xz`.
fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| Fixture::golden("sail"))
}

fn load(name: &str) -> Sail {
    Sail::load(&fixture().dir.join(name), &Device::Cpu, DType::F32)
        .unwrap_or_else(|e| panic!("loading {name}: {e}"))
}

/// One case against SAIL's outputs; returns the largest hidden-state
/// difference.
fn check_case(model: &Sail, case: &Case) -> f32 {
    let f = fixture();
    let r = f.refs(&case.case);
    let input = model.process(&f.image(&case.image), &case.prompt).unwrap();
    let name = &case.case;
    let pixels = &input.image.pixel_values;
    assert_eq!(
        pixels.dims(),
        r["pixel_values"].dims(),
        "{name}: pixel_values shape"
    );
    let d = excess(pixels, &r["pixel_values"], 0.0);
    assert!(d <= 0.0, "{name}: pixel values differ by {d}");
    let (rows, cols) = input.image.grid;
    let grid = r["grid"].to_vec1::<i64>().unwrap();
    assert_eq!(grid, vec![rows as i64, cols as i64], "{name}: grid");
    assert_eq!(input.input_ids, ids(&r["input_ids"]), "{name}: input_ids");
    let positions = r["position_ids"].to_vec2::<i64>().unwrap();
    for (axis, want) in positions.iter().enumerate() {
        let ours: Vec<i64> = input.positions.iter().map(|p| p[axis] as i64).collect();
        assert_eq!(&ours, want, "{name}: position_ids[{axis}]");
    }
    check_chat_case(
        model,
        &input,
        &r,
        name,
        case.generated.then_some(fixture().cases.max_new_tokens),
    )
}

#[test]
fn every_case_matches_sails_code() {
    let f = fixture();
    for kind in ["gqa-window", "mha-tied"] {
        let model = load(kind);
        let cases: Vec<&Case> = f.cases.cases.iter().filter(|c| c.model == kind).collect();
        assert!(!cases.is_empty(), "{kind}: no cases");
        let mut worst = 0f32;
        for case in cases {
            worst = worst.max(check_case(&model, case));
        }
        eprintln!("{kind}: largest hidden-state difference {worst:e}");
    }
}

/// The fixtures exercise what they claim: image blocks and prompts longer
/// than the sliding window, GQA, a tied head, no window.
#[test]
fn the_fixtures_outrun_the_window() {
    let f = fixture();
    let model = load("gqa-window");
    let d = &model.config().text.decoder;
    assert!(d.num_key_value_heads < d.num_attention_heads);
    let window = d.sliding_windows[0].expect("a sliding window");
    for image in ["frame", "wide", "tall"] {
        let input = model.process(&f.image(image), "Hi").unwrap();
        assert!(input.image_block().len() > window, "{image}");
        assert!(input.seq_len() > input.image_block().len() + 2);
    }
    let tied = load("mha-tied");
    let d = &tied.config().text.decoder;
    assert!(d.tie_word_embeddings && d.sliding_windows.iter().all(Option::is_none));
    assert_ne!(
        tied.config().vision_patch_size,
        model.config().vision_patch_size
    );
}

#[derive(Deserialize)]
struct Resize {
    patch: usize,
    size: [u32; 2],
    resized: [u32; 2],
}

/// `get_resize_output_image_size` of example.py on sizes up to and past
/// the 4096-patch cap; where it gives a side of 0, the image is refused.
#[test]
fn resize_rule_matches_example_py() {
    let text = std::fs::read_to_string(fixture().dir.join("refs/cases.json")).unwrap();
    let table: Vec<Resize> = serde_json::from_value(
        serde_json::from_str::<serde_json::Value>(&text).unwrap()["resize"].clone(),
    )
    .unwrap();
    assert!(table.len() > 20);
    for Resize {
        patch,
        size: [w, h],
        resized,
    } in table
    {
        let ours = resized_size(w, h, patch);
        if resized.contains(&0) {
            assert!(ours.is_err(), "{w}x{h} at {patch}: {ours:?}");
        } else {
            let (rw, rh) = ours.unwrap();
            assert_eq!([rw, rh], resized, "{w}x{h} at {patch}");
        }
    }
}

#[test]
fn mixed_image_sizes_in_a_batch_equal_one_by_one() {
    let f = fixture();
    for kind in ["gqa-window", "mha-tied"] {
        let model = load(kind);
        let items: Vec<SailInput> = [
            ("wide", "What is the robot doing?"),
            ("tiny", "Hi"),
            ("tall", "Focus on the robot arm."),
            ("strip", "Hi"),
        ]
        .iter()
        .map(|(img, p)| model.process(&f.image(img), p).unwrap())
        .collect();
        check_batch_equals_one_by_one(&model, &items, &[3, 5, 4, 2], 0.0, kind);
    }
}

#[test]
fn prompts_holding_vision_tokens_are_refused() {
    let model = load("gqa-window");
    let markers = model.markers();
    for text in [
        "<vision>",
        "<vpatch>",
        "</vision>",
        "<vrow_sep>",
        "<vframe_sep>",
        "<|vis_cls|>",
    ] {
        assert!(
            markers.check(&format!("look {text} here")).is_err(),
            "{text} is not reserved"
        );
    }
    assert!(markers.check("[INST] a plain prompt [/INST]").is_ok());
}

/// A `mistral` checkpoint without `vis_embed` is a text-only Mistral: it is
/// refused by name, not served as SAIL.
#[test]
fn a_text_only_mistral_is_refused() {
    let src = fixture().dir.join("gqa-window");
    let dir = std::env::temp_dir().join(format!("sail-text-only-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for file in ["config.json", "tokenizer.json", "tokenizer_config.json"] {
        std::fs::copy(src.join(file), dir.join(file)).unwrap();
    }
    let mut tensors =
        candle_core::safetensors::load(src.join("model.safetensors"), &Device::Cpu).unwrap();
    tensors.remove("model.vis_embed.weight").unwrap();
    let tensors: Vec<(String, Tensor)> = tensors.into_iter().collect();
    candle_core::safetensors::save(
        &tensors
            .iter()
            .map(|(k, v)| (k.as_str(), v.clone()))
            .collect(),
        dir.join("model.safetensors"),
    )
    .unwrap();
    let err = Sail::load(&dir, &Device::Cpu, DType::F32)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("text-only Mistral"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `SailConfig::parameter_count` is the checkpoint's tensors (the tied head
/// stored once).
#[test]
fn parameter_count_is_the_checkpoints_tensors() {
    for kind in ["gqa-window", "mha-tied"] {
        let model = load(kind);
        let path = fixture().dir.join(kind).join("model.safetensors");
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        let stored: usize = tensors.values().map(|t| t.elem_count()).sum();
        assert_eq!(model.config().parameter_count(), stored, "{kind}");
    }
}
