//! Our resize against Pillow's `Image.resize` at random sizes: the golden
//! outputs of `tests/parity/make_pillow_resize_golden.py` (Pillow 13, the
//! version pinned in `scripts/requirements-reference.txt`) for 270 seeded
//! cases, every filter an HF processor can name (NEAREST, BOX, BILINEAR,
//! HAMMING, BICUBIC, LANCZOS), both axes up or down, non-integer and integer
//! scales, extreme ratios, plus the real shortest-edge resizes (250x140 ->
//! 457x256 for DINOv2, 640x480 -> 298x224 for CLIP).
//!
//! Tolerance: none. Pillow's output is `u8`, so the comparison is of the
//! bytes (through their FNV-1a hash, which the fixture stores instead of the
//! images; the inputs are splitmix64 noise that both sides generate from the
//! case's seed). Every case is also cropped through `resize_window`'s public
//! face, `ImageProcessor::preprocess` with a center crop, which must give the
//! same bytes as cropping the whole resize.

use std::path::{Path, PathBuf};
use std::process::Command;

use embed_server::preprocess::{self, Filter, ImageProcessor, ProcessorKind};
use image::{DynamicImage, RgbImage};
use serde::Deserialize;

const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

#[derive(Debug, Deserialize, PartialEq)]
struct Case {
    filter: String,
    seed: u64,
    in_w: u32,
    in_h: u32,
    out_w: u32,
    out_h: u32,
    input_fnv1a: String,
    output_fnv1a: String,
}

#[derive(Debug, Deserialize, PartialEq)]
struct Fixture {
    pillow: String,
    cases: Vec<Case>,
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn fixture_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pillow_resize.json")
}

fn load(path: &Path) -> Fixture {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// splitmix64's top byte at states `seed + golden`, `seed + 2 golden`, ...
fn noise(seed: u64, n: usize) -> Vec<u8> {
    (1..=n as u64)
        .map(|i| {
            let mut z = seed.wrapping_add(i.wrapping_mul(GOLDEN));
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 56) as u8
        })
        .collect()
}

fn fnv1a(bytes: &[u8]) -> String {
    let h = bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    });
    format!("{h:016x}")
}

fn filter(name: &str) -> (Filter, u8) {
    match name {
        "nearest" => (Filter::Nearest, 0),
        "lanczos" => (Filter::Lanczos, 1),
        "bilinear" => (Filter::Bilinear, 2),
        "bicubic" => (Filter::Bicubic, 3),
        "box" => (Filter::Box, 4),
        "hamming" => (Filter::Hamming, 5),
        other => panic!("unknown filter {other} in the fixture"),
    }
}

fn input(case: &Case) -> RgbImage {
    let pixels = noise(case.seed, (case.in_w * case.in_h * 3) as usize);
    RgbImage::from_raw(case.in_w, case.in_h, pixels).expect("w*h*3 bytes")
}

#[test]
fn resize_equals_pillow_at_random_sizes() {
    let fixture = load(&fixture_path());
    assert!(fixture.cases.len() >= 200, "{} cases", fixture.cases.len());
    let mut failed = Vec::new();
    for (k, case) in fixture.cases.iter().enumerate() {
        let image = input(case);
        assert_eq!(
            fnv1a(image.as_raw()),
            case.input_fnv1a,
            "case {k}: the input noise differs from the generator's"
        );
        let (f, _) = filter(&case.filter);
        let out = preprocess::resize(&image, case.out_w, case.out_h, f).unwrap();
        if fnv1a(out.as_raw()) != case.output_fnv1a {
            failed.push(format!(
                "case {k}: {} {}x{} -> {}x{}",
                case.filter, case.in_w, case.in_h, case.out_w, case.out_h
            ));
        }
    }
    assert!(
        failed.is_empty(),
        "{} of {} resizes differ from Pillow {}:\n{}",
        failed.len(),
        fixture.cases.len(),
        fixture.pillow,
        failed.join("\n")
    );
}

/// The processors compute only the crop of the resize; it must be the same
/// bytes as the crop of the whole (checked on every case, off-center crops
/// included through odd size differences).
#[test]
fn cropped_preprocessing_equals_the_whole_resize_cropped() {
    let fixture = load(&fixture_path());
    for (k, case) in fixture.cases.iter().enumerate() {
        let image = input(case);
        let (f, code) = filter(&case.filter);
        let whole = preprocess::resize(&image, case.out_w, case.out_h, f).unwrap();
        let (crop_w, crop_h) = (case.out_w.div_ceil(2), case.out_h * 2 / 3 + 1);
        let config = format!(
            r#"{{"image_processor_type": "CLIPImageProcessor", "size": {{"height": {}, "width": {}}},
                "resample": {code}, "crop_size": {{"height": {crop_h}, "width": {crop_w}}},
                "do_rescale": false, "do_normalize": false}}"#,
            case.out_h, case.out_w
        );
        let processor = ImageProcessor::from_json(&config, ProcessorKind::Clip).unwrap();
        let got = processor
            .preprocess(&DynamicImage::ImageRgb8(image))
            .unwrap();
        let got = got.permute((1, 2, 0)).unwrap().flatten_all().unwrap();
        let got: Vec<u8> = got
            .to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(|v| v as u8)
            .collect();
        // transformers' center crop: the top-left corner at floor((size - crop) / 2).
        let (top, left) = ((case.out_h - crop_h) / 2, (case.out_w - crop_w) / 2);
        let whole = &whole;
        let want: Vec<u8> = (top..top + crop_h)
            .flat_map(|y| (left..left + crop_w).flat_map(move |x| whole.get_pixel(x, y).0))
            .collect();
        assert_eq!(got, want, "case {k}: {case:?}");
    }
}

/// The committed fixture is what the generator writes with the pinned Pillow
/// (so a Pillow upgrade that changes its resampling fails here, not in the
/// field).
#[test]
fn fixture_is_what_pillow_writes_today() {
    let python = root().join(".venv/bin/python");
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("pillow_resize.json");
    let status = Command::new(&python)
        .arg(root().join("tests/parity/make_pillow_resize_golden.py"))
        .arg(&out)
        .status()
        .unwrap_or_else(|e| panic!("running {}: {e} (run scripts/setup.sh)", python.display()));
    assert!(status.success(), "make_pillow_resize_golden.py failed");
    assert_eq!(
        load(&out),
        load(&fixture_path()),
        "regenerate embed-server/tests/data/pillow_resize.json"
    );
}
