//! The real embed-server serving the tiny Qwen-VL checkpoints of
//! `tests/parity/make_qwen_vl.py`: `/v1/embed` gives transformers' pooled
//! vectors (prompt mean/last of layer -2, the greedy answer's mean), several
//! outputs of one request equal separate requests, a batch of mixed image
//! sizes equals the items one by one, `/v1/embeddings` with chat messages
//! equals `/v1/embed`, and a LoRA adapter folder serves its merged model and
//! says so in `/info`.

use base64::Engine;
use promptlam_tests::json_vector as vector;
use promptlam_tests::{Server, qwen_vl_models, safetensors_f32};
use serde_json::{Value, json};

const ATOL: f64 = 1e-4;
const RTOL: f64 = 1e-4;
const FOCUS: &str =
    "Do not describe background features. Focus on the robot arm and the drawer handle.";
const DOING: &str = "What is the robot doing?";

fn post(client: &reqwest::blocking::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = client.post(url).json(body).send().unwrap();
    let status = r.status().as_u16();
    (status, r.json().unwrap())
}

fn assert_close(got: &[f64], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: width");
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        let b = f64::from(*b);
        assert!(
            (a - b).abs() <= ATOL + RTOL * b.abs(),
            "{what}[{i}]: {a} vs {b}"
        );
    }
}

fn image_b64(name: &str) -> String {
    let png = std::fs::read(qwen_vl_models().join(format!("{name}.png"))).unwrap();
    base64::engine::general_purpose::STANDARD.encode(png)
}

fn refs(case: &str) -> std::path::PathBuf {
    qwen_vl_models()
        .join("refs")
        .join(format!("{case}.safetensors"))
}

/// Mean over the generated positions of a reference `generated.<layer>`.
fn generated_mean(case: &str, layer: usize, width: usize) -> Vec<f32> {
    let rows = safetensors_f32(&refs(case), &format!("generated.{layer}"));
    let n = rows.len() / width;
    (0..width)
        .map(|j| (0..n).map(|i| rows[i * width + j]).sum::<f32>() / n as f32)
        .collect()
}

#[test]
fn qwen2_5_vl_serves_transformers_vectors_through_both_apis() {
    let models = qwen_vl_models();
    let server = Server::start(&[
        "--model",
        models.join("qwen2_5_vl").to_str().unwrap(),
        "--max-batch-size",
        "4",
    ]);
    let client = reqwest::blocking::Client::new();
    let url = server.url("/v1/embed");
    let info = server.get_json("/info");
    assert_eq!(info["model"]["model_type"], "qwen2_5_vl");
    assert_eq!(info["model"]["promptable"], true);
    assert_eq!(info["model"]["can_generate"], true);
    assert_eq!(info["model"]["num_hidden_states"], 4);
    let width = info["model"]["hidden_size"].as_u64().unwrap() as usize;

    let mut singles = Vec::new();
    for image in ["frame", "wide", "big"] {
        let item = json!([{"image": image_b64(image), "prompt": FOCUS}]);
        let case = format!("qwen2_5_vl__{image}__focus");
        let (status, mean) = post(&client, &url, &json!({"items": item, "layer": -2}));
        assert_eq!(status, 200, "{case}: {mean}");
        let got = vector(&mean["data"][0]["embedding"]);
        assert_close(
            &got,
            &safetensors_f32(&refs(&case), "mean"),
            &format!("{case} mean"),
        );
        singles.push(got);
        let (status, last) = post(
            &client,
            &url,
            &json!({"items": item, "layer": -2, "reduce": "last"}),
        );
        assert_eq!(status, 200, "{case}: {last}");
        let got = vector(&last["data"][0]["embedding"]);
        assert_close(
            &got,
            &safetensors_f32(&refs(&case), "last"),
            &format!("{case} last"),
        );
    }

    // Mixed image sizes in one batch equal the items one by one.
    let items: Vec<Value> = ["frame", "wide", "big"]
        .iter()
        .map(|i| json!({"image": image_b64(i), "prompt": FOCUS}))
        .collect();
    let (status, batch) = post(&client, &url, &json!({"items": items, "layer": -2}));
    assert_eq!(status, 200, "{batch}");
    for (i, single) in singles.iter().enumerate() {
        let got = vector(&batch["data"][i]["embedding"]);
        for (a, b) in got.iter().zip(single) {
            assert!((a - b).abs() < 1e-5, "item {i}: {a} vs {b}");
        }
    }

    // The greedy answer, and both sources from one request.
    let item = json!([{"image": image_b64("frame"), "prompt": DOING}]);
    let case = "qwen2_5_vl__frame__doing";
    let (status, answer) = post(
        &client,
        &url,
        &json!({"items": item, "layer": -1, "source": "generated", "max_new_tokens": 6}),
    );
    assert_eq!(status, 200, "{answer}");
    assert_eq!(answer["data"][0]["n_tokens"], 6);
    let generated = vector(&answer["data"][0]["embedding"]);
    assert_close(
        &generated,
        &generated_mean(case, 3, width),
        "generated mean L-1",
    );
    let (status, both) = post(
        &client,
        &url,
        &json!({"items": item, "max_new_tokens": 6, "outputs": [
            {"layer": -2, "source": "prompt", "reduce": "mean"},
            {"layer": -1, "source": "generated", "reduce": "mean"},
        ]}),
    );
    assert_eq!(status, 200, "{both}");
    let prompt_mean = vector(&both["data"][0]["embeddings"][0]);
    assert_close(
        &prompt_mean,
        &safetensors_f32(&refs(case), "mean"),
        "outputs[0]",
    );
    let from_outputs = vector(&both["data"][0]["embeddings"][1]);
    for (a, b) in from_outputs.iter().zip(&generated) {
        assert!(
            (a - b).abs() < 1e-6,
            "outputs[1] vs a separate request: {a} vs {b}"
        );
    }

    // Chat messages on the OpenAI-style route give the /v1/embed vector.
    let (status, chat) = post(
        &client,
        &server.url("/v1/embeddings"),
        &json!({
            "messages": [{"role": "user", "content": [
                {"type": "image_url",
                 "image_url": {"url": format!("data:image/png;base64,{}", image_b64("frame"))}},
                {"type": "text", "text": FOCUS},
            ]}],
            "layer": -2,
        }),
    );
    assert_eq!(status, 200, "{chat}");
    let got = vector(&chat["data"][0]["embedding"]);
    for (a, b) in got.iter().zip(&singles[0]) {
        assert!(
            (a - b).abs() < 1e-6,
            "/v1/embeddings vs /v1/embed: {a} vs {b}"
        );
    }

    // An image alone is refused; a too-thin image is a 400, not a panic.
    let (status, err) = post(
        &client,
        &url,
        &json!({"items": [{"image": image_b64("frame")}]}),
    );
    assert_eq!(status, 422, "{err}");
    let thin = promptlam_tests::png_b64(1, 400, 3);
    let (status, err) = post(
        &client,
        &url,
        &json!({"items": [{"image": thin, "prompt": FOCUS}]}),
    );
    assert_eq!(status, 400, "{err}");
    assert!(
        err["error"]["message"].as_str().unwrap().contains("thin"),
        "{err}"
    );
}

#[test]
fn a_lora_adapter_folder_serves_the_merged_model() {
    let models = qwen_vl_models();
    let server = Server::start(&["--model", models.join("lora").to_str().unwrap()]);
    let info = server.get_json("/info");
    assert_eq!(info["model"]["model_type"], "qwen2_vl");
    assert_eq!(info["model"]["lora"]["base_model"], "../qwen2_vl");
    assert_eq!(info["model"]["lora"]["merged_modules"], 14);
    let client = reqwest::blocking::Client::new();
    for image in ["frame", "wide"] {
        let (status, body) = post(
            &client,
            &server.url("/v1/embed"),
            &json!({"items": [{"image": image_b64(image), "prompt": FOCUS}], "layer": -2}),
        );
        assert_eq!(status, 200, "{body}");
        let case = format!("lora__{image}__focus");
        let got = vector(&body["data"][0]["embedding"]);
        assert_close(&got, &safetensors_f32(&refs(&case), "mean"), &case);
    }
}
