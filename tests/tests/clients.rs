//! Real clients against the real server: the OpenAI Python package on
//! `/v1/embeddings`, and schemathesis fuzzing every route from the served
//! OpenAPI document (no 5xx, every response as documented).

use std::process::Command;

use promptlam_tests::{Server, max_abs_diff, png_b64, png_bytes, tiny_models, workspace_root};
use serde_json::{Value, json};

#[test]
fn openai_python_client_gets_the_native_vectors() {
    let models = tiny_models();
    let server = Server::start(&["--model", models.join("clip").to_str().unwrap()]);
    let http = reqwest::blocking::Client::new();
    let image_path = std::env::temp_dir().join(format!("openai-client-{}.png", std::process::id()));
    std::fs::write(&image_path, png_bytes(48, 36, 9)).unwrap();
    let prompt = "the robot arm";

    let native = |item: Value| -> Value {
        let r: Value = http
            .post(server.url("/v1/embed"))
            .json(&json!({"items": [item], "layer": -2, "reduce": "mean"}))
            .send()
            .unwrap()
            .json()
            .unwrap();
        r["data"][0]["embedding"].clone()
    };
    let image_ref = native(json!({"image": png_b64(48, 36, 9)}));
    let text_ref = native(json!({"prompt": prompt}));

    let out = Command::new(workspace_root().join(".venv/bin/python"))
        .arg(workspace_root().join("tests/clients/openai_embeddings.py"))
        .args([
            &server.base_url,
            "clip",
            image_path.to_str().unwrap(),
            prompt,
        ])
        .output()
        .expect("run the venv's python (make setup)");
    let _ = std::fs::remove_file(&image_path);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(got["model"], "clip");
    assert!(got["usage"].as_u64().unwrap() > 0);
    assert_eq!(got["wrong_model"], "NotFoundError");
    // base64 (the client's default) carries the f32 bits; JSON floats are
    // the shortest decimal of each f32, so compare at f32 resolution.
    assert!(max_abs_diff(&got["image"], &image_ref) < 1e-6);
    assert!(max_abs_diff(&got["image_float"], &image_ref) < 1e-6);
    assert!(max_abs_diff(&got["chat"], &image_ref) < 1e-6);
    assert!(max_abs_diff(&got["text"], &text_ref) < 1e-6);
}

#[test]
fn schemathesis_finds_no_server_error_and_no_undocumented_response() {
    let models = tiny_models();
    let server = Server::start(&["--model", models.join("clip").to_str().unwrap()]);
    // `positive_data_acceptance` is left out on purpose: a schema cannot say
    // that a string must be a decodable PNG, so schema-valid bodies with
    // random image strings are rightly refused with 400.
    let config = workspace_root().join("tests/schemathesis.toml");
    let out = Command::new(workspace_root().join(".venv/bin/st"))
        .arg("--config-file")
        .arg(&config)
        .args([
            "run",
            &server.url("/api-doc/openapi.json"),
            "--checks",
            "all",
            "--exclude-checks",
            "positive_data_acceptance",
            "--max-examples",
            "60",
            "--seed",
            "20261214",
            "--workers",
            "2",
            "--suppress-health-check",
            "all",
            "--warnings",
            "off",
        ])
        .env("NO_COLOR", "1")
        // It keeps a cache of what it found; not in the source tree.
        .current_dir(std::env::temp_dir())
        .output()
        .expect("run schemathesis from the venv (make setup)");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "schemathesis failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("Tested: 7"), "{stdout}");
}
