//! What the chat-VLM parity tests share: running a parity script (or
//! finding the golden fixture `make setup` unpacked), the fixture it makes
//! (tiny checkpoints, PNGs and `refs/<case>.safetensors` listed in
//! `refs/cases.json`), and the comparisons. Each test binary uses its own
//! part of it.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use serde::Deserialize;

/// Hidden states against transformers: `|a - b| <= TOL + TOL * |b|`.
pub const TOL: f32 = 1e-4;
/// A batch against the same items one by one.
pub const BATCH_TOL: f32 = 1e-5;

#[derive(Deserialize)]
pub struct Case {
    pub model: String,
    pub image: String,
    pub prompt: String,
    pub case: String,
    pub generated: bool,
}

#[derive(Deserialize)]
pub struct Cases {
    pub max_new_tokens: usize,
    pub cases: Vec<Case>,
}

pub struct Fixture {
    pub dir: PathBuf,
    pub cases: Cases,
}

impl Fixture {
    /// Runs `tests/parity/SCRIPT` into `CARGO_TARGET_TMPDIR/NAME`.
    pub fn make(script: &str, name: &str) -> Self {
        let dir = run_script(script, name);
        let cases =
            serde_json::from_str(&std::fs::read_to_string(dir.join("refs/cases.json")).unwrap())
                .unwrap();
        Self { dir, cases }
    }

    /// The golden fixture `name` of a family whose reference is custom code
    /// CI cannot run (`golden_dir`), with its `refs/cases.json`.
    pub fn golden(name: &str) -> Self {
        let dir = golden_dir(name);
        let path = dir.join("refs/cases.json");
        let text =
            std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let cases = serde_json::from_str(&text).unwrap();
        Self { dir, cases }
    }

    /// The reference tensors of one case.
    pub fn refs(&self, case: &str) -> HashMap<String, Tensor> {
        let path = self.dir.join("refs").join(format!("{case}.safetensors"));
        candle_core::safetensors::load(&path, &Device::Cpu).unwrap()
    }

    /// A test image the script saved, decoded by us.
    pub fn image(&self, name: &str) -> image::DynamicImage {
        image::open(self.dir.join(format!("{name}.png"))).unwrap()
    }
}

/// `$PROMPTLAM_<NAME>_FIXTURES`, or `<repo>/.deps/fixtures/NAME`, where
/// `make setup` unpacks `tests/fixtures/NAME.tar.xz` (README inside).
pub fn golden_dir(name: &str) -> PathBuf {
    let var = format!("PROMPTLAM_{}_FIXTURES", name.to_uppercase());
    let dir = std::env::var_os(&var)
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../.deps/fixtures")
                .join(name)
        });
    assert!(
        dir.join("README.md").is_file(),
        "{name} fixtures not found at {}: run `make setup` (it unpacks tests/fixtures/{name}.tar.xz), or set {var}",
        dir.display()
    );
    dir
}

/// Runs `tests/parity/SCRIPT OUT` with the .venv Python, `OUT` a fresh
/// `CARGO_TARGET_TMPDIR/NAME`, which it returns.
pub fn run_script(script: &str, name: &str) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let python = root.join(".venv/bin/python");
    let out = Command::new(&python)
        .arg(root.join("tests/parity").join(script))
        .arg(&dir)
        .output()
        .unwrap_or_else(|e| panic!("running {}: {e} (run scripts/setup.sh)", python.display()));
    assert!(
        out.status.success(),
        "{script} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}

/// `max |a - b| - rel * |b|`, which must stay below the absolute tolerance
/// (infinite where either is NaN, which `f32::max` would skip).
pub fn excess(a: &Tensor, b: &Tensor, rel: f32) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let flat = |t: &Tensor| {
        t.to_dtype(DType::F32)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let (a, b) = (flat(a), flat(b));
    a.iter()
        .zip(&b)
        .map(|(x, y)| {
            let d = (x - y).abs() - rel * y.abs();
            if d.is_nan() { f32::INFINITY } else { d }
        })
        .fold(0f32, f32::max)
}

/// Token ids stored as `i64`.
pub fn ids(t: &Tensor) -> Vec<u32> {
    t.to_dtype(DType::I64)
        .unwrap()
        .to_vec1::<i64>()
        .unwrap()
        .into_iter()
        .map(|i| i as u32)
        .collect()
}
