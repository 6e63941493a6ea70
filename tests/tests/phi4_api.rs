//! The real embed-server serving the tiny Phi-4-multimodal checkpoint of
//! `tests/parity/make_phi4_mm.py` in both layouts: `/v1/embed` gives
//! transformers' pooled vectors (prompt mean/last of layer -2, the greedy
//! answer's mean) with the vision LoRA merged, the hub layout gives the same
//! vectors, a batch of mixed image sizes equals the items one by one, and
//! `/v1/embeddings` with chat messages equals `/v1/embed`.

use promptlam_tests::json_vector as vector;
use promptlam_tests::{
    ChatFixtures, DOING_PROMPT, FOCUS_PROMPT, Server, assert_chat_turn_gives, assert_close,
    phi4_mm_models, post_json, safetensors_f32,
};
use serde_json::{Value, json};

const ATOL: f64 = 1e-4;
const RTOL: f64 = 1e-4;

/// `|got - want| <= ATOL + RTOL·|want|` everywhere.
fn close<W: Copy + Into<f64>>(got: &[f64], want: &[W], what: &str) {
    assert_close(got, want, ATOL, RTOL, what);
}

fn fixtures() -> ChatFixtures {
    ChatFixtures(phi4_mm_models())
}

/// Prompt means of layer -2 of the test images, checked against the
/// reference; the first image's vector is returned with the others.
fn check_means(server: &Server, images: &[&str]) -> Vec<Vec<f64>> {
    let client = reqwest::blocking::Client::new();
    let url = server.url("/v1/embed");
    images
        .iter()
        .map(|image| {
            let item = json!([{"image": fixtures().image_b64(image), "prompt": FOCUS_PROMPT}]);
            let case = format!("{image}__focus");
            let (status, mean) = post_json(&client, &url, &json!({"items": item, "layer": -2}));
            assert_eq!(status, 200, "{case}: {mean}");
            let got = vector(&mean["data"][0]["embedding"]);
            close(
                &got,
                &safetensors_f32(&fixtures().refs(&case), "mean"),
                &format!("{case} mean"),
            );
            got
        })
        .collect()
}

#[test]
fn phi4_multimodal_serves_transformers_vectors_in_both_layouts() {
    let models = phi4_mm_models();
    let images = ["frame", "wide", "grid"];
    let server = Server::start(&[
        "--model",
        models.join("native").to_str().unwrap(),
        "--max-batch-size",
        "4",
    ]);
    let client = reqwest::blocking::Client::new();
    let url = server.url("/v1/embed");
    let info = server.get_json("/info");
    assert_eq!(info["model"]["model_type"], "phi4_multimodal");
    assert_eq!(info["model"]["promptable"], true);
    assert_eq!(info["model"]["can_generate"], true);
    assert_eq!(info["model"]["num_hidden_states"], 4);
    assert_eq!(info["model"]["lora"]["merged_modules"], 12);
    let width = info["model"]["hidden_size"].as_u64().unwrap() as usize;
    let singles = check_means(&server, &images);

    // The last position of layer -2.
    let item = json!([{"image": fixtures().image_b64("grid"), "prompt": FOCUS_PROMPT}]);
    let (status, last) = post_json(
        &client,
        &url,
        &json!({"items": item, "layer": -2, "reduce": "last"}),
    );
    assert_eq!(status, 200, "{last}");
    close(
        &vector(&last["data"][0]["embedding"]),
        &safetensors_f32(&fixtures().refs("grid__focus"), "last"),
        "grid last",
    );

    // Mixed image sizes in one batch equal the items one by one.
    let items: Vec<Value> = images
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

    // The greedy answer (EOS or the limit).
    let item = json!([{"image": fixtures().image_b64("frame"), "prompt": DOING_PROMPT}]);
    let (status, answer) = post_json(
        &client,
        &url,
        &json!({"items": item, "layer": -1, "source": "generated", "max_new_tokens": 6}),
    );
    assert_eq!(status, 200, "{answer}");
    let generated_ids =
        safetensors_f32(&fixtures().refs("frame__doing"), "generated.0").len() / width;
    assert_eq!(answer["data"][0]["n_tokens"], generated_ids);
    close(
        &vector(&answer["data"][0]["embedding"]),
        &fixtures().generated_mean("frame__doing", 3, width),
        "generated mean L-1",
    );

    // Chat messages on the OpenAI-style route give the /v1/embed vector.
    assert_chat_turn_gives(
        &server,
        &fixtures().image_b64("frame"),
        FOCUS_PROMPT,
        &singles[0],
        1e-6,
    );

    // An extreme aspect ratio is a 400, not a panic.
    let thin = promptlam_tests::png_b64(2000, 4, 3);
    let (status, err) = post_json(
        &client,
        &url,
        &json!({"items": [{"image": thin, "prompt": FOCUS_PROMPT}]}),
    );
    assert_eq!(status, 400, "{err}");
    drop(server);

    // The hub's main-branch layout of the same weights.
    let hub = Server::start(&["--model", models.join("hub").to_str().unwrap()]);
    let info = hub.get_json("/info");
    assert_eq!(info["model"]["model_type"], "phi4mm");
    assert_eq!(info["model"]["lora"]["merged_modules"], 12);
    let from_hub = check_means(&hub, &images);
    for (a, b) in from_hub.iter().flatten().zip(singles.iter().flatten()) {
        assert!((a - b).abs() < 1e-6, "hub vs native layout: {a} vs {b}");
    }
}
