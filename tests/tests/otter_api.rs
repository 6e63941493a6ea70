//! `source: otter` end to end: embed-server on the tiny CLIP of
//! `tests/parity/make_otter.py`, OTTER's text-aware features of an image
//! with its prompt through `/v1/embed` and `/v1/embeddings` (a chat message
//! with an image and text), against the script's reference vectors, and the
//! requests that cannot have them refused with the field at fault.

use promptlam_tests::{
    Server, assert_close, file_b64, json_vector, otter_models, post_json, safetensors_f32,
    tiny_models,
};
use serde_json::{Value, json};

fn post(url: &str, body: &Value) -> (u16, Value) {
    post_json(&reqwest::blocking::Client::new(), url, body)
}

fn image_b64(name: &str) -> String {
    file_b64(&otter_models().join(format!("{name}.png")))
}

/// `|a - b| <= tol + tol·|b|` everywhere.
fn close(a: &[f64], b: &[f32], tol: f64, what: &str) {
    assert_close(a, b, tol, tol, what);
}

const TASK: &str = "Focus on the robot arm and the drawer handle.";

#[test]
fn otter_features_come_back_through_both_endpoints() {
    let dir = otter_models();
    let server = Server::start(&["--model", dir.join("clip").to_str().unwrap()]);
    let info = server.get_json("/info");
    let otter = &info["model"]["otter"];
    assert_eq!(otter["projection_dim"], 16, "{info}");
    assert_eq!(otter["text_tokens"], 15, "{info}");
    let url = server.url("/v1/embed");
    let refs =
        |case: &str| safetensors_f32(&dir.join(format!("refs/{case}.safetensors")), "pooled");

    let body = json!({
        "items": [
            {"image": image_b64("wide"), "prompt": TASK},
            {"image": image_b64("tall"), "prompt": "Hi"},
        ],
        "layer": -1, "source": "otter",
    });
    let (status, out) = post(&url, &body);
    assert_eq!(status, 200, "{out}");
    assert_eq!(out["hidden_size"], 16);
    assert_eq!(out["data"][0]["n_tokens"], 15);
    close(
        &json_vector(&out["data"][0]["embedding"]),
        &refs("wide__task"),
        1e-4,
        "wide",
    );
    close(
        &json_vector(&out["data"][1]["embedding"]),
        &refs("tall__short"),
        1e-4,
        "tall",
    );

    // Normalised, and as one of several outputs.
    let (status, both) = post(
        &url,
        &json!({
            "items": [{"image": image_b64("wide"), "prompt": TASK}],
            "outputs": [{"layer": -1, "source": "otter"}, {"layer": -1, "source": "otter", "normalize": true}],
        }),
    );
    assert_eq!(status, 200, "{both}");
    let raw = json_vector(&both["data"][0]["embeddings"][0]);
    let unit = json_vector(&both["data"][0]["embeddings"][1]);
    let norm = raw.iter().map(|x| x * x).sum::<f64>().sqrt();
    for (r, u) in raw.iter().zip(&unit) {
        assert!((r / norm - u).abs() < 1e-6, "{raw:?} {unit:?}");
    }

    // The OpenAI route: one chat message, its image with its text.
    let data_uri = format!("data:image/png;base64,{}", image_b64("gray"));
    let (status, chat) = post(
        &server.url("/v1/embeddings"),
        &json!({
            "messages": [{"role": "user", "content": [
                {"type": "image_url", "image_url": {"url": data_uri}},
                {"type": "text", "text": TASK},
            ]}],
            "layer": -1, "source": "otter",
        }),
    );
    assert_eq!(status, 200, "{chat}");
    close(
        &json_vector(&chat["data"][0]["embedding"]),
        &refs("gray__task"),
        1e-4,
        "chat",
    );

    // What cannot be OTTER features is refused, naming the field.
    let item = json!({"image": image_b64("wide"), "prompt": TASK});
    let refused = [
        (
            json!({"items": [{"image": image_b64("wide")}], "layer": -1, "source": "otter"}),
            "items[0].prompt",
            "needs an image and a prompt",
        ),
        (
            json!({"items": [{"prompt": TASK}], "layer": -1, "source": "otter"}),
            "items[0].image",
            "needs an image and a prompt",
        ),
        (
            json!({"items": [item], "source": "otter"}),
            "layer",
            "last layer",
        ),
        (
            json!({"items": [item], "layer": -1, "source": "otter", "reduce": "last"}),
            "reduce",
            "reduce=mean",
        ),
        (
            json!({"items": [item], "layer": -1}),
            "items[0].prompt",
            "source=otter",
        ),
        (
            json!({"items": [item], "outputs": [{"layer": -1, "source": "otter"}, {"layer": -1}]}),
            "outputs[1].source",
            "separate requests",
        ),
    ];
    for (body, param, why) in refused {
        let (status, err) = post(&url, &body);
        assert_eq!(status, 422, "{body}: {err}");
        assert_eq!(err["error"]["param"], param, "{err}");
        let message = err["error"]["message"].as_str().unwrap();
        assert!(message.contains(why), "{message}");
    }
}

#[test]
fn models_without_otter_features_refuse_them() {
    let tiny = tiny_models();
    for model in ["siglip", "clip_vision"] {
        let server = Server::start(&["--model", tiny.join(model).to_str().unwrap()]);
        assert!(server.get_json("/info")["model"].get("otter").is_none());
        let (status, err) = post(
            &server.url("/v1/embed"),
            &json!({"items": [{"image": promptlam_tests::png_b64(24, 24, 3), "prompt": TASK}], "layer": -1, "source": "otter"}),
        );
        assert_eq!(status, 422, "{model}: {err}");
        assert_eq!(err["error"]["param"], "source", "{err}");
        let message = err["error"]["message"].as_str().unwrap();
        assert!(
            message.contains("CLIP checkpoint with both towers"),
            "{message}"
        );
    }
}
