//! The real embed-server serving the tiny Qwen-VL checkpoints of
//! `tests/parity/make_qwen_vl.py`: `/v1/embed` gives transformers' pooled
//! vectors (prompt mean/last of layer -2, the greedy answer's mean), several
//! outputs of one request equal separate requests, a batch of mixed image
//! sizes equals the items one by one, `/v1/embeddings` with chat messages
//! equals `/v1/embed`, and a LoRA adapter folder serves its merged model and
//! says so in `/info`.

use promptlam_tests::json_vector as vector;
use promptlam_tests::{
    ChatFixtures, DOING_PROMPT, FOCUS_PROMPT, Server, assert_chat_turn_gives, assert_close,
    post_json, qwen_vl_models, safetensors_f32,
};
use serde_json::{Value, json};

const ATOL: f64 = 1e-4;
const RTOL: f64 = 1e-4;

/// `|got - want| <= ATOL + RTOL·|want|` everywhere.
fn close<W: Copy + Into<f64>>(got: &[f64], want: &[W], what: &str) {
    assert_close(got, want, ATOL, RTOL, what);
}

fn fixtures() -> ChatFixtures {
    ChatFixtures(qwen_vl_models())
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
        let item = json!([{"image": fixtures().image_b64(image), "prompt": FOCUS_PROMPT}]);
        let case = format!("qwen2_5_vl__{image}__focus");
        let (status, mean) = post_json(&client, &url, &json!({"items": item, "layer": -2}));
        assert_eq!(status, 200, "{case}: {mean}");
        let got = vector(&mean["data"][0]["embedding"]);
        close(
            &got,
            &safetensors_f32(&fixtures().refs(&case), "mean"),
            &format!("{case} mean"),
        );
        singles.push(got);
        let (status, last) = post_json(
            &client,
            &url,
            &json!({"items": item, "layer": -2, "reduce": "last"}),
        );
        assert_eq!(status, 200, "{case}: {last}");
        let got = vector(&last["data"][0]["embedding"]);
        close(
            &got,
            &safetensors_f32(&fixtures().refs(&case), "last"),
            &format!("{case} last"),
        );
    }

    // Mixed image sizes in one batch equal the items one by one.
    let items: Vec<Value> = ["frame", "wide", "big"]
        .iter()
        .map(|i| json!({"image": fixtures().image_b64(i), "prompt": FOCUS_PROMPT}))
        .collect();
    let (status, batch) = post_json(&client, &url, &json!({"items": items, "layer": -2}));
    assert_eq!(status, 200, "{batch}");
    for (i, single) in singles.iter().enumerate() {
        let got = vector(&batch["data"][i]["embedding"]);
        for (a, b) in got.iter().zip(single) {
            assert!((a - b).abs() < 1e-5, "item {i}: {a} vs {b}");
        }
    }

    // The greedy answer, and both sources from one request.
    let item = json!([{"image": fixtures().image_b64("frame"), "prompt": DOING_PROMPT}]);
    let case = "qwen2_5_vl__frame__doing";
    let (status, answer) = post_json(
        &client,
        &url,
        &json!({"items": item, "layer": -1, "source": "generated", "max_new_tokens": 6}),
    );
    assert_eq!(status, 200, "{answer}");
    assert_eq!(answer["data"][0]["n_tokens"], 6);
    let generated = vector(&answer["data"][0]["embedding"]);
    close(
        &generated,
        &fixtures().generated_mean(case, 3, width),
        "generated mean L-1",
    );
    let (status, both) = post_json(
        &client,
        &url,
        &json!({"items": item, "max_new_tokens": 6, "outputs": [
            {"layer": -2, "source": "prompt", "reduce": "mean"},
            {"layer": -1, "source": "generated", "reduce": "mean"},
        ]}),
    );
    assert_eq!(status, 200, "{both}");
    let prompt_mean = vector(&both["data"][0]["embeddings"][0]);
    close(
        &prompt_mean,
        &safetensors_f32(&fixtures().refs(case), "mean"),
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
    assert_chat_turn_gives(
        &server,
        &fixtures().image_b64("frame"),
        FOCUS_PROMPT,
        &singles[0],
        1e-6,
    );

    // An image alone is refused; a too-thin image is a 400, not a panic.
    let (status, err) = post_json(
        &client,
        &url,
        &json!({"items": [{"image": fixtures().image_b64("frame")}]}),
    );
    assert_eq!(status, 422, "{err}");
    let thin = promptlam_tests::png_b64(1, 400, 3);
    let (status, err) = post_json(
        &client,
        &url,
        &json!({"items": [{"image": thin, "prompt": FOCUS_PROMPT}]}),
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
        let (status, body) = post_json(
            &client,
            &server.url("/v1/embed"),
            &json!({"items": [{"image": fixtures().image_b64(image), "prompt": FOCUS_PROMPT}], "layer": -2}),
        );
        assert_eq!(status, 200, "{body}");
        let case = format!("lora__{image}__focus");
        let got = vector(&body["data"][0]["embedding"]);
        close(
            &got,
            &safetensors_f32(&fixtures().refs(&case), "mean"),
            &case,
        );
    }
}
