//! The real embed-server serving the tiny LLaVA-family checkpoints of
//! `tests/parity/make_llava.py` (`llava_next` with CLIP + Mistral, and
//! `llava_onevision` with SigLIP + Qwen2) and `tests/parity/make_pixtral.py`
//! (`llava` with Pixtral + Mistral): `/v1/embed` with an image and a
//! prompt gives the mean of transformers' hidden states at layer -2 over the
//! prompt positions and over a greedy answer's positions, and a batch of two
//! image sizes equals the items one by one.

use std::path::Path;

use promptlam_tests::json_vector as vector;
use promptlam_tests::{
    Server, assert_close, copy_dir, file_b64, llava_models, mean_rows, pixtral_models,
    workspace_root,
};
use serde_json::{Value, json};

const ATOL: f64 = 1e-4;
const RTOL: f64 = 1e-4;

/// Max `|got - want|`, asserting the tolerance everywhere.
fn close(got: &[f64], want: &[f64], what: &str) -> f64 {
    assert_close(got, want, ATOL, RTOL, what)
}

#[test]
fn llava_models_serve_transformers_hidden_states() {
    serve_and_compare(&llava_models(), &["llava_next-mistral", "llava_onevision"]);
}

#[test]
fn pixtral_serves_transformers_hidden_states() {
    serve_and_compare(&pixtral_models(), &["pixtral-hub"]);
}

/// LLaVA-OneVision's released template, with the `{% generation %}` tags
/// transformers uses for assistant masks, in `tokenizer_config.json` (as
/// hub checkpoints carry it): the server starts (it used to stop with
/// "unknown statement generation") and embeds exactly as with the same
/// template without the tags.
#[test]
fn a_onevision_checkpoint_with_generation_tags_in_its_tokenizer_config_serves() {
    let template_file = workspace_root()
        .join("embed-server/tests/data/chat_templates/llava-onevision/chat_template.json");
    let released: Value = serde_json::from_slice(&std::fs::read(template_file).unwrap()).unwrap();
    let tagged = released["chat_template"].as_str().unwrap().to_string();
    assert!(tagged.contains("{% generation %}"));
    let untagged = tagged
        .replace("{% generation %}", "")
        .replace("{% endgeneration %}", "");
    let dir = llava_models();
    let image = file_b64(&dir.join("wide.png"));
    let mut embeddings = Vec::new();
    for (name, template) in [("tagged", &tagged), ("untagged", &untagged)] {
        let model =
            std::env::temp_dir().join(format!("promptlam-onevision-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&model);
        copy_dir(&dir.join("llava_onevision"), &model);
        for file in ["chat_template.json", "chat_template.jinja"] {
            let _ = std::fs::remove_file(model.join(file));
        }
        let config_path = model.join("tokenizer_config.json");
        let mut config: Value = std::fs::read(&config_path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_else(|| json!({}));
        config["chat_template"] = json!(template);
        std::fs::write(&config_path, serde_json::to_vec_pretty(&config).unwrap()).unwrap();

        let server = Server::start(&["--model", model.to_str().unwrap()]);
        assert_eq!(server.get_json("/info")["model"]["promptable"], true);
        let client = reqwest::blocking::Client::new();
        let r = client
            .post(server.url("/v1/embed"))
            .json(&json!({"items": [{"image": image, "prompt": "Focus on the arm."}]}))
            .send()
            .unwrap();
        assert_eq!(r.status().as_u16(), 200, "{name}");
        let body: Value = r.json().unwrap();
        embeddings.push(vector(&body["data"][0]["embedding"]));
        drop(server);
        let _ = std::fs::remove_dir_all(&model);
    }
    assert!(!embeddings[0].is_empty());
    assert_eq!(embeddings[0], embeddings[1]);
}

/// Each of `models` (folders of `dir`) served: its wide and tall cases, as
/// prompts and as greedy answers, and the two images in one batch.
fn serve_and_compare(dir: &Path, models: &[&str]) {
    let cases: Value =
        serde_json::from_slice(&std::fs::read(dir.join("refs/cases.json")).unwrap()).unwrap();
    let max_new_tokens = cases["max_new_tokens"].as_u64().unwrap();
    let client = reqwest::blocking::Client::new();
    for &folder in models {
        let model = folder.trim_end_matches("-hub");
        let server = Server::start(&["--model", dir.join(folder).to_str().unwrap()]);
        let info = server.get_json("/info");
        let width = info["model"]["hidden_size"].as_u64().unwrap() as usize;
        let layers = info["model"]["num_hidden_states"].as_u64().unwrap() as usize;
        let url = server.url("/v1/embed");
        let mut singles = Vec::new();
        let mut worst = 0f64;
        for case in cases["cases"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| c["model"] == model && (c["image"] == "wide" || c["image"] == "tall"))
        {
            let refs = dir.join(format!(
                "refs/{}.safetensors",
                case["case"].as_str().unwrap()
            ));
            let item = json!({
                "image": file_b64(&dir.join(format!("{}.png", case["image"].as_str().unwrap()))),
                "prompt": case["prompt"],
            });
            let body = json!({"items": [item.clone()], "layer": -2});
            let r: Value = client
                .post(&url)
                .json(&body)
                .send()
                .unwrap()
                .json()
                .unwrap();
            let got = vector(&r["data"][0]["embedding"]);
            let want = mean_rows(&refs, &format!("hidden_states.{}", layers - 2), width);
            worst = worst.max(close(&got, &want, &format!("{model} prompt")));
            singles.push((item, got));
            if case["generated"] == true {
                let body = json!({"items": [singles.last().unwrap().0], "layer": -2,
                    "source": "generated", "max_new_tokens": max_new_tokens});
                let r: Value = client
                    .post(&url)
                    .json(&body)
                    .send()
                    .unwrap()
                    .json()
                    .unwrap();
                let got = vector(&r["data"][0]["embedding"]);
                let want = mean_rows(&refs, &format!("generated.{}", layers - 2), width);
                worst = worst.max(close(&got, &want, &format!("{model} generated")));
            }
        }
        assert_eq!(singles.len(), 4, "{model}");
        println!("{model}: max |diff| {worst:e}");
        // Two image sizes (several tiles each) in one batch.
        let items: Vec<&Value> = singles.iter().map(|(item, _)| item).collect();
        let r: Value = client
            .post(&url)
            .json(&json!({"items": items, "layer": -2}))
            .send()
            .unwrap()
            .json()
            .unwrap();
        for (i, (_, single)) in singles.iter().enumerate() {
            for (a, b) in vector(&r["data"][i]["embedding"]).iter().zip(single) {
                assert!((a - b).abs() < 1e-5, "{model} item {i}: {a} vs {b}");
            }
        }
    }
}
