//! Parity with transformers for Llama-3.2-Vision (`mllama`: the tiled
//! vision model, the projector, the Llama-3.1 decoder with cross-attention
//! layers), on tiny random-weight checkpoints made by
//! `tests/parity/make_mllama.py` with the .venv transformers
//! (`MllamaImageProcessorPil`, eager attention): 28-px tiles of 17 tokens
//! (padded to 24), images of 1, 2, 3 and the maximum 4 tiles, 3 local +
//! 2 gated global vision layers with two intermediate layers appended,
//! 5 text layers of which 2 cross-attend, RoPE llama3, GQA, randomised
//! gates and norms; in transformers 5.23's files (the hub's weight
//! names), the hub's config and processor files, and transformers 5's
//! module paths.
//!
//! Checked at float32: pixel values exactly, tile counts and aspect-ratio
//! ids as transformers gives them, ids identical (one BOS, the
//! template's), every hidden state (cross-attention layers included)
//! within 1e-4 + 1e-4 relative, the greedy ids identical and the hidden
//! states at the generated positions within the same tolerance; a batch of
//! mixed image sizes and tile counts equals one by one.

use std::sync::OnceLock;

use candle_core::{DType, Device};
use embed_server::models::mllama::{Mllama, MllamaInput};

mod chat;
mod common;

use chat::{check_batch_equals_one_by_one, check_chat_case};
use common::{Case, Fixture, excess, ids};

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| Fixture::make("make_mllama.py", "mllama_parity"))
}

fn load(name: &str) -> Mllama {
    Mllama::load(&fixture().dir.join(name), &Device::Cpu, DType::F32)
        .unwrap_or_else(|e| panic!("loading {name}: {e}"))
}

const IMAGES: [&str; 5] = ["frame", "wide", "tall", "strip", "tiny"];

/// One case: the processor's outputs exactly, then every state.
fn check_case(model: &Mllama, case: &Case) -> f32 {
    let f = fixture();
    let r = f.refs(&case.case);
    let name = &case.case;
    let input = model.process(&f.image(&case.image), &case.prompt).unwrap();
    let image = &input.image;
    assert_eq!(
        image.pixel_values.dims(),
        r["pixel_values"].dims(),
        "{name}: pixel_values shape"
    );
    let d = excess(&image.pixel_values, &r["pixel_values"], 0.0);
    assert!(d <= 0.0, "{name}: pixel values differ by {d}");
    assert_eq!(
        vec![image.aspect_ratio_id as u32],
        ids(&r["aspect_ratio_ids"]),
        "{name}: aspect_ratio_ids"
    );
    let tiles = ids(&r["aspect_ratio_mask"]);
    let valid = tiles.iter().filter(|&&m| m == 1).count();
    assert_eq!(image.num_tiles, valid, "{name}: tiles");
    assert_eq!(input.input_ids, ids(&r["input_ids"]), "{name}: input_ids");
    // The cross-attention mask: rows from the image token on see the tiles.
    let mask = r["cross_attention_mask"].to_vec2::<i64>().unwrap();
    for (q, row) in mask.iter().enumerate() {
        let want: Vec<i64> = (0..row.len())
            .map(|t| i64::from(q >= input.image_at && t < image.num_tiles))
            .collect();
        assert_eq!(row, &want, "{name}: cross_attention_mask row {q}");
    }
    check_chat_case(
        model,
        &input,
        &r,
        name,
        case.generated.then_some(f.cases.max_new_tokens),
    )
}

fn check_layout(layout: &str) {
    let f = fixture();
    let model = load(&format!("mllama{layout}"));
    let cases: Vec<&Case> = f
        .cases
        .cases
        .iter()
        .filter(|c| c.model == "mllama")
        .collect();
    assert_eq!(cases.len(), 2 * IMAGES.len(), "cases");
    let mut worst = 0f32;
    for case in cases {
        worst = worst.max(check_case(&model, case));
    }
    eprintln!("mllama{layout}: largest hidden-state difference {worst:e}");
}

#[test]
fn mllama_matches_transformers_in_every_layout() {
    check_layout("");
    check_layout("-hub");
    check_layout("-module");
}

/// The images give 1, 2, 3 and the maximum number of tiles.
#[test]
fn the_images_exercise_every_tile_count() {
    let f = fixture();
    let model = load("mllama");
    let mut counts: Vec<usize> = IMAGES
        .iter()
        .map(|i| model.processor().process(&f.image(i)).unwrap().num_tiles)
        .collect();
    counts.sort_unstable();
    counts.dedup();
    assert_eq!(counts, vec![1, 2, 3, 4]);
}

#[test]
fn a_batch_of_mixed_tile_counts_equals_one_by_one() {
    let f = fixture();
    let model = load("mllama");
    let items: Vec<MllamaInput> = [
        ("frame", "Focus on the robot arm."),
        ("tiny", "What is the robot doing?"),
        (
            "wide",
            "Do not describe background features. Focus on the robot arm and the drawer handle.",
        ),
        ("strip", "What?"),
    ]
    .iter()
    .map(|(image, prompt)| model.process(&f.image(image), prompt).unwrap())
    .collect();
    check_batch_equals_one_by_one(&model, &items, &[3, 5, 1, 4], 1e-5, "mllama");
}
