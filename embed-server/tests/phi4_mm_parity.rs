//! Parity with transformers for Phi-4-multimodal: a tiny random-weight
//! native `phi4_multimodal` with its vision LoRA (and a speech LoRA that
//! must not be applied), and the same weights in the hub's main-branch
//! layout, made by `tests/parity/make_phi4_mm.py` (eager attention,
//! torchvision image processor). The decoder has GQA, partial rotary,
//! LongRoPE with distinct short and long factors (one-crop prompts below
//! the switch, multi-crop ones above) and a sliding window.
//!
//! Checked at float32: the crops' pixel values exactly, the global view
//! (PyTorch's bicubic resize, summed in another order) within 1e-5, crop
//! masks, `image_sizes` and ids identical, every decoder hidden state within
//! 1e-4 + 1e-4 relative, greedy ids identical and the hidden states at the
//! generated positions within the same tolerance, in both layouts; a batch
//! of mixed image sizes equals one by one within 1e-5 + 1e-5 relative
//! (answers too: the batch's larger matmuls sum in another order).

use std::sync::OnceLock;

use candle_core::{DType, Device, IndexOp, Tensor};
use embed_server::models::phi4_mm::{Phi4Mm, Phi4MmInput};
use embed_server::models::{Answer, ChatVlm, EmbedModel, ModelError, Taps};

mod chat;
mod common;

use chat::{check_batch_equals_one_by_one, check_chat_case};
use common::{BATCH_TOL, Case, Fixture, excess, ids};

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| Fixture::make("make_phi4_mm.py", "phi4_mm_parity"))
}

fn load(layout: &str) -> Phi4Mm {
    Phi4Mm::load(&fixture().dir.join(layout), &Device::Cpu, DType::F32)
        .unwrap_or_else(|e| panic!("loading {layout}: {e}"))
}

fn check_processor(input: &Phi4MmInput, r: &std::collections::HashMap<String, Tensor>, name: &str) {
    let pixels = &input.image.pixel_values;
    assert_eq!(
        pixels.dims(),
        r["image_pixel_values"].dims(),
        "{name}: crops"
    );
    let crops = pixels.dim(0).unwrap();
    let d = excess(
        &pixels.narrow(0, 1, crops - 1).unwrap(),
        &r["image_pixel_values"].narrow(0, 1, crops - 1).unwrap(),
        0.0,
    );
    assert!(d <= 0.0, "{name}: crop pixels differ by {d}");
    let d = excess(
        &pixels.i(0).unwrap(),
        &r["image_pixel_values"].i(0).unwrap(),
        0.0,
    );
    assert!(d <= 1e-5, "{name}: global view off by {d}");
    let mask = input.image.attention_mask.to_dtype(DType::F32).unwrap();
    assert_eq!(
        excess(&mask, &r["image_attention_mask"], 0.0),
        0.0,
        "{name}: crop masks"
    );
    let size = ids(&r["image_sizes"]);
    assert_eq!(
        (size[0] as usize, size[1] as usize),
        input.image.size,
        "{name}: image_sizes"
    );
    assert_eq!(input.input_ids, ids(&r["input_ids"]), "{name}: input_ids");
}

fn check_case(model: &Phi4Mm, case: &Case, max_new_tokens: usize) {
    let r = fixture().refs(&case.case);
    let name = &case.case;
    let input = model
        .process(&fixture().image(&case.image), &case.prompt)
        .unwrap();
    check_processor(&input, &r, name);
    check_chat_case(
        model,
        &input,
        &r,
        name,
        case.generated.then_some(max_new_tokens),
    );
}

#[test]
fn every_case_matches_transformers_in_both_layouts() {
    let f = fixture();
    assert!(f.cases.cases.len() >= 7);
    for layout in ["native", "hub"] {
        let model = load(layout);
        let lora = model
            .info()
            .lora
            .as_ref()
            .expect("the vision LoRA is merged");
        // 3 layers x (qkv, o, gate_up, down).
        assert_eq!(lora.merged_modules, 12, "{layout}");
        assert_eq!(
            lora.r, 4,
            "{layout}: the vision adapter, not the speech one"
        );
        // Every case is the native model's; the hub layout holds its weights.
        for case in f.cases.cases.iter().filter(|c| c.model == "native") {
            check_case(&model, case, f.cases.max_new_tokens);
        }
    }
}

#[test]
fn the_vision_lora_changes_the_decoder() {
    let f = fixture();
    // The native checkpoint without its adapter folder.
    let bare = f.dir.join("native-bare");
    std::fs::create_dir_all(&bare).unwrap();
    for entry in std::fs::read_dir(f.dir.join("native")).unwrap() {
        let entry = entry.unwrap();
        if entry.file_type().unwrap().is_file() {
            std::fs::copy(entry.path(), bare.join(entry.file_name())).unwrap();
        }
    }
    let without = Phi4Mm::load(&bare, &Device::Cpu, DType::F32).unwrap();
    // The hub layout without its adapter folder is refused, not served bare.
    let hub_bare = f.dir.join("hub-bare");
    std::fs::create_dir_all(&hub_bare).unwrap();
    for entry in std::fs::read_dir(f.dir.join("hub")).unwrap() {
        let entry = entry.unwrap();
        if entry.file_type().unwrap().is_file() {
            std::fs::copy(entry.path(), hub_bare.join(entry.file_name())).unwrap();
        }
    }
    let err = Phi4Mm::load(&hub_bare, &Device::Cpu, DType::F32)
        .err()
        .expect("a hub checkpoint without vision-lora/ is refused")
        .to_string();
    assert!(err.contains("vision-lora"), "{err}");
    assert!(without.info().lora.is_none());
    let with = load("native");
    let input = with.process(&f.image("frame"), "Hi").unwrap();
    let taps = Taps::new([2]);
    let a = with.tapped_hidden_states(&[&input], &taps).unwrap();
    let b = without.tapped_hidden_states(&[&input], &taps).unwrap();
    assert!(excess(&a.layers[0], &b.layers[0], 0.0) > 1e-3);
}

#[test]
fn mixed_image_sizes_in_a_batch_equal_one_by_one() {
    let model = load("native");
    let items: Vec<Phi4MmInput> = [
        ("grid", "What is the robot doing?"),
        ("frame", "Hi"),
        ("wide", "Focus on the robot arm."),
        ("strip", "What is the robot doing?"),
    ]
    .iter()
    .map(|(img, p)| model.process(&fixture().image(img), p).unwrap())
    .collect();
    // Answers on both sides of the LongRoPE switch.
    check_batch_equals_one_by_one(&model, &items, &[3, 5, 4, 2], BATCH_TOL, "phi4mm");
}

#[test]
fn answers_that_would_cross_the_longrope_switch_are_refused() {
    let model = load("native");
    let input = model.process(&fixture().image("frame"), "Hi").unwrap();
    assert!(input.seq_len() < 1024);
    let keep_going = || true;
    let answer = Answer {
        input: &input,
        max_new_tokens: 1024 - input.seq_len() + 1,
        keep_going: &keep_going,
    };
    let got = model
        .generate_batch(&[answer], &Taps::new([1]))
        .unwrap()
        .pop()
        .unwrap();
    match got {
        Err(ModelError::InvalidInput(m)) => assert!(m.contains("LongRoPE"), "{m}"),
        other => panic!("expected a refusal, got {:?}", other.map(|g| g.token_ids)),
    }
}
