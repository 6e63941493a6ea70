//! The server stays inside its memory at the families' released processor
//! settings (issue 29, items 2 and 3), on the tiny checkpoints of
//! `tests/parity/` with the released image settings written into copies of
//! their configs:
//! - Qwen-VL with the released 7B `max_pixels` (12,845,056) and 32,768
//!   positions starts (the warm-up runs a 128-px frame, and no attention
//!   holds a `T × T` score matrix) — it aborted allocating 64 GiB before —
//!   and serves a frame;
//! - a burst of the largest images Phi-4-multimodal accepts (6000×6000, at
//!   the released `dynamic_hd` 36: 37 crops, ~9,700 positions each) against
//!   a server with a small `--max-batch-memory` keeps its peak RSS (VmHWM)
//!   under a stated bound, every request getting 200 or a documented
//!   413/429/503 — four of them aborted the process allocating 5.9 GB of
//!   scores before;
//! - an item whose estimate alone exceeds the budget gets 413 naming
//!   `--max-batch-memory` and the budget.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use base64::Engine;
use promptlam_tests::{Server, copy_dir, phi4_mm_models, post_json, qwen_vl_models};
use serde_json::{Value, json};

const PROMPT: &str = "Focus on the robot arm and the drawer handle.";

/// A `side`-pixel square PNG that is small to send (a few flat bands,
/// best compression) and as large as the image limits allow to decode.
fn large_png_b64(side: u32) -> String {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let img = image::RgbImage::from_fn(side, side, |x, y| {
        let band = ((x / 500 + y / 700) % 4) as u8;
        image::Rgb([40 + 50 * band, 90, 160 - 30 * band])
    });
    let mut bytes = Vec::new();
    PngEncoder::new_with_quality(&mut bytes, CompressionType::Best, FilterType::NoFilter)
        .write_image(img.as_raw(), side, side, image::ExtendedColorType::Rgb8)
        .expect("encode PNG");
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// A `/proc/<pid>/status` field (`VmHWM`, `VmRSS`) in bytes.
fn proc_status_bytes(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("read status");
    status
        .lines()
        .find_map(|l| {
            let kb = l.strip_prefix(field)?.strip_prefix(':')?.trim();
            kb.strip_suffix("kB")?.trim().parse::<u64>().ok()
        })
        .map(|kb| kb * 1024)
        .unwrap_or_else(|| panic!("no {field} in /proc/{pid}/status"))
}

/// An edit of one JSON file of a model folder: its name and the change.
type JsonEdit<'a> = (&'a str, &'a dyn Fn(&mut Value));

/// A copy of model folder `from` in a fresh temporary folder, with each
/// edit applied to its JSON file in it.
fn edited_copy(from: &Path, tag: &str, edits: &[JsonEdit]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "promptlam-batch-memory-{tag}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    copy_dir(from, &dir);
    for (name, edit) in edits {
        let path = dir.join(name);
        let mut v: Value =
            serde_json::from_str(&std::fs::read_to_string(&path).expect("read config"))
                .expect("config JSON");
        edit(&mut v);
        std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    }
    for sub in ["vision-lora", "speech-lora"] {
        if from.join(sub).is_dir() {
            copy_dir(&from.join(sub), &dir.join(sub));
        }
    }
    dir
}

fn client() -> reqwest::blocking::Client {
    reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(900))
        .build()
        .expect("client")
}

fn item(image: &str) -> Value {
    json!({"items": [{"image": image, "prompt": PROMPT}], "layer": -2})
}

/// Tiny Phi-4-multimodal at the released `dynamic_hd` 36 and 131,072
/// positions.
fn phi4_released() -> PathBuf {
    edited_copy(
        &phi4_mm_models().join("native"),
        "phi4",
        &[
            ("processor_config.json", &|v: &mut Value| {
                v["image_processor"]["dynamic_hd"] = json!(36);
            }),
            ("config.json", &|v: &mut Value| {
                v["max_position_embeddings"] = json!(131072);
            }),
        ],
    )
}

#[test]
fn qwen_vl_starts_at_its_released_processor_settings() {
    let dir = edited_copy(
        &qwen_vl_models().join("qwen2_vl"),
        "qwen",
        &[
            ("processor_config.json", &|v: &mut Value| {
                v["image_processor"]["size"]["longest_edge"] = json!(12_845_056);
            }),
            ("config.json", &|v: &mut Value| {
                v["text_config"]["max_position_embeddings"] = json!(32_768);
            }),
        ],
    );
    let budget = 64u64 << 20;
    let started = Instant::now();
    let server = Server::start(&[
        "--model",
        dir.to_str().unwrap(),
        "--max-batch-memory",
        &budget.to_string(),
        // Decoding and resizing the 6000×6000 PNG before its cost is known
        // takes minutes on a loaded debug build: the 413 must not lose to
        // the default deadline.
        "--request-timeout-secs",
        "600",
    ]);
    let pid = server.process.0.id();
    eprintln!(
        "started in {:.1} s, VmHWM {} MiB",
        started.elapsed().as_secs_f64(),
        proc_status_bytes(pid, "VmHWM") >> 20
    );
    let info = server.get_json("/info");
    assert_eq!(info["limits"]["max_batch_memory_bytes"], budget);
    let client = client();
    let url = server.url("/v1/embed");
    let frame = promptlam_tests::png_b64(128, 128, 3);
    let (status, body) = post_json(&client, &url, &item(&frame));
    assert_eq!(status, 200, "{body}");

    // A 6000×6000 image is 65,536 patches and 16,384 positions at these
    // settings: its estimate alone is over the 64 MiB budget.
    let (status, body) = post_json(&client, &url, &item(&large_png_b64(6000)));
    assert_eq!(status, 413, "{body}");
    let message = body["error"]["message"].as_str().unwrap_or_default();
    assert!(
        message.contains("--max-batch-memory") && message.contains(&budget.to_string()),
        "the 413 names the limit: {message}"
    );
    // The server is still there and still serves.
    let (status, body) = post_json(&client, &url, &item(&frame));
    assert_eq!(status, 200, "{body}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_burst_of_the_largest_phi4_images_stays_inside_the_budget() {
    let dir = phi4_released();
    // One 6000×6000 item's estimate is ~280 MiB (9,700 positions at width
    // 64, plus the 192 MiB attention workspace): the budget admits one item
    // per batch (two cost 2 × 280), so the two run in turn. Two, not more:
    // each takes minutes on a debug build, and two already make one wait.
    let budget: u64 = 400 << 20;
    let server = Server::start(&[
        "--model",
        dir.to_str().unwrap(),
        "--max-batch-size",
        "4",
        "--max-batch-memory",
        &budget.to_string(),
        "--request-timeout-secs",
        "900",
    ]);
    let pid = server.process.0.id();
    let loaded = proc_status_bytes(pid, "VmRSS");
    let image = large_png_b64(6000);
    let url = server.url("/v1/embed");
    let started = Instant::now();
    let replies: Vec<(u16, Value, f64)> = std::thread::scope(|s| {
        let jobs: Vec<_> = (0..2)
            .map(|_| {
                let (url, image) = (&url, &image);
                s.spawn(move || {
                    let t = Instant::now();
                    let (status, body) = post_json(&client(), url, &item(image));
                    (status, body, t.elapsed().as_secs_f64())
                })
            })
            .collect();
        jobs.into_iter()
            .map(|j| j.join().expect("request thread"))
            .collect()
    });
    let peak = proc_status_bytes(pid, "VmHWM");
    eprintln!(
        "2 x 6000x6000 in {:.1} s (slowest request {:.1} s); VmRSS after load {} MiB, VmHWM {} MiB",
        started.elapsed().as_secs_f64(),
        replies.iter().map(|r| r.2).fold(0.0, f64::max),
        loaded >> 20,
        peak >> 20
    );
    let mut served = 0;
    for (status, body, _) in &replies {
        assert!(
            [200, 413, 429, 503].contains(status),
            "every request gets 200 or a documented refusal: {status} {body}"
        );
        if *status == 200 {
            served += 1;
            let dims = body["data"][0]["embedding"].as_array().map_or(0, Vec::len);
            assert_eq!(dims, 64, "{body}");
        }
    }
    assert_eq!(served, 2, "both fit one at a time: {replies:?}");
    // Stated bound: the weights and runtime after load, plus the batch
    // budget, the attention workspace (3 × 64 MiB), the two preprocessing
    // workers' decoded images and crops (~2 × 250 MiB) and the queued
    // inputs (37 crops of 448² f32, ~90 MiB each), rounded up: 1.5 GiB.
    let bound = loaded + (1536u64 << 20);
    assert!(
        peak < bound,
        "peak RSS {} MiB over the bound {} MiB",
        peak >> 20,
        bound >> 20
    );
    let _ = std::fs::remove_dir_all(&dir);
}
