//! The real embed-server serving the tiny Molmo of the shared fixtures
//! (`tiny-d`): `/v1/embed` with a fixture image and prompt gives the
//! fixture's pooled vectors (prompt mean/last, generated answer), a batch of
//! mixed image sizes equals the items one by one, `/v1/embeddings` with
//! vLLM-style `messages` equals `/v1/embed`, and half an item gets 422.

use base64::Engine;
use promptlam_tests::json_vector as vector;
use promptlam_tests::{
    Server, assert_chat_turn_gives, assert_close, molmo_fixtures, post_json, safetensors_f32,
};
use serde_json::{Value, json};

/// The fixture README's float32 tolerance (`|a - b| <= 1e-4 + 1e-4·|b|`).
/// It is stated for outputs computed from the reference processor's
/// tensors; here our processor runs on the PNG too, and the
/// measured errors stay inside it (see the printed maxima).
const ATOL: f64 = 1e-4;
const RTOL: f64 = 1e-4;

/// Max `|got - want|`, asserting the fixture tolerance everywhere.
fn close(got: &[f64], want: &[f32], what: &str) -> f64 {
    assert_close(got, want, ATOL, RTOL, what)
}

struct Case {
    image_b64: String,
    prompt: String,
    /// The expected/ file with the pooled vectors.
    expected: std::path::PathBuf,
    id: String,
}

fn tiny_d_cases() -> Vec<Case> {
    let dir = molmo_fixtures();
    let cases: Value =
        serde_json::from_slice(&std::fs::read(dir.join("cases.json")).unwrap()).unwrap();
    let images = &cases["images"];
    cases["cases"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["model"] == "tiny-d")
        .map(|c| {
            let image = c["image"].as_str().unwrap();
            let file = images[image]["file"]
                .as_str()
                .map(str::to_string)
                .unwrap_or_else(|| panic!("cases.json: no file for image {image}"));
            let png = std::fs::read(dir.join(file)).unwrap();
            Case {
                image_b64: base64::engine::general_purpose::STANDARD.encode(png),
                prompt: c["prompt"].as_str().unwrap().to_string(),
                expected: dir.join(c["file"].as_str().unwrap()),
                id: c["id"].as_str().unwrap().to_string(),
            }
        })
        .collect()
}

#[test]
fn molmo_serves_the_fixture_vectors_through_both_apis() {
    let dir = molmo_fixtures();
    let server = Server::start(&[
        "--model",
        dir.join("tiny-d").to_str().unwrap(),
        "--max-batch-size",
        "4",
    ]);
    let client = reqwest::blocking::Client::new();
    let url = server.url("/v1/embed");
    let info = server.get_json("/info");
    assert_eq!(info["model"]["model_type"], "molmo");
    assert_eq!(info["model"]["promptable"], true);
    assert_eq!(info["model"]["can_generate"], true);
    assert_eq!(info["model"]["num_hidden_states"], 4);
    let cases = tiny_d_cases();
    assert_eq!(cases.len(), 9);

    // Prompt source, one item at a time: mean of layer -2 (the paper's best)
    // and the last position of layer -1.
    let mut worst = 0f64;
    let mut singles = Vec::new();
    for case in &cases {
        let item = json!([{"image": case.image_b64, "prompt": case.prompt}]);
        let (status, mean) = post_json(&client, &url, &json!({"items": item, "layer": -2}));
        assert_eq!(status, 200, "{}: {mean}", case.id);
        let got = vector(&mean["data"][0]["embedding"]);
        let want = safetensors_f32(&case.expected, "pooled.prompt.mean.L-2");
        worst = worst.max(close(&got, &want, &format!("{} mean L-2", case.id)));
        singles.push(got);

        let (status, last) = post_json(
            &client,
            &url,
            &json!({"items": item, "layer": -1, "reduce": "last"}),
        );
        assert_eq!(status, 200, "{}: {last}", case.id);
        let want = safetensors_f32(&case.expected, "pooled.prompt.last.L-1");
        let got = vector(&last["data"][0]["embedding"]);
        worst = worst.max(close(&got, &want, &format!("{} last L-1", case.id)));
    }
    println!("prompt source: max |diff| {worst:e} over 9 cases x 2");

    // A batch of all nine (three image sizes, 2 or 7 crops, 333..774 tokens)
    // equals the items one by one.
    let items: Vec<Value> = cases
        .iter()
        .map(|c| json!({"image": c.image_b64, "prompt": c.prompt}))
        .collect();
    let (status, batch) = post_json(&client, &url, &json!({"items": items, "layer": -2}));
    assert_eq!(status, 200, "{batch}");
    let mut batch_worst = 0f64;
    for (i, single) in singles.iter().enumerate() {
        let got = vector(&batch["data"][i]["embedding"]);
        for (a, b) in got.iter().zip(single) {
            assert!((a - b).abs() < 1e-5, "item {i}: {a} vs {b}");
            batch_worst = batch_worst.max((a - b).abs());
        }
    }
    println!("batch of 9 vs singles: max |diff| {batch_worst:e}");

    // The generated answer: 8 greedy tokens (the fixture's length), mean over
    // them at layer -1 and the last at layer -2.
    let mut gen_worst = 0f64;
    for case in cases.iter().step_by(4) {
        let item = json!([{"image": case.image_b64, "prompt": case.prompt}]);
        for (layer, reduce, key) in [
            (-1, "mean", "pooled.generated.mean.L-1"),
            (-2, "last", "pooled.generated.last.L-2"),
        ] {
            let (status, answer) = post_json(
                &client,
                &url,
                &json!({"items": item, "layer": layer, "reduce": reduce,
                        "source": "generated", "max_new_tokens": 8}),
            );
            assert_eq!(status, 200, "{}: {answer}", case.id);
            assert_eq!(answer["data"][0]["n_tokens"], 8);
            let got = vector(&answer["data"][0]["embedding"]);
            let want = safetensors_f32(&case.expected, key);
            gen_worst = gen_worst.max(close(&got, &want, &format!("{} {key}", case.id)));
        }
    }
    println!("generated source: max |diff| {gen_worst:e}");

    // vLLM-style chat messages give the /v1/embed vector.
    let case = &cases[3];
    assert_chat_turn_gives(&server, &case.image_b64, &case.prompt, &singles[3], 1e-6);

    // Half an item, an empty answer, or one past the model's 4096 positions
    // is refused, not a 500.
    let whole = json!({"image": case.image_b64, "prompt": case.prompt});
    let cases = [
        (
            json!({"image": case.image_b64}),
            json!({}),
            422,
            "items[0].image",
        ),
        (
            json!({"prompt": case.prompt}),
            json!({}),
            422,
            "items[0].image",
        ),
        (
            whole.clone(),
            json!({"source": "generated", "max_new_tokens": 0}),
            422,
            "max_new_tokens",
        ),
        (
            whole,
            json!({"source": "generated", "max_new_tokens": 5000}),
            422,
            "max_new_tokens",
        ),
    ];
    for (item, extra, status_want, param) in cases {
        let mut body = json!({"items": [item]});
        body.as_object_mut()
            .unwrap()
            .extend(extra.as_object().unwrap().clone());
        let (status, err) = post_json(&client, &url, &body);
        assert_eq!(status, status_want, "{err}");
        assert_eq!(err["error"]["param"], param, "{err}");
    }
}
