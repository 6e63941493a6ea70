//! The real embed-server with a tiny random-weight model (made by
//! `tests/parity/make_tiny_models.py` with transformers): `/v1/embed`
//! answers in item order, batches equal singles, and bad input gets the JSON
//! envelope with the field at fault.

use base64::Engine;
use promptlam_tests::json_vector as vector;
use promptlam_tests::{Server, png_b64, png_bytes, tiny_models};
use serde_json::{Value, json};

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

    let info = server.get_json("/info");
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
    let png = png_bytes(40, 30, 1);
    let truncated = base64::engine::general_purpose::STANDARD.encode(&png[..png.len() / 2]);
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
            "items[0].image",
        ),
        (json!({"items": []}), 400, "items"),
        // `outputs` holds 1 to 32 (checked once, by the service).
        (
            json!({"items": [{"image": images[0]}], "outputs": []}),
            400,
            "outputs",
        ),
        (
            json!({"items": [{"image": images[0]}], "outputs": vec![json!({"layer": -1}); 33]}),
            400,
            "outputs",
        ),
        (
            // A PNG cut in half: corrupt, not a crash.
            json!({"items": [{"image": truncated}]}),
            400,
            "items[0].image",
        ),
        (
            json!({"items": [{"image": format!("data:text/plain;base64,{}", images[0])}]}),
            400,
            "items[0].image",
        ),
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

fn assert_close(a: &[f64], b: &[f64], tol: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let worst = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(worst < tol, "{what}: max abs difference {worst}");
}

#[test]
fn multipart_order_independence_timings_and_metrics() {
    let models = tiny_models();
    let server = Server::start(&["--model", models.join("dinov2").to_str().unwrap()]);
    let client = reqwest::blocking::Client::new();
    let url = server.url("/v1/embed");
    let pngs = [
        png_bytes(40, 30, 1),
        png_bytes(23, 57, 2),
        png_bytes(64, 64, 3),
    ];
    let b64: Vec<String> = pngs
        .iter()
        .map(|p| base64::engine::general_purpose::STANDARD.encode(p))
        .collect();

    let r = client
        .post(&url)
        .json(&json!({"items": b64.iter().map(|i| json!({"image": i})).collect::<Vec<_>>(), "reduce": "last"}))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    for header in [
        "x-preprocess-time-ms",
        "x-queue-time-ms",
        "x-inference-time-ms",
        "x-total-time-ms",
    ] {
        let v: f64 = r.headers()[header].to_str().unwrap().parse().unwrap();
        assert!(v >= 0.0, "{header}");
    }
    let forward: Value = r.json().unwrap();

    // Reversed order gives the same vector per image.
    let (status, reversed) = post(
        &client,
        &url,
        &json!({"items": b64.iter().rev().map(|i| json!({"image": i})).collect::<Vec<_>>(), "reduce": "last"}),
    );
    assert_eq!(status, 200);
    for i in 0..3 {
        assert_close(
            &vector(&forward["data"][i]["embedding"]),
            &vector(&reversed["data"][2 - i]["embedding"]),
            1e-5,
            "reversed batch",
        );
    }

    // The same request as multipart/form-data with raw image parts.
    let mut form = reqwest::blocking::multipart::Form::new().text("reduce", "last");
    for (i, png) in pngs.iter().enumerate() {
        form = form
            .part(
                "image",
                reqwest::blocking::multipart::Part::bytes(png.clone())
                    .file_name(format!("frame{i}.png"))
                    .mime_str("image/png")
                    .unwrap(),
            )
            .text("id", format!("f{i}"));
    }
    let r = client.post(&url).multipart(form).send().unwrap();
    assert_eq!(r.status(), 200);
    let multipart: Value = r.json().unwrap();
    for i in 0..3 {
        assert_eq!(multipart["data"][i]["id"], format!("f{i}"));
        assert_close(
            &vector(&forward["data"][i]["embedding"]),
            &vector(&multipart["data"][i]["embedding"]),
            1e-6,
            "multipart",
        );
    }
    let bad = reqwest::blocking::multipart::Form::new().text("colour", "blue");
    let r = client.post(&url).multipart(bad).send().unwrap();
    assert_eq!(r.status(), 400);
    let err: Value = r.json().unwrap();
    assert_eq!(err["error"]["param"], "colour", "{err}");

    let metrics = client
        .get(server.url("/metrics"))
        .send()
        .unwrap()
        .text()
        .unwrap();
    for needle in [
        "embed_server_requests_total{route=\"/v1/embed\",status=\"200\"} 3",
        "embed_server_requests_total{route=\"/v1/embed\",status=\"400\"} 1",
        "embed_server_request_failures_total{type=\"invalid_request\"} 1",
        "embed_server_items_total 9",
        "embed_server_queue_size 0",
    ] {
        assert!(
            metrics.lines().any(|l| l == needle),
            "no `{needle}` in\n{metrics}"
        );
    }
    assert!(metrics.contains("embed_server_batch_duration_seconds_count"));
}

#[test]
fn clip_text_tower_pads_invariantly_and_refuses_long_prompts() {
    let models = tiny_models();
    let server = Server::start(&["--model", models.join("clip").to_str().unwrap()]);
    let client = reqwest::blocking::Client::new();
    let url = server.url("/v1/embed");
    let info = server.get_json("/info");
    let text_width = info["model"]["text"]["hidden_size"].as_u64().unwrap();
    let short = "the robot arm";
    let long = "focus on the robot arm and the drawer handle";

    let (status, alone) = post(
        &client,
        &url,
        &json!({"items": [{"prompt": short}], "layer": -1, "reduce": "last"}),
    );
    assert_eq!(status, 200, "{alone}");
    assert_eq!(alone["hidden_size"], text_width);
    assert!(alone["usage"]["prompt_tokens"].as_u64().unwrap() > 0);
    // Beside a longer prompt, the short one is padded: same vector.
    let (status, padded) = post(
        &client,
        &url,
        &json!({"items": [{"prompt": long}, {"prompt": short}], "layer": -1, "reduce": "last"}),
    );
    assert_eq!(status, 200, "{padded}");
    assert!(
        padded["data"][0]["n_tokens"].as_u64() > padded["data"][1]["n_tokens"].as_u64(),
        "{padded:?}"
    );
    assert_close(
        &vector(&alone["data"][0]["embedding"]),
        &vector(&padded["data"][1]["embedding"]),
        1e-5,
        "padded text",
    );
    for reduce in ["mean", "last"] {
        let (_, a) = post(
            &client,
            &url,
            &json!({"items": [{"prompt": short}], "reduce": reduce}),
        );
        let (_, b) = post(
            &client,
            &url,
            &json!({"items": [{"prompt": short}, {"prompt": long}], "reduce": reduce}),
        );
        assert_close(
            &vector(&a["data"][0]["embedding"]),
            &vector(&b["data"][0]["embedding"]),
            1e-5,
            reduce,
        );
    }

    let too_long = "the robot arm is opening the window ".repeat(10);
    let (status, err) = post(&client, &url, &json!({"items": [{"prompt": too_long}]}));
    assert_eq!(status, 422, "{err}");
    assert_eq!(err["error"]["param"], "items[0].prompt");
    assert!(err["error"]["message"].as_str().unwrap().contains("tokens"));

    // Image and text vectors of this model differ in width: one request, one width.
    if info["model"]["hidden_size"].as_u64() != Some(text_width) {
        let (status, err) = post(
            &client,
            &url,
            &json!({"items": [{"prompt": short}, {"image": png_b64(20, 20, 1)}]}),
        );
        assert_eq!(status, 422, "{err}");
    }
}
