//! Parity with transformers for InstructBLIP (`instructblip`: the EVA/BLIP
//! tower, the Q-Former over learned queries and the instruction, the
//! language projection, Llama), on tiny random-weight checkpoints made by
//! `tests/parity/make_instructblip.py` with the .venv transformers
//! (`BlipImageProcessorPil`, eager attention): cross-attention every other
//! Q-Former layer with qkv biases, GQA and an untied head, in transformers
//! 5's files and the hub's; cross-attention in every layer without qkv
//! biases, an image size that is no multiple of the patch, BILINEAR, a tied
//! head with biases and an image token the processor adds. Images of five
//! sizes, all resized to the square; prompts with capitals, punctuation and
//! words the Q-Former's WordPiece vocabulary lacks.
//!
//! Checked at float32: pixel values exactly, both tokenizers' ids
//! identical, every decoder hidden state within 1e-4 + 1e-4 relative, the
//! greedy ids identical and the hidden states at the generated positions
//! within the same tolerance; a batch of mixed image sizes and instruction
//! lengths equals one by one.

use std::sync::OnceLock;

use candle_core::{DType, Device};
use embed_server::models::ChatVlm;
use embed_server::models::instructblip::{InstructBlip, InstructBlipInput};

mod chat;
mod common;

use chat::{check_batch_equals_one_by_one, check_chat_case};
use common::{Case, Fixture, excess, ids};

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| Fixture::make("make_instructblip.py", "instructblip_parity"))
}

fn load(name: &str) -> InstructBlip {
    InstructBlip::load(&fixture().dir.join(name), &Device::Cpu, DType::F32)
        .unwrap_or_else(|e| panic!("loading {name}: {e}"))
}

const IMAGES: [&str; 5] = ["frame", "small", "wide", "tall", "big"];

/// One case through `model`: the processor's outputs exactly, then every
/// hidden state (and the answer) against the references. Returns the
/// largest hidden-state difference.
fn check_case(model: &InstructBlip, case: &Case) -> f32 {
    let f = fixture();
    let r = f.refs(&case.case);
    let name = &case.case;
    let input = model.process(&f.image(&case.image), &case.prompt).unwrap();
    assert_eq!(
        input.pixel_values.dims(),
        r["pixel_values"].dims(),
        "{name}: pixel_values shape"
    );
    let d = excess(&input.pixel_values, &r["pixel_values"], 0.0);
    assert!(d <= 0.0, "{name}: pixel values differ by {d}");
    assert_eq!(
        input.qformer_input_ids,
        ids(&r["qformer_input_ids"]),
        "{name}: qformer_input_ids"
    );
    assert_eq!(input.input_ids, ids(&r["input_ids"]), "{name}: input_ids");
    check_chat_case(
        model,
        &input,
        &r,
        name,
        case.generated.then_some(f.cases.max_new_tokens),
    )
}

/// Every case of `kind`'s checkpoint in each of its file layouts.
fn check_layouts(kind: &str, layouts: &[&str]) {
    let f = fixture();
    for layout in layouts {
        let model = load(&format!("{kind}{layout}"));
        let cases: Vec<&Case> = f.cases.cases.iter().filter(|c| c.model == kind).collect();
        assert_eq!(cases.len(), 2 * IMAGES.len(), "{kind}: cases");
        let mut worst = 0f32;
        for case in cases {
            worst = worst.max(check_case(&model, case));
        }
        eprintln!("{kind}{layout}: largest hidden-state difference {worst:e}");
    }
}

#[test]
fn instructblip_matches_transformers_in_both_layouts() {
    check_layouts("instructblip", &["", "-hub"]);
}

#[test]
fn cross_attention_in_every_layer_without_qkv_bias_matches_transformers() {
    check_layouts("instructblip-f1", &[""]);
}

#[test]
fn the_image_tokens_come_before_the_bos_and_the_instruction_reaches_both_tokenizers() {
    let f = fixture();
    for kind in ["instructblip", "instructblip-f1"] {
        let model = load(kind);
        let c = model.config();
        let input = model.process(&f.image("wide"), "Hi").unwrap();
        let n = c.num_query_tokens;
        assert!(input.input_ids[..n].iter().all(|&i| i == c.image_token_id));
        assert!(!input.input_ids[n..].contains(&c.image_token_id));
        let longer = model
            .process(&f.image("wide"), "Hi, what is the robot doing?")
            .unwrap();
        assert!(longer.qformer_input_ids.len() > input.qformer_input_ids.len());
        assert_eq!(
            longer.pixel_values.dims(),
            [1, 3, c.vision.image_size, c.vision.image_size]
        );
    }
}

#[test]
fn mixed_image_sizes_in_a_batch_equal_one_by_one() {
    for kind in ["instructblip", "instructblip-f1"] {
        let model = load(kind);
        let f = fixture();
        let items: Vec<InstructBlipInput> = [
            ("big", "What is the robot doing?"),
            ("small", "Hi"),
            ("tall", "Focus on the robot arm and the drawer handle."),
            ("wide", "Hi"),
        ]
        .iter()
        .map(|(img, p)| model.process(&f.image(img), p).unwrap())
        .collect();
        check_batch_equals_one_by_one(&model, &items, &[3, 5, 4, 2], 0.0, kind);
    }
}

#[test]
fn prompts_holding_the_image_token_are_refused() {
    for kind in ["instructblip", "instructblip-f1"] {
        let model = load(kind);
        assert!(
            model.markers().check("look <image> here").is_err(),
            "{kind}: <image> is not reserved"
        );
        assert!(model.markers().check("look [SEP] here").is_ok());
    }
}

#[test]
fn a_processor_that_disagrees_with_the_model_is_refused() {
    let f = fixture();
    let dir = std::env::temp_dir().join(format!("instructblip-bad-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    copy_dir(&f.dir.join("instructblip-hub"), &dir);
    let path = dir.join("processor_config.json");
    let mut processor: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    processor["num_query_tokens"] = 7.into();
    std::fs::write(&path, processor.to_string()).unwrap();
    let err = InstructBlip::load(&dir, &Device::Cpu, DType::F32)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("7 image tokens"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}
