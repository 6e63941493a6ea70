//! Parity with transformers: tiny random-weight CLIP, SigLIP and DINOv2
//! models made by `tests/parity/make_tiny_models.py`, run by
//! `tests/parity/hidden_states_reference.py` with transformers (PIL image
//! processors, eager attention, `output_hidden_states=True`), and by us.
//!
//! Checked at float32: pixel values, every vision hidden state and, for the
//! text towers, token ids, masks and every text hidden state, within 1e-4;
//! Pillow's resampling byte for byte; and a batch of three equal to three
//! single runs. The images are non-square PNGs (RGB, RGBA, gray) and a JPEG.
//!
//! Needs the project venv (`.venv`, made by `scripts/setup.sh`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use candle_core::{DType, Device, IndexOp, Tensor};
use embed_server::models::clip::Clip;
use embed_server::models::dinov2::Dinov2;
use embed_server::models::siglip::Siglip;
use embed_server::models::towers::{Model, Towers};
use embed_server::models::{
    self, EmbedModel, ModelError, ModelInfo, Taps, TextBatch, TextPadding, Tower,
};
use embed_server::preprocess::{self, Filter};
use image::{DynamicImage, GrayImage, ImageFormat, Rgb, RgbImage, Rgba, RgbaImage};

const TOL: f32 = 1e-4;
/// Batched and single runs take the same code path; only the matmul blocking
/// can differ.
const BATCH_TOL: f32 = 1e-5;

const PROMPTS: &[&str] = &[
    "Focus on the robot arm and the drawer handle.",
    "Hi",
    "Do not describe background features. Focus on the robot arm and the DOOR handle, — très bien!",
];

const FILTERS: &[(&str, Filter)] = &[
    ("bicubic", Filter::Bicubic),
    ("bilinear", Filter::Bilinear),
    ("lanczos", Filter::Lanczos),
    ("box", Filter::Box),
    ("hamming", Filter::Hamming),
];

/// (width, height): down, up, mixed, one axis only.
const SIZES: &[(u32, u32)] = &[(13, 7), (71, 45), (20, 61), (45, 16)];

struct Fixture {
    models: PathBuf,
    refs: PathBuf,
    /// The model inputs, decoded by us.
    images: Vec<DynamicImage>,
    /// The JPEG, decoded by us.
    jpeg: DynamicImage,
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn run_python(args: &[&Path]) {
    let python = root().join(".venv/bin/python");
    let out = Command::new(&python)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("running {}: {e} (run scripts/setup.sh)", python.display()));
    assert!(
        out.status.success(),
        "{:?} failed:\n{}",
        args,
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Test images, all non-square, with detail at several scales: the PNGs the
/// models see, and a JPEG. JPEG decoders differ (Pillow's libjpeg-turbo and
/// the `image` crate's zune-jpeg round the IDCT and chroma upsampling
/// differently), so the models see our decoding of the JPEG, saved as PNG,
/// and the decoders are compared on their own.
struct Images {
    model_inputs: Vec<PathBuf>,
    jpeg: PathBuf,
}

fn write_images(dir: &Path) -> Images {
    std::fs::create_dir_all(dir).unwrap();
    let wave = |x: u32, y: u32, fx: f32, fy: f32| {
        (127.5 + 127.5 * ((x as f32 * fx).sin() * (y as f32 * fy).cos())) as u8
    };
    let rgb = RgbImage::from_fn(45, 31, |x, y| {
        Rgb([
            (x * 255 / 44) as u8,
            wave(x, y, 0.9, 0.4),
            ((x * y * 7) % 256) as u8,
        ])
    });
    let rgba = RgbaImage::from_fn(23, 50, |x, y| {
        let alpha = match (x, y) {
            (0, _) => 0,
            (_, 0) => 255,
            _ => ((x * 37 + y * 11) % 256) as u8,
        };
        Rgba([
            wave(x, y, 0.3, 1.7),
            (y * 5) as u8,
            255 - (x * 11) as u8,
            alpha,
        ])
    });
    let gray = GrayImage::from_fn(33, 20, |x, y| image::Luma([wave(x, y, 2.1, 0.6)]));
    let photo = RgbImage::from_fn(37, 29, |x, y| {
        Rgb([
            wave(x, y, 0.2, 0.3),
            wave(y, x, 0.5, 0.1),
            ((x + 2 * y) * 4) as u8,
        ])
    });
    let model_inputs = vec![
        dir.join("wide_rgb.png"),
        dir.join("tall_rgba.png"),
        dir.join("gray.png"),
        dir.join("photo_decoded.png"),
    ];
    let jpeg = dir.join("photo.jpg");
    rgb.save_with_format(&model_inputs[0], ImageFormat::Png)
        .unwrap();
    rgba.save_with_format(&model_inputs[1], ImageFormat::Png)
        .unwrap();
    gray.save_with_format(&model_inputs[2], ImageFormat::Png)
        .unwrap();
    photo.save_with_format(&jpeg, ImageFormat::Jpeg).unwrap();
    image::open(&jpeg)
        .unwrap()
        .save_with_format(&model_inputs[3], ImageFormat::Png)
        .unwrap();
    Images { model_inputs, jpeg }
}

const MODELS: &[&str] = &[
    "clip",
    "clip_vision",
    "siglip",
    "siglip_vision",
    "dinov2",
    "dinov2_swiglu",
];

/// Builds the models, images and references once per test binary.
fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("model_parity");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let models = dir.join("models");
        let refs = dir.join("refs");
        run_python(&[&root().join("tests/parity/make_tiny_models.py"), &models]);
        let images = write_images(&dir.join("images"));
        let spec = serde_json::json!({
            "models": MODELS.iter().map(|m| serde_json::json!({"name": m, "dir": models.join(m)})).collect::<Vec<_>>(),
            "images": images.model_inputs,
            "prompts": PROMPTS,
            "resize": {
                "sizes": SIZES.iter().map(|&(w, h)| [w, h]).collect::<Vec<_>>(),
                "filters": FILTERS.iter().map(|(n, _)| *n).collect::<Vec<_>>(),
            },
            "decode": [images.jpeg],
        });
        let spec_path = dir.join("spec.json");
        std::fs::write(&spec_path, serde_json::to_string_pretty(&spec).unwrap()).unwrap();
        run_python(&[&root().join("tests/parity/hidden_states_reference.py"), &spec_path, &refs]);
        Fixture {
            models,
            refs,
            images: images.model_inputs.iter().map(|p| image::open(p).unwrap()).collect(),
            jpeg: image::open(&images.jpeg).unwrap(),
        }
    })
}

fn reference(name: &str) -> HashMap<String, Tensor> {
    let path = fixture().refs.join(format!("{name}.safetensors"));
    candle_core::safetensors::load(&path, &Device::Cpu).unwrap()
}

fn max_abs_diff(got: &Tensor, want: &Tensor, what: &str) -> f32 {
    assert_eq!(got.dims(), want.dims(), "{what}: shapes differ");
    let got = got.to_dtype(DType::F32).unwrap();
    let want = want.to_dtype(DType::F32).unwrap();
    (got - want)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn assert_close(got: &Tensor, want: &Tensor, tol: f32, what: &str) -> f32 {
    let diff = max_abs_diff(got, want, what);
    assert!(diff <= tol, "{what}: max abs diff {diff:e} > {tol:e}");
    diff
}

/// The image-encoder adapter's tower hooks, boxed so that one test covers
/// every family.
trait Encoder {
    fn info(&self) -> &ModelInfo;
    fn preprocess(&self, image: &DynamicImage) -> models::Result<Tensor>;
    fn vision_hidden_states(&self, pixels: &Tensor) -> models::Result<Vec<Tensor>>;
    fn tokenize(&self, prompts: &[&str]) -> models::Result<TextBatch>;
    fn text_hidden_states(&self, ids: &Tensor, mask: &Tensor) -> models::Result<Vec<Tensor>>;
    /// The served path: `prepare` + `forward` with `taps`.
    fn served(&self, image: &DynamicImage, taps: &Taps) -> models::Result<Vec<Tensor>>;
}

impl<T: Towers> Encoder for Model<T> {
    fn info(&self) -> &ModelInfo {
        EmbedModel::info(self)
    }
    fn preprocess(&self, image: &DynamicImage) -> models::Result<Tensor> {
        Model::preprocess(self, image)
    }
    fn vision_hidden_states(&self, pixels: &Tensor) -> models::Result<Vec<Tensor>> {
        Model::vision_hidden_states(self, pixels)
    }
    fn tokenize(&self, prompts: &[&str]) -> models::Result<TextBatch> {
        Model::tokenize(self, prompts)
    }
    fn text_hidden_states(&self, ids: &Tensor, mask: &Tensor) -> models::Result<Vec<Tensor>> {
        Model::text_hidden_states(self, ids, mask)
    }
    fn served(&self, image: &DynamicImage, taps: &Taps) -> models::Result<Vec<Tensor>> {
        let item = self.prepare(Some(image), None)?;
        assert_eq!(item.tower, Tower::Vision);
        Ok(self.forward(item.tower, &[&item.input], taps)?.layers)
    }
}

fn load_as(name: &str, dtype: DType) -> Box<dyn Encoder> {
    let dir = fixture().models.join(name);
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let device = Device::Cpu;
    let model_type = config["model_type"].as_str().unwrap_or_default();
    // The registry takes the same path.
    let served = embed_server::registry::load(&dir, None, &device, dtype)
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(served.info().model_type, model_type);
    let loaded: models::Result<Box<dyn Encoder>> = match model_type {
        "clip" | "clip_vision_model" => {
            Clip::load(&dir, &config, &device, dtype).map(|m| Box::new(m) as _)
        }
        "siglip" | "siglip_vision_model" => {
            Siglip::load(&dir, &config, &device, dtype).map(|m| Box::new(m) as _)
        }
        "dinov2" => Dinov2::load(&dir, &config, &device, dtype).map(|m| Box::new(m) as _),
        other => panic!("{name}: not an image encoder: {other}"),
    };
    loaded.unwrap_or_else(|e| panic!("loading {name}: {e}"))
}

fn load(name: &str) -> Box<dyn Encoder> {
    load_as(name, DType::F32)
}

/// Pixel values and every vision hidden state against transformers, and a
/// batch of three against three singles. Returns the largest differences.
fn check_vision(name: &str, model: &dyn Encoder, refs: &HashMap<String, Tensor>) {
    let info = model.info();
    let images = &fixture().images;
    let pixels: Vec<Tensor> = images
        .iter()
        .map(|im| model.preprocess(im).unwrap())
        .collect();
    for p in &pixels {
        assert_eq!(
            p.dims(),
            &[3, info.image_size.height, info.image_size.width]
        );
    }
    let batch = Tensor::stack(&pixels, 0).unwrap();
    let px_diff = assert_close(
        &batch,
        &refs["pixel_values"],
        TOL,
        &format!("{name} pixel_values"),
    );

    let states = model.vision_hidden_states(&batch).unwrap();
    assert_eq!(
        states.len(),
        info.num_hidden_states,
        "{name}: number of hidden states"
    );
    let mut worst = 0f32;
    for (i, s) in states.iter().enumerate() {
        assert_eq!(
            s.dims(),
            &[images.len(), info.num_image_tokens, info.hidden_size]
        );
        let want = &refs[&format!("vision.hidden_states.{i}")];
        worst = worst.max(assert_close(
            s,
            want,
            TOL,
            &format!("{name} vision hidden_states[{i}]"),
        ));
    }

    let three = Tensor::stack(&pixels[..3], 0).unwrap();
    let batched = model.vision_hidden_states(&three).unwrap();
    let mut batch_worst = 0f32;
    for (k, p) in pixels[..3].iter().enumerate() {
        let single = model
            .vision_hidden_states(&p.unsqueeze(0).unwrap())
            .unwrap();
        for (i, (b, s)) in batched.iter().zip(&single).enumerate() {
            let d = assert_close(
                &b.i(k..k + 1).unwrap(),
                s,
                BATCH_TOL,
                &format!("{name} vision batch vs single, image {k}, state {i}"),
            );
            batch_worst = batch_worst.max(d);
        }
    }
    // The served path with taps keeps exactly the tapped entries, equal to
    // the whole tuple's.
    let n = states.len();
    let alone = model
        .vision_hidden_states(&pixels[0].unsqueeze(0).unwrap())
        .unwrap();
    for taps in [vec![n - 1], vec![0, n - 2], vec![1, n - 1]] {
        let got = model.served(&images[0], &Taps::new(taps.clone())).unwrap();
        assert_eq!(got.len(), taps.len(), "{name} {taps:?}");
        for (t, g) in taps.iter().zip(&got) {
            let d = assert_close(
                g,
                &alone[*t],
                BATCH_TOL,
                &format!("{name} tapped state {t} of {taps:?}"),
            );
            assert_eq!(d, 0.0, "{name}: a tapped state is the same computation");
        }
    }
    eprintln!(
        "{name:14} vision: pixel_values {px_diff:.2e}, hidden states (max over {} layers) {worst:.2e}, batch-vs-single {batch_worst:.2e}",
        states.len()
    );
}

/// Token ids, masks and every text hidden state against transformers, and
/// a batch of three prompts against three singles (on the real tokens).
fn check_text(name: &str, model: &dyn Encoder, refs: &HashMap<String, Tensor>) {
    let info = model.info();
    let text = info.text.as_ref().expect("text tower info");
    let batch = model.tokenize(PROMPTS).unwrap();
    let ids = batch.input_ids.to_dtype(DType::I64).unwrap();
    let mask = batch.attention_mask.to_dtype(DType::I64).unwrap();
    assert_eq!(
        ids.to_vec2::<i64>().unwrap(),
        refs["text.input_ids"].to_vec2::<i64>().unwrap(),
        "{name} input_ids"
    );
    assert_eq!(
        mask.to_vec2::<i64>().unwrap(),
        refs["text.attention_mask"].to_vec2::<i64>().unwrap(),
        "{name} attention_mask"
    );
    // The long prompt is truncated to the text tower's length, EOS kept.
    assert_eq!(batch.lengths[2], text.max_length, "{name}: truncation");

    let states = model
        .text_hidden_states(&batch.input_ids, &batch.attention_mask)
        .unwrap();
    assert_eq!(
        states.len(),
        text.num_hidden_states,
        "{name}: number of text hidden states"
    );
    let mut worst = 0f32;
    for (i, s) in states.iter().enumerate() {
        let want = &refs[&format!("text.hidden_states.{i}")];
        worst = worst.max(assert_close(
            s,
            want,
            TOL,
            &format!("{name} text hidden_states[{i}]"),
        ));
    }

    let mut batch_worst = 0f32;
    for (k, prompt) in PROMPTS.iter().enumerate() {
        let one = model.tokenize(&[prompt]).unwrap();
        let n = batch.lengths[k];
        assert_eq!(one.lengths, vec![n]);
        let single = model
            .text_hidden_states(&one.input_ids, &one.attention_mask)
            .unwrap();
        for (i, (b, s)) in states.iter().zip(&single).enumerate() {
            let d = assert_close(
                &b.i((k..k + 1, ..n)).unwrap(),
                &s.i((.., ..n)).unwrap(),
                BATCH_TOL,
                &format!("{name} text batch vs single, prompt {k}, state {i}"),
            );
            batch_worst = batch_worst.max(d);
        }
    }
    eprintln!(
        "{name:14} text:   hidden states (max over {} layers) {worst:.2e}, batch-vs-single {batch_worst:.2e}",
        states.len()
    );
}

fn check_model(name: &str, model_type: &str, has_text: bool) {
    let model = load(name);
    let info = model.info();
    assert_eq!(info.model_type, model_type);
    assert_eq!(info.has_text_tower, has_text);
    assert_eq!(info.text.is_some(), has_text);
    assert!(!info.can_generate);
    let refs = reference(name);
    check_vision(name, model.as_ref(), &refs);
    if has_text {
        check_text(name, model.as_ref(), &refs);
    } else {
        assert!(matches!(
            model.tokenize(&["a"]),
            Err(ModelError::NoTextTower { .. })
        ));
        let ids = Tensor::zeros((1, 2), DType::U32, &Device::Cpu).unwrap();
        assert!(matches!(
            model.text_hidden_states(&ids, &ids),
            Err(ModelError::NoTextTower { .. })
        ));
    }
}

#[test]
fn clip_matches_transformers() {
    check_model("clip", "clip", true);
    let info = load("clip").info().clone();
    assert_eq!(info.text.map(|t| t.padding), Some(TextPadding::Longest));
}

#[test]
fn clip_vision_model_matches_transformers() {
    check_model("clip_vision", "clip_vision_model", false);
}

#[test]
fn siglip_matches_transformers() {
    check_model("siglip", "siglip", true);
    let info = load("siglip").info().clone();
    assert_eq!(info.text.map(|t| t.padding), Some(TextPadding::MaxLength));
}

#[test]
fn siglip_vision_model_matches_transformers() {
    check_model("siglip_vision", "siglip_vision_model", false);
}

#[test]
fn dinov2_with_interpolated_positions_matches_transformers() {
    check_model("dinov2", "dinov2", false);
}

#[test]
fn dinov2_swiglu_sharded_matches_transformers() {
    let dir = fixture().models.join("dinov2_swiglu");
    assert!(
        dir.join("model.safetensors.index.json").is_file(),
        "expected a sharded checkpoint"
    );
    assert!(!dir.join("model.safetensors").exists());
    check_model("dinov2_swiglu", "dinov2", false);
}

#[test]
fn wrong_inputs_are_errors_not_panics() {
    let model = load("clip");
    let wrong = Tensor::zeros((1, 3, 24, 32), DType::F32, &Device::Cpu).unwrap();
    assert!(matches!(
        model.vision_hidden_states(&wrong),
        Err(ModelError::InvalidInput(_))
    ));
    let ids = Tensor::new(&[[1u32, 100_000]], &Device::Cpu).unwrap();
    let mask = Tensor::new(&[[1u32, 1]], &Device::Cpu).unwrap();
    assert!(matches!(
        model.text_hidden_states(&ids, &mask),
        Err(ModelError::InvalidInput(_))
    ));
    assert!(matches!(
        model.tokenize(&[]),
        Err(ModelError::InvalidInput(_))
    ));
}

#[test]
fn resize_and_rgb_conversion_match_pillow() {
    let refs = reference("resize");
    for (k, image) in fixture().images.iter().enumerate() {
        let rgb = preprocess::convert_to_rgb(image);
        let want = &refs[&format!("{k}.rgb")];
        let got = Tensor::from_vec(rgb.as_raw().clone(), want.dims(), &Device::Cpu).unwrap();
        assert_eq!(
            max_abs_diff(&got, want, &format!("image {k} rgb")),
            0.0,
            "image {k}: RGB conversion"
        );
        for &(fname, filter) in FILTERS {
            for &(w, h) in SIZES {
                let out = preprocess::resize(&rgb, w, h, filter).unwrap();
                let key = format!("{k}.{fname}.{w}x{h}");
                let want = &refs[&key];
                let got =
                    Tensor::from_vec(out.into_raw(), (h as usize, w as usize, 3), &Device::Cpu)
                        .unwrap();
                assert_eq!(
                    max_abs_diff(&got, want, &key),
                    0.0,
                    "{key}: differs from Pillow"
                );
            }
        }
    }
}

/// Not bit-exact (see `write_images`): the two JPEG decoders agree to a
/// couple of levels.
#[test]
fn jpeg_decoding_is_close_to_pillow() {
    let refs = reference("resize");
    let ours = fixture().jpeg.to_rgb8();
    let want = &refs["decode.0"];
    let got = Tensor::from_vec(ours.into_raw(), want.dims(), &Device::Cpu).unwrap();
    let max = max_abs_diff(&got, want, "jpeg");
    let mean = (got.to_dtype(DType::F32).unwrap() - want.to_dtype(DType::F32).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    eprintln!("jpeg decoding vs Pillow: max {max} levels, mean {mean:.3}");
    assert!(
        max <= 4.0 && mean < 0.5,
        "jpeg decoding: max {max}, mean {mean}"
    );
}

/// bf16 and f16 (what GPUs run) take the same code: every family loads and
/// stays near the float32 reference.
#[test]
fn half_precision_stays_close() {
    // bf16 keeps 8 bits of mantissa, f16 11: a few layers of rounding on
    // states of magnitude ~1.5 (measured: up to 0.08 and 0.011).
    for (dtype, tol) in [(DType::BF16, 0.25), (DType::F16, 0.05)] {
        for name in ["clip", "siglip", "dinov2", "dinov2_swiglu"] {
            let model = load_as(name, dtype);
            let refs = reference(name);
            let pixels: Vec<Tensor> = fixture()
                .images
                .iter()
                .map(|im| model.preprocess(im).unwrap())
                .collect();
            let states = model
                .vision_hidden_states(&Tensor::stack(&pixels, 0).unwrap())
                .unwrap();
            let last = states.len() - 1;
            assert_eq!(states[last].dtype(), dtype);
            let d = max_abs_diff(
                &states[last],
                &refs[&format!("vision.hidden_states.{last}")],
                name,
            );
            let mut line = format!("{name:14} {dtype:?} vision last state {d:.2e}");
            assert!(d < tol, "{line}");
            if model.info().has_text_tower {
                let batch = model.tokenize(PROMPTS).unwrap();
                let states = model
                    .text_hidden_states(&batch.input_ids, &batch.attention_mask)
                    .unwrap();
                let last = states.len() - 1;
                let d = max_abs_diff(
                    &states[last],
                    &refs[&format!("text.hidden_states.{last}")],
                    name,
                );
                line += &format!(", text last state {d:.2e}");
                assert!(d < tol, "{line}");
            }
            eprintln!("{line}");
        }
    }
}
