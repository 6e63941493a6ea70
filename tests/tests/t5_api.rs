//! A T5 encoder served end to end: embed-server on the tiny `t5` of
//! `tests/parity/make_t5.py`, prompts through `/v1/embed` and
//! `/v1/embeddings` (`input` strings), pooled from transformers' hidden
//! states (the script's references) by us here; images refused.

use promptlam_tests::{
    Server, assert_close, json_vector, png_b64, post_json, safetensors_f32, t5_models,
};
use serde_json::{Value, json};

/// The mean and the last position of `hidden_states.<layer>` of case
/// `case`, a batch row without padding, and its length.
fn reference(case: &str, layer: usize, width: usize) -> (Vec<f64>, Vec<f64>, usize) {
    let path = t5_models().join(format!("refs/{case}.safetensors"));
    let states = safetensors_f32(&path, &format!("hidden_states.{layer}"));
    let rows: Vec<Vec<f64>> = states
        .chunks_exact(width)
        .map(|r| r.iter().map(|x| f64::from(*x)).collect())
        .collect();
    let n = rows.len();
    let mean = (0..width)
        .map(|d| rows.iter().map(|r| r[d]).sum::<f64>() / n as f64)
        .collect();
    (mean, rows[n - 1].clone(), n)
}

fn post(url: &str, body: &Value) -> (u16, Value) {
    post_json(&reqwest::blocking::Client::new(), url, body)
}

fn close(a: &[f64], b: &[f64], what: &str) {
    assert_close(a, b, 1e-4, 1e-4, what);
}

#[test]
fn t5_prompts_are_embedded_through_both_endpoints() {
    let dir = t5_models();
    let server = Server::start(&["--model", dir.join("t5").to_str().unwrap()]);
    let info = server.get_json("/info");
    let model = &info["model"];
    assert_eq!(model["model_type"], "t5");
    assert_eq!(model["text_only"], true, "{info}");
    assert_eq!(model["text"]["num_hidden_states"], 4, "{info}");
    let width = model["text"]["hidden_size"].as_u64().unwrap() as usize;
    let cases: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("refs/cases.json")).unwrap())
            .unwrap();
    // The longest prompt is case 1: its row has no padding.
    let long = &cases["cases"][1];
    assert_eq!(long["case"], "t5__1");
    let prompt = long["prompt"].as_str().unwrap();

    let url = server.url("/v1/embed");
    for layer in [-1i64, 0, 2] {
        let index = layer.rem_euclid(4) as usize;
        let (mean, last, n) = reference("t5__1", index, width);
        let (status, out) = post(
            &url,
            &json!({"items": [{"prompt": prompt}], "outputs": [
                {"layer": layer, "reduce": "mean"}, {"layer": layer, "reduce": "last"}]}),
        );
        assert_eq!(status, 200, "{out}");
        assert_eq!(out["data"][0]["n_tokens"], n, "{out}");
        close(
            &json_vector(&out["data"][0]["embeddings"][0]),
            &mean,
            "mean",
        );
        close(
            &json_vector(&out["data"][0]["embeddings"][1]),
            &last,
            "last",
        );
    }

    // `/v1/embeddings` gives what `/v1/embed` gives, for a batch of strings.
    let short = cases["cases"][0]["prompt"].as_str().unwrap();
    let (status, native) = post(
        &url,
        &json!({"items": [{"prompt": short}, {"prompt": prompt}], "layer": -1, "normalize": true}),
    );
    assert_eq!(status, 200, "{native}");
    let (status, openai) = post(
        &server.url("/v1/embeddings"),
        &json!({"input": [short, prompt], "layer": -1, "normalize": true}),
    );
    assert_eq!(status, 200, "{openai}");
    for i in 0..2 {
        let a = json_vector(&native["data"][i]["embedding"]);
        let b = json_vector(&openai["data"][i]["embedding"]);
        close(&a, &b, "openai vs native");
    }
    assert!(
        openai["usage"]["prompt_tokens"].as_u64().unwrap() > 0,
        "{openai}"
    );

    let (status, err) = post(
        &url,
        &json!({"items": [{"image": png_b64(8, 8, 1), "prompt": short}], "layer": -1}),
    );
    assert_eq!(status, 422, "{err}");
    assert_eq!(err["error"]["param"], "items[0].image", "{err}");
    assert!(
        err["error"]["message"]
            .as_str()
            .unwrap()
            .contains("text-only"),
        "{err}"
    );
}
