//! Helpers for end-to-end tests: find the workspace's built binaries, start
//! them, and make sure they are gone when a test ends.
//!
//! The binaries are the ones `cargo build --workspace --bins` put beside this
//! test executable (`make test` builds them first), so a test exercises
//! exactly what a user runs.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

/// The repository root.
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// Path of a workspace binary in the profile folder this test was built in.
pub fn bin_path(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> -> target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("test executable lives in target/<profile>/deps");
    let path = dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: run `cargo build --workspace --bins` first (`make test` does)",
        path.display()
    );
    path
}

/// Tiny random-weight models made by `tests/parity/make_tiny_models.py` with
/// transformers (clip/, clip_vision/, siglip/, siglip_vision/, dinov2/, ...).
pub fn tiny_models() -> PathBuf {
    made_by_script("make_tiny_models.py", "dinov2/config.json")
}

/// The tiny Qwen-VL checkpoints, LoRA adapter and reference outputs made by
/// `tests/parity/make_qwen_vl.py` (qwen2_vl/, qwen2_5_vl/, lora/, refs/, ...).
pub fn qwen_vl_models() -> PathBuf {
    made_by_script("make_qwen_vl.py", "refs/cases.json")
}

/// The tiny CLIP and its reference OTTER features made by
/// `tests/parity/make_otter.py` (clip/, <image>.png, refs/<image>__<prompt>).
pub fn otter_models() -> PathBuf {
    made_by_script("make_otter.py", "refs/cases.json")
}

/// The tiny T5 encoders and their reference hidden states made by
/// `tests/parity/make_t5.py` (t5/, t5_gated/, mt5/, refs/<model>__<k>).
pub fn t5_models() -> PathBuf {
    made_by_script("make_t5.py", "refs/cases.json")
}

/// The tiny Phi-4-multimodal checkpoint in both layouts and its reference
/// outputs, made by `tests/parity/make_phi4_mm.py` (native/, hub/, refs/).
pub fn phi4_mm_models() -> PathBuf {
    made_by_script("make_phi4_mm.py", "refs/cases.json")
}

/// The tiny LLaVA-NeXT and LLaVA-OneVision checkpoints and reference outputs
/// made by `tests/parity/make_llava.py` (llava_next-mistral/, ..., refs/).
pub fn llava_models() -> PathBuf {
    made_by_script("make_llava.py", "refs/cases.json")
}

/// The tiny Pixtral checkpoints (both layouts) and reference outputs made by
/// `tests/parity/make_pixtral.py` (pixtral/, pixtral-hub/, refs/).
pub fn pixtral_models() -> PathBuf {
    made_by_script("make_pixtral.py", "refs/cases.json")
}

/// The tiny Aya-Vision checkpoints and reference outputs made by
/// `tests/parity/make_aya_vision.py` (aya_vision/, aya_vision-hub/,
/// aya_vision-ds3/, refs/).
pub fn aya_vision_models() -> PathBuf {
    made_by_script("make_aya_vision.py", "refs/cases.json")
}

/// The tiny InternVL3 checkpoints and reference outputs made by
/// `tests/parity/make_internvl.py` (internvl/, internvl-qknorm/,
/// internvl-chat/, refs/).
pub fn internvl_models() -> PathBuf {
    made_by_script("make_internvl.py", "refs/cases.json")
}

/// The tiny Janus checkpoints and reference outputs made by
/// `tests/parity/make_janus.py` (janus/, janus-hub/, janus-depth3/, refs/).
pub fn janus_models() -> PathBuf {
    made_by_script("make_janus.py", "refs/cases.json")
}

/// The tiny InstructBLIP checkpoints and reference outputs made by
/// `tests/parity/make_instructblip.py` (instructblip/, instructblip-hub/,
/// instructblip-f1/, refs/).
pub fn instructblip_models() -> PathBuf {
    made_by_script("make_instructblip.py", "refs/cases.json")
}

/// The tiny SmolVLM checkpoints and reference outputs made by
/// `tests/parity/make_smolvlm.py` (smolvlm/, smolvlm-hub/, smolvlm-s3/,
/// smolvlm-b25/, refs/).
pub fn smolvlm_models() -> PathBuf {
    made_by_script("make_smolvlm.py", "refs/cases.json")
}

/// The tiny Gemma-3 checkpoints and reference outputs made by
/// `tests/parity/make_gemma3.py` (gemma3/, gemma3-hub/, gemma3-module/,
/// gemma3-odd/, refs/).
pub fn gemma3_models() -> PathBuf {
    made_by_script("make_gemma3.py", "refs/cases.json")
}

/// The Sa2VA golden fixture (`$PROMPTLAM_SA2VA_FIXTURES`, default
/// `<repo>/.deps/fixtures/sa2va`, unpacked from `tests/fixtures/sa2va.tar.xz`;
/// made by `tests/parity/make_sa2va.py` from Sa2VA's remote code): sa2va/,
/// sa2va-phi3/, NAME.png, refs/.
pub fn sa2va_models() -> PathBuf {
    golden_fixtures("sa2va", "refs/cases.json")
}

/// The tiny Llama-3.2-Vision checkpoints and reference outputs made by
/// `tests/parity/make_mllama.py` (mllama/, mllama-hub/, refs/).
pub fn mllama_models() -> PathBuf {
    made_by_script("make_mllama.py", "refs/cases.json")
}

/// The output folder of `tests/parity/SCRIPT`, built once per version of the
/// script and shared by the test binaries: made in a temporary folder, then
/// renamed into place once `marker` exists in it.
fn made_by_script(script: &str, marker: &str) -> PathBuf {
    let script = workspace_root().join("tests/parity").join(script);
    let source = std::fs::read(&script).expect("read the parity script");
    let hash = source.iter().fold(0xcbf29ce484222325u64, |h, b| {
        (h ^ *b as u64).wrapping_mul(0x100000001b3)
    });
    let stem = script
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let dir = std::env::temp_dir().join(format!("promptlam-{stem}-{hash:016x}"));
    if dir.join(marker).exists() {
        return dir;
    }
    let staging = std::env::temp_dir().join(format!(
        "promptlam-{stem}-{hash:016x}.{}.{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let python = workspace_root().join(".venv/bin/python");
    let out = Command::new(&python)
        .arg(&script)
        .arg(&staging)
        .output()
        .expect("run the venv's python (make setup)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Another test may have won the race; its folder is as good as ours.
    if std::fs::rename(&staging, &dir).is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    assert!(
        dir.join(marker).exists(),
        "no {marker} in {}",
        dir.display()
    );
    dir
}

/// A deterministic RGB test picture, PNG-encoded.
pub fn png_bytes(width: u32, height: u32, seed: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x * 7) as u8 ^ seed, (y * 5) as u8, seed.wrapping_mul(3)])
    });
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .expect("encode PNG");
    bytes
}

/// [`png_bytes`] in base64, as JSON requests carry images.
pub fn png_b64(width: u32, height: u32, seed: u8) -> String {
    use base64::Engine;
    base64::engine::general_purpose::STANDARD.encode(png_bytes(width, height, seed))
}

/// A JSON array of numbers (an embedding) as floats.
pub fn json_vector(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .expect("a JSON array")
        .iter()
        .map(|x| x.as_f64().expect("a number"))
        .collect()
}

/// The largest element-wise difference of two equally long JSON vectors.
pub fn max_abs_diff(a: &serde_json::Value, b: &serde_json::Value) -> f64 {
    let (a, b) = (json_vector(a), json_vector(b));
    assert_eq!(a.len(), b.len(), "vector lengths");
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// A child process killed when dropped, so a failing test leaves nothing behind.
pub struct ChildGuard(pub Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A running embed-server on a free port.
pub struct Server {
    pub process: ChildGuard,
    pub base_url: String,
    /// Every line the server logged, as it arrives.
    pub log: mpsc::Receiver<String>,
}

impl Server {
    /// Starts `embed-server --port 0 ARGS` and waits for its "listening on"
    /// log line, which names the port.
    pub fn start(args: &[&str]) -> Server {
        Self::start_on(0, args, &[])
    }

    /// [`Server::start`] with extra environment variables.
    pub fn start_with_env(args: &[&str], env: &[(&str, &str)]) -> Server {
        Self::start_on(0, args, env)
    }

    /// [`Server::start`] on `port` (0: a free one) with extra environment
    /// variables, e.g. to restart a server where its clients expect it.
    pub fn start_on(port: u16, args: &[&str], env: &[(&str, &str)]) -> Server {
        let mut child = Command::new(bin_path("embed-server"))
            .args(["--port", &port.to_string()])
            .args(args)
            .envs(env.iter().copied())
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start embed-server");
        let stderr = child.stderr.take().expect("piped stderr");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                eprintln!("[embed-server] {line}");
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let process = ChildGuard(child);
        let deadline = std::time::Instant::now() + Duration::from_secs(120);
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            let line = rx
                .recv_timeout(left)
                .expect("embed-server did not log `listening on` in time");
            if let Some(url) = line.split("listening on ").nth(1) {
                let base_url = url.split_whitespace().next().unwrap_or(url).to_string();
                return Server {
                    process,
                    base_url,
                    log: rx,
                };
            }
        }
    }

    /// The port it listens on.
    pub fn port(&self) -> u16 {
        self.base_url
            .rsplit(':')
            .next()
            .and_then(|p| p.trim_end_matches('/').parse().ok())
            .expect("base URL ends in :PORT")
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base_url)
    }

    /// `GET path` as JSON (panics on a transport or JSON error: tests only).
    pub fn get_json(&self, path: &str) -> serde_json::Value {
        reqwest::blocking::get(self.url(path))
            .and_then(|r| r.json())
            .unwrap_or_else(|e| panic!("GET {path}: {e}"))
    }

    /// Sends SIGTERM and waits for the exit status.
    pub fn terminate(mut self, within: Duration) -> std::process::ExitStatus {
        let pid = self.process.0.id() as libc::pid_t;
        // SAFETY: plain kill(2) on our own child's pid.
        assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0, "SIGTERM");
        let deadline = std::time::Instant::now() + within;
        loop {
            if let Some(status) = self.process.0.try_wait().expect("wait") {
                return status;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "embed-server did not exit within {within:?} of SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

/// The Molmo golden fixtures (`$PROMPTLAM_MOLMO_FIXTURES`, default
/// `<repo>/.deps/fixtures/molmo`, which `make setup` unpacks from
/// `tests/fixtures/molmo.tar.xz`); panics when they are missing, so a
/// checkout without them fails loudly instead of skipping.
pub fn molmo_fixtures() -> PathBuf {
    golden_fixtures("molmo", "cases.json")
}

/// The SAIL golden fixtures (`$PROMPTLAM_SAIL_FIXTURES`, default
/// `<repo>/.deps/fixtures/sail`, unpacked from `tests/fixtures/sail.tar.xz`;
/// made by `tests/parity/make_sail.py` with SAIL's own code): gqa-window/,
/// mha-tied/, NAME.png, refs/.
pub fn sail_fixtures() -> PathBuf {
    golden_fixtures("sail", "refs/cases.json")
}

/// Golden fixtures `name` that `make setup` unpacks from
/// `tests/fixtures/NAME.tar.xz` (or `$PROMPTLAM_<NAME>_FIXTURES`), checked
/// by their `README.md` and `marker`.
fn golden_fixtures(name: &str, marker: &str) -> PathBuf {
    let var = format!("PROMPTLAM_{}_FIXTURES", name.to_uppercase());
    let dir = std::env::var_os(&var)
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join(".deps/fixtures").join(name));
    assert!(
        dir.join("README.md").is_file() && dir.join(marker).is_file(),
        "{name} fixtures not found at {}: run `make setup` (it unpacks tests/fixtures/{name}.tar.xz), or set {var}",
        dir.display()
    );
    dir
}

/// The Moondream-2 golden fixtures (`$PROMPTLAM_MOONDREAM_FIXTURES`,
/// default `<repo>/.deps/fixtures/moondream`, which `make setup` unpacks
/// from `tests/fixtures/moondream.tar.xz`): the checkpoint `moondream/`,
/// the images and `refs/`, as `check_vlm_routes` reads them.
pub fn moondream_fixtures() -> PathBuf {
    golden_fixtures("moondream", "refs/cases.json")
}

/// One float32 tensor of a `.safetensors` file, flattened: the format is an
/// 8-byte little-endian header length, a JSON header giving each tensor's
/// dtype and byte range, then the data (read by hand so the tests need no ML
/// library).
pub fn safetensors_f32(path: &std::path::Path, name: &str) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()));
    let (header, data) = safetensors_parts(&bytes, path);
    f32_tensor(&header, data, name, path)
}

/// Every float32 tensor of a `.safetensors` file, flattened, by name (the
/// file read once; see [`safetensors_f32`]).
pub fn safetensors_all_f32(path: &Path) -> std::collections::HashMap<String, Vec<f32>> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()));
    let (header, data) = safetensors_parts(&bytes, path);
    header
        .as_object()
        .expect("a JSON object header")
        .keys()
        .filter(|name| *name != "__metadata__")
        .map(|name| (name.clone(), f32_tensor(&header, data, name, path)))
        .collect()
}

/// The JSON header and the data section of a `.safetensors` file's bytes.
fn safetensors_parts<'a>(bytes: &'a [u8], path: &Path) -> (serde_json::Value, &'a [u8]) {
    let header_len = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let header = serde_json::from_slice(&bytes[8..8 + header_len])
        .unwrap_or_else(|e| panic!("{}: safetensors header: {e}", path.display()));
    (header, &bytes[8 + header_len..])
}

fn f32_tensor(header: &serde_json::Value, data: &[u8], name: &str, path: &Path) -> Vec<f32> {
    let entry = &header[name];
    assert_eq!(entry["dtype"], "F32", "{name} in {}", path.display());
    let range = |i: usize| entry["data_offsets"][i].as_u64().expect("data_offsets") as usize;
    data[range(0)..range(1)]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect()
}

/// The mean over the rows of `[T, width]` tensor `name` of a reference file.
pub fn mean_rows(path: &Path, name: &str, width: usize) -> Vec<f64> {
    let v = safetensors_f32(path, name);
    let rows = v.len() / width;
    (0..width)
        .map(|d| (0..rows).map(|r| f64::from(v[r * width + d])).sum::<f64>() / rows as f64)
        .collect()
}

/// The mean of a case's `name` rows (`refs`); a fixture that stores the
/// image prefix's states once per image (`refs/prefix__<image>`:
/// Moondream's, whose BOS + image see only each other) has them in front.
fn prompt_mean(dir: &Path, image: &str, refs: &Path, name: &str, width: usize) -> Vec<f64> {
    let prefix = dir.join(format!("refs/prefix__{image}.safetensors"));
    let mut v = if prefix.is_file() {
        safetensors_f32(&prefix, name)
    } else {
        Vec::new()
    };
    v.extend(safetensors_f32(refs, name));
    let rows = v.len() / width;
    (0..width)
        .map(|d| (0..rows).map(|r| f64::from(v[r * width + d])).sum::<f64>() / rows as f64)
        .collect()
}

/// The `/v1/embeddings` body of one chat turn: the image (base64), then
/// `prompt`, pooled at `layer`.
pub fn chat_turn(image_b64: &str, prompt: &str, layer: i64) -> serde_json::Value {
    serde_json::json!({
        "messages": [{"role": "user", "content": [
            {"type": "image_url", "image_url": {"url": format!("data:image/png;base64,{image_b64}")}},
            {"type": "text", "text": prompt},
        ]}],
        "layer": layer,
    })
}

/// Asserts that one chat turn on `/v1/embeddings` (layer -2) gives `want`,
/// the item's `/v1/embed` vector, within `tol`.
pub fn assert_chat_turn_gives(
    server: &Server,
    image_b64: &str,
    prompt: &str,
    want: &[f64],
    tol: f64,
) {
    let client = reqwest::blocking::Client::new();
    let (status, chat) = post_json(
        &client,
        &server.url("/v1/embeddings"),
        &chat_turn(image_b64, prompt, -2),
    );
    assert_eq!(status, 200, "{chat}");
    let got = json_vector(&chat["data"][0]["embedding"]);
    assert_eq!(got.len(), want.len(), "width");
    for (a, b) in got.iter().zip(want) {
        assert!(
            (a - b).abs() < tol,
            "/v1/embeddings vs /v1/embed: {a} vs {b}"
        );
    }
}

/// A checkpoint folder of a chat-VLM fixture, as [`check_vlm_routes`]
/// serves it.
pub struct Served<'a> {
    pub folder: &'a str,
    /// The fixture's `model` whose cases it answers (a `-hub` copy answers
    /// its base model's).
    pub model: &'a str,
    /// The `model_type` `/info` names.
    pub model_type: &'a str,
}

/// Serves each checkpoint of `served` (of a chat-VLM fixture `dir`) and
/// checks, for the cases of the three `images` (of different sizes or tile
/// counts): `/v1/embed` at layer -2 gives the mean of transformers' hidden
/// states over the prompt and over the greedy answer's positions within
/// 1e-4 (+1e-4 relative); the items in one batch equal them one by one; a
/// chat turn on `/v1/embeddings` equals `/v1/embed`.
pub fn check_vlm_routes(dir: &Path, served: &[Served<'_>], images: [&str; 3]) {
    use serde_json::{Value, json};
    const ATOL: f64 = 1e-4;
    const RTOL: f64 = 1e-4;
    let cases: Value =
        serde_json::from_slice(&std::fs::read(dir.join("refs/cases.json")).unwrap()).unwrap();
    let max_new_tokens = cases["max_new_tokens"].as_u64().unwrap();
    // A debug build's batch of several-crop images (Moondream's) on a
    // shared CPU outlasts reqwest's default 30 s.
    let client = reqwest::blocking::Client::builder()
        .timeout(std::time::Duration::from_secs(300))
        .build()
        .unwrap();
    for Served {
        folder,
        model,
        model_type,
    } in served
    {
        let server = Server::start(&["--model", dir.join(folder).to_str().unwrap()]);
        let info = server.get_json("/info");
        assert_eq!(info["model"]["model_type"], *model_type);
        let width = info["model"]["hidden_size"].as_u64().unwrap() as usize;
        let layers = info["model"]["num_hidden_states"].as_u64().unwrap() as usize;
        let url = server.url("/v1/embed");
        let mut singles = Vec::new();
        let mut worst = 0f64;
        for case in cases["cases"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| c["model"] == *model && images.contains(&c["image"].as_str().unwrap()))
        {
            let refs = dir.join(format!(
                "refs/{}.safetensors",
                case["case"].as_str().unwrap()
            ));
            let item = json!({
                "image": file_b64(&dir.join(format!("{}.png", case["image"].as_str().unwrap()))),
                "prompt": case["prompt"],
            });
            let (status, r) = post_json(&client, &url, &json!({"items": [item], "layer": -2}));
            assert_eq!(status, 200, "{r}");
            let got = json_vector(&r["data"][0]["embedding"]);
            let image = case["image"].as_str().unwrap();
            let name = format!("hidden_states.{}", layers - 2);
            let want = prompt_mean(dir, image, &refs, &name, width);
            worst = worst.max(assert_close(
                &got,
                &want,
                ATOL,
                RTOL,
                &format!("{folder} prompt"),
            ));
            if case["generated"] == true {
                let body = json!({"items": [item], "layer": -2,
                    "source": "generated", "max_new_tokens": max_new_tokens});
                let (status, r) = post_json(&client, &url, &body);
                assert_eq!(status, 200, "{r}");
                let got = json_vector(&r["data"][0]["embedding"]);
                let want = mean_rows(&refs, &format!("generated.{}", layers - 2), width);
                worst = worst.max(assert_close(
                    &got,
                    &want,
                    ATOL,
                    RTOL,
                    &format!("{folder} generated"),
                ));
            }
            singles.push((case["image"].as_str().unwrap().to_string(), item, got));
        }
        assert_eq!(singles.len(), 2 * images.len(), "{folder}");
        println!("{folder}: max |diff| {worst:e}");
        // The three images in one batch.
        let items: Vec<&Value> = singles.iter().map(|(_, item, _)| item).collect();
        let (status, r) = post_json(&client, &url, &json!({"items": items, "layer": -2}));
        assert_eq!(status, 200, "{r}");
        for (i, (_, _, single)) in singles.iter().enumerate() {
            for (a, b) in json_vector(&r["data"][i]["embedding"]).iter().zip(single) {
                assert!((a - b).abs() < 1e-5, "{folder} item {i}: {a} vs {b}");
            }
        }
        // Chat messages on the OpenAI-style route give the /v1/embed vector.
        let (image, item, single) = &singles[0];
        assert_chat_turn_gives(
            &server,
            &file_b64(&dir.join(format!("{image}.png"))),
            item["prompt"].as_str().unwrap_or_default(),
            single,
            1e-6,
        );
    }
}

/// A chat-VLM fixture folder of `tests/parity/make_*.py`: its test images
/// (`NAME.png`) and each case's reference tensors (`refs/CASE.safetensors`).
pub struct ChatFixtures(pub PathBuf);

impl ChatFixtures {
    /// Test image `name`, base64-encoded for a request.
    pub fn image_b64(&self, name: &str) -> String {
        file_b64(&self.0.join(format!("{name}.png")))
    }

    /// The reference file of `case`.
    pub fn refs(&self, case: &str) -> PathBuf {
        self.0.join("refs").join(format!("{case}.safetensors"))
    }

    /// The mean over the generated positions of `case`'s
    /// `generated.<layer>`.
    pub fn generated_mean(&self, case: &str, layer: usize, width: usize) -> Vec<f64> {
        mean_rows(&self.refs(case), &format!("generated.{layer}"), width)
    }
}

/// The prompts the chat fixtures' cases use: the paper's best prompt with
/// the MetaWorld object, and a question.
pub const FOCUS_PROMPT: &str =
    "Do not describe background features. Focus on the robot arm and the drawer handle.";
pub const DOING_PROMPT: &str = "What is the robot doing?";

/// Asserts `|got - want| <= atol + rtol·|want|` everywhere (and equal
/// widths); returns the largest `|got - want|`.
pub fn assert_close<W: Copy + Into<f64>>(
    got: &[f64],
    want: &[W],
    atol: f64,
    rtol: f64,
    what: &str,
) -> f64 {
    assert_eq!(got.len(), want.len(), "{what}: width");
    let mut worst = 0f64;
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        let b: f64 = (*b).into();
        let d = (a - b).abs();
        assert!(d <= atol + rtol * b.abs(), "{what}[{i}]: {a} vs {b}");
        worst = worst.max(d);
    }
    worst
}

/// POSTs `body` as JSON to `url`: the status and the JSON reply.
pub fn post_json(
    client: &reqwest::blocking::Client,
    url: &str,
    body: &serde_json::Value,
) -> (u16, serde_json::Value) {
    let response = client
        .post(url)
        .json(body)
        .send()
        .expect("send the request");
    let status = response.status().as_u16();
    (status, response.json().expect("a JSON reply"))
}

/// The file at `path`, base64-encoded (an image for a request).
pub fn file_b64(path: &Path) -> String {
    use base64::Engine;
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()));
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// Copies the files of folder `from` (not its subfolders) into `to`.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        if entry.file_type().unwrap().is_file() {
            std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
        }
    }
}

/// Puts `model` into the Hugging Face cache under `home` (HF_HOME) as hub
/// repo `repo_id` at `commit` on branch main, in the layout huggingface_hub
/// writes: refs/<branch> holds the commit, snapshots/<commit>/ the files.
pub fn put_in_hub_cache(home: &Path, repo_id: &str, model: &Path, commit: &str) {
    let repo = home
        .join("hub")
        .join(format!("models--{}", repo_id.replace('/', "--")));
    copy_dir(model, &repo.join("snapshots").join(commit));
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), commit).unwrap();
}

/// Runs `cmd`, panicking with its stderr when it fails; returns its stdout.
pub fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("start");
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A small `reach` dataset from `promptlam-env collect` (32 px frames).
pub fn collect_dataset(
    out: &Path,
    episodes: u32,
    labeled: u32,
    steps: u32,
    distractors: &str,
    seed: u32,
) {
    let n = |v: u32| v.to_string();
    run_ok(
        Command::new(bin_path("promptlam-env"))
            .args(["collect", "--task", "reach", "--img-size", "32"])
            .args(["--episodes", &n(episodes), "--labeled", &n(labeled)])
            .args(["--episode-steps", &n(steps), "--distractors", distractors])
            .args(["--seed", &n(seed), "--out"])
            .arg(out),
    );
}

/// Every trajectory's stored vectors under `key` in a dataset file, by
/// split/name: (name, shape, values), one vector per frame.
pub fn stored_embeddings(path: &Path, key: &str) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let file = hdf5::File::open(path).unwrap();
    let mut out = Vec::new();
    for split in ["unlabeled", "labeled"] {
        let mut names = file.group(split).unwrap().member_names().unwrap();
        names.sort();
        for name in names {
            let at = format!("{split}/{name}");
            let ds = file.dataset(&format!("{at}/embeddings/{key}")).unwrap();
            let frames = file.dataset(&format!("{at}/obs")).unwrap().shape()[0];
            let shape = ds.shape();
            assert_eq!(shape[0], frames, "{at}: one vector per frame");
            out.push((at, shape, ds.read_raw().unwrap()));
        }
    }
    out
}
