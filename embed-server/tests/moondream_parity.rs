//! Parity with Moondream's own PyTorch code (github.com/vikhyat/moondream
//! at 44146f1, the hub's 2025-06-21 `vikhyatk/moondream2`) on the golden
//! fixtures in `$PROMPTLAM_MOONDREAM_FIXTURES` (default
//! `<repo>/.deps/fixtures/moondream`, which `make setup` unpacks from
//! `tests/fixtures/moondream.tar.xz`; see its README): a tiny random
//! `HfMoondream` checkpoint made and run by `tests/parity/make_moondream.py`
//! on CPU in `f32`.
//!
//! Checked: the overlapping crops of a one-crop, a 2x4 and a 4x2 image
//! exactly (bytes and tiling) and their normalisation exactly; the prompt's
//! ids identical; every hidden state (BOS + image + prompt) within 1e-4 +
//! 1e-4 relative; the greedy ids identical and the hidden states at the
//! generated positions within the same tolerance; a batch of the three
//! image sizes equal to each item alone.

use std::collections::HashMap;
use std::sync::OnceLock;

use candle_core::{DType, Device, Tensor};
use embed_server::models::ChatVlm;
use embed_server::models::moondream::{Moondream, MoondreamInput, normalise};

mod chat;
mod common;

use chat::{check_batch_equals_one_by_one, check_chat_case};
use common::{Fixture, excess, ids};

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| Fixture::golden("moondream"))
}

fn model() -> &'static Moondream {
    static MODEL: OnceLock<Moondream> = OnceLock::new();
    MODEL.get_or_init(|| {
        Moondream::load(&fixture().dir.join("moondream"), &Device::Cpu, DType::F32)
            .unwrap_or_else(|e| panic!("loading the fixture: {e}"))
    })
}

const IMAGES: [&str; 3] = ["frame", "wide", "tall"];

#[test]
fn crops_and_their_normalisation_match_the_code_exactly() {
    let f = fixture();
    let lut = &f.refs("normalise")["normalised"];
    let lut: Vec<f32> = lut.to_vec1().unwrap();
    for (b, want) in lut.iter().enumerate() {
        assert_eq!(normalise(b as u8).to_bits(), want.to_bits(), "byte {b}");
    }
    let mut tilings = Vec::new();
    for name in IMAGES {
        let r = f.refs(&format!("crops__{name}"));
        let image = f.image(name);
        let (crops, tiling) = model().processor().crop_images(&image.to_rgb8()).unwrap();
        let want_tiling: Vec<i64> = r["tiling"].to_vec1().unwrap();
        assert_eq!(
            [tiling.0 as i64, tiling.1 as i64],
            want_tiling[..],
            "{name}: tiling"
        );
        let want: Vec<u8> = r["crops"].flatten_all().unwrap().to_vec1().unwrap();
        let ours: Vec<u8> = crops
            .iter()
            .flat_map(|c| c.as_raw().iter().copied())
            .collect();
        assert_eq!(ours.len(), want.len(), "{name}: crops");
        let differ = ours.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(differ, 0, "{name}: {differ} crop bytes differ");
        // The pixel values are the crops, channels first, normalised.
        let input = model().process(&image, "Hi").unwrap();
        let (n, s) = (crops.len(), crops[0].width() as usize);
        let expected: Vec<f32> = (0..n)
            .flat_map(|k| (0..3).flat_map(move |c| (0..s * s).map(move |p| (k, c, p))))
            .map(|(k, c, p)| lut[crops[k].as_raw()[p * 3 + c] as usize])
            .collect();
        let expected = Tensor::from_vec(expected, (n, 3, s, s), &Device::Cpu).unwrap();
        let d = excess(&input.crops.pixel_values, &expected, 0.0);
        assert!(d <= 0.0, "{name}: pixel values differ by {d}");
        tilings.push(tiling);
    }
    assert_eq!(tilings, vec![(1, 1), (2, 4), (4, 2)]);
}

/// A case's references with the image's prefix states in front.
fn references(case: &common::Case) -> HashMap<String, Tensor> {
    let f = fixture();
    let mut r = f.refs(&case.case);
    let prefix = f.refs(&format!("prefix__{}", case.image));
    for i in 0..model().num_hidden_states() {
        let key = format!("hidden_states.{i}");
        let whole = Tensor::cat(&[&prefix[&key], &r[&key]], 0).unwrap();
        r.insert(key, whole);
    }
    r
}

#[test]
fn every_hidden_state_and_greedy_answer_match_the_code() {
    let f = fixture();
    let mut worst = 0f32;
    assert_eq!(f.cases.cases.len(), 6);
    for case in &f.cases.cases {
        let r = references(case);
        let input = model()
            .process(&f.image(&case.image), &case.prompt)
            .unwrap();
        assert_eq!(
            input.input_ids,
            ids(&r["input_ids"]),
            "{}: input_ids",
            case.case
        );
        let d = check_chat_case(
            model(),
            &input,
            &r,
            &case.case,
            case.generated.then_some(f.cases.max_new_tokens),
        );
        worst = worst.max(d);
    }
    eprintln!("moondream: largest hidden-state difference {worst:e}");
}

#[test]
fn mixed_image_sizes_in_a_batch_equal_one_by_one() {
    let f = fixture();
    let prompts = ["What is the robot doing?", "Focus on the robot arm."];
    let items: Vec<MoondreamInput> = IMAGES
        .iter()
        .enumerate()
        .map(|(i, name)| model().process(&f.image(name), prompts[i % 2]).unwrap())
        .collect();
    check_batch_equals_one_by_one(model(), &items, &[3, 5, 4], 1e-5, "moondream");
}
