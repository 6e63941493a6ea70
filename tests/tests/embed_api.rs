//! The real embed-server with a tiny random-weight model (made by
//! `tests/parity/make_tiny_models.py` with transformers): `/v1/embed`
//! answers in item order, batches equal singles, and bad input gets the JSON
//! envelope with the field at fault.

use std::path::PathBuf;
use std::process::Command;

use base64::Engine;
use promptlam_tests::{Server, workspace_root};
use serde_json::{Value, json};

fn tiny_models() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("embed-api-models-{}", std::process::id()));
    if !dir.join("dinov2/config.json").exists() {
        let python = workspace_root().join(".venv/bin/python");
        let out = Command::new(&python)
            .arg(workspace_root().join("tests/parity/make_tiny_models.py"))
            .arg(&dir)
            .output()
            .expect("run the venv's python (make setup)");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    dir
}

fn png_b64(width: u32, height: u32, seed: u8) -> String {
    let img = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x * 7) as u8 ^ seed, (y * 5) as u8, seed.wrapping_mul(3)])
    });
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .unwrap();
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

fn post(client: &reqwest::blocking::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = client.post(url).json(body).send().unwrap();
    let status = r.status().as_u16();
    (status, r.json().unwrap())
}

#[test]
fn embed_answers_in_order_batches_equal_singles_and_errors_name_the_field() {
    let models = tiny_models();
    let server = Server::start(&[
        "--model",
        models.join("dinov2").to_str().unwrap(),
        "--max-batch-size",
        "4",
    ]);
    let client = reqwest::blocking::Client::new();
    let url = server.url("/v1/embed");
    let images = [png_b64(40, 30, 1), png_b64(23, 57, 2), png_b64(64, 64, 3)];

    let info: Value = client
        .get(server.url("/info"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    let hidden = info["model"]["hidden_size"].as_u64().unwrap() as usize;
    assert_eq!(info["model"]["model_type"], "dinov2");

    let items: Vec<Value> = images
        .iter()
        .enumerate()
        .map(|(i, img)| json!({"id": format!("img-{i}"), "image": img}))
        .collect();
    let (status, batch) = post(
        &client,
        &url,
        &json!({"items": items, "layer": -2, "reduce": "mean"}),
    );
    assert_eq!(status, 200, "{batch}");
    let data = batch["data"].as_array().unwrap();
    assert_eq!(data.len(), 3);
    for (i, d) in data.iter().enumerate() {
        assert_eq!(d["index"], i);
        assert_eq!(d["id"], format!("img-{i}"));
        assert_eq!(d["embedding"].as_array().unwrap().len(), hidden);
    }
    assert_eq!(batch["hidden_size"], hidden);

    // Each image alone gives the same vector as inside the batch.
    for (i, img) in images.iter().enumerate() {
        let (status, single) = post(
            &client,
            &url,
            &json!({"items": [{"image": img}], "layer": -2}),
        );
        assert_eq!(status, 200);
        let a = single["data"][0]["embedding"].as_array().unwrap();
        let b = data[i]["embedding"].as_array().unwrap();
        for (x, y) in a.iter().zip(b) {
            assert!(
                (x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-5,
                "item {i}: {x} vs {y}"
            );
        }
    }

    // Normalised vectors have unit norm; base64 f32 decodes to the same floats.
    let (_, unit) = post(
        &client,
        &url,
        &json!({"items": [{"image": images[0]}], "normalize": true}),
    );
    let norm: f64 = unit["data"][0]["embedding"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap().powi(2))
        .sum();
    assert!((norm - 1.0).abs() < 1e-5, "{norm}");
    let (_, b64) = post(
        &client,
        &url,
        &json!({"items": [{"image": images[0]}], "layer": -2, "encoding": "base64"}),
    );
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(b64["data"][0]["embedding"].as_str().unwrap())
        .unwrap();
    let floats: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let reference = data[0]["embedding"].as_array().unwrap();
    assert_eq!(floats.len(), hidden);
    assert!((floats[0] as f64 - reference[0].as_f64().unwrap()).abs() < 1e-6);

    // Bad input: status, type and the field at fault.
    let cases = [
        (
            json!({"items": [{"image": images[0]}], "layer": 99}),
            422,
            "layer",
        ),
        (
            json!({"items": [{"image": images[0]}], "source": "generated"}),
            422,
            "source",
        ),
        (
            json!({"items": [{"image": images[0], "prompt": "Focus on the arm."}]}),
            422,
            "items[0].prompt",
        ),
        (json!({"items": [{"image": "%%%"}]}), 400, "items[0].image"),
        (
            json!({"items": [{"image": base64::engine::general_purpose::STANDARD.encode(b"not an image")}]}),
            400,
            "items",
        ),
        (json!({"items": []}), 400, "items"),
    ];
    for (body, want, param) in cases {
        let (status, err) = post(&client, &url, &body);
        assert_eq!(status, want, "{body} -> {err}");
        assert_eq!(err["error"]["code"], want);
        assert_eq!(err["error"]["param"], param, "{err}");
    }
    let (status, err) = post(
        &client,
        &url,
        &json!({"items": [{"image": images[0]}], "colour": "blue"}),
    );
    assert_eq!(status, 400);
    assert!(
        err["error"]["message"].as_str().unwrap().contains("colour"),
        "{err}"
    );
    let plain = client
        .post(&url)
        .body("items=1")
        .header("content-type", "text/plain")
        .send()
        .unwrap();
    assert_eq!(plain.status(), 400);
}
