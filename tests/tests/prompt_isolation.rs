//! One user's prompt never fails another's: for every chat VLM family with a
//! tiny checkpoint, a prompt holding one of the family's image placeholders
//! as text (`<image>`, `<|image_pad|>`, `[IMG]`, Aya's `<|IMG_PATCH|>`,
//! Janus's `<begin_of_image>`, Gemma-3's `<start_of_image>`, Mllama's
//! `<|image|>`, InternVL's and Sa2VA's `<IMG_CONTEXT>`, SmolVLM's
//! `<fake_token_around_image>` and `<row_1_col_2>`, Phi-4's `<|image_1|>`,
//! Molmo's `<im_patch>`, SAIL's `<vpatch>`, InstructBLIP's `<image>`,
//! Moondream's special tokens, ...) is
//! refused with 400
//! naming the string and the item, while requests sent with it, which share
//! its batches, get 200 and the vectors they get alone — through
//! `/v1/embed` and `/v1/embeddings`.

use std::path::PathBuf;
use std::sync::{Arc, Barrier};
use std::time::Duration;

use promptlam_tests::json_vector as vector;
use promptlam_tests::{
    Server, assert_close, aya_vision_models, chat_turn, gemma3_models, instructblip_models,
    internvl_models, janus_models, llava_models, mllama_models, molmo_fixtures, moondream_fixtures,
    phi4_mm_models, pixtral_models, png_b64, post_json, qwen_vl_models, sa2va_models,
    sail_fixtures, smolvlm_models,
};
use serde_json::{Value, json};

const FINE: &str = "Focus on the robot arm and the drawer.";

/// `/v1/embed` with one image and `prompt`.
fn embed_body(image: &str, prompt: &str) -> Value {
    json!({"items": [{"image": image, "prompt": prompt}], "layer": -1})
}

/// One request of the concurrent burst and what it must get.
struct Case {
    path: &'static str,
    body: Value,
    /// The marker it holds (400 naming it at `param`), or none (200 with
    /// the vector it gets alone).
    marker: Option<(String, &'static str)>,
}

/// Serves `model` and sends, all at once, fine requests and requests whose
/// prompt holds each of `markers`, on both APIs, one of them generating and
/// one mixing a fine item with a faulty one.
fn check_family(model: PathBuf, markers: &[&str]) {
    let server = Server::start(&["--model", model.to_str().unwrap()]);
    let client = reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(300))
        .build()
        .unwrap();
    let image = png_b64(64, 48, 3);
    let (embed_url, chat_url) = (server.url("/v1/embed"), server.url("/v1/embeddings"));
    let (status, alone) = post_json(&client, &embed_url, &embed_body(&image, FINE));
    assert_eq!(status, 200, "{}: {alone}", model.display());
    let alone = vector(&alone["data"][0]["embedding"]);
    let (status, chat_alone) = post_json(&client, &chat_url, &chat_turn(&image, FINE, -1));
    assert_eq!(status, 200, "{}: {chat_alone}", model.display());
    assert_close(
        &vector(&chat_alone["data"][0]["embedding"]),
        &alone,
        1e-5,
        1e-5,
        "/v1/embeddings alone",
    );
    let mut cases = Vec::new();
    for _ in 0..2 {
        for (path, body) in [
            ("/v1/embed", embed_body(&image, FINE)),
            ("/v1/embeddings", chat_turn(&image, FINE, -1)),
        ] {
            cases.push(Case {
                path,
                body,
                marker: None,
            });
        }
    }
    for (k, &marker) in markers.iter().enumerate() {
        let prompt = format!("Describe {marker} the drawer.");
        let faulty = |param| Some((marker.to_string(), param));
        cases.push(Case {
            path: "/v1/embed",
            body: embed_body(&image, &prompt),
            marker: faulty("items[0].prompt"),
        });
        cases.push(Case {
            path: "/v1/embeddings",
            body: chat_turn(&image, &prompt, -1),
            marker: faulty("items[0].prompt"),
        });
        if k == 0 {
            // With `source: generated` the prompt, not max_new_tokens, is at fault.
            cases.push(Case {
                path: "/v1/embed",
                body: json!({"items": [{"image": image, "prompt": prompt}], "layer": -1,
                    "source": "generated", "max_new_tokens": 2}),
                marker: faulty("items[0].prompt"),
            });
            cases.push(Case {
                path: "/v1/embed",
                body: json!({"items": [{"image": image, "prompt": FINE},
                    {"image": image, "prompt": prompt}], "layer": -1}),
                marker: faulty("items[1].prompt"),
            });
        }
    }
    let start = Arc::new(Barrier::new(cases.len()));
    let replies: Vec<(u16, Value)> = std::thread::scope(|s| {
        let handles: Vec<_> = cases
            .iter()
            .map(|case| {
                let (client, start) = (client.clone(), start.clone());
                let url = server.url(case.path);
                s.spawn(move || {
                    start.wait();
                    post_json(&client, &url, &case.body)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (case, (status, reply)) in cases.iter().zip(&replies) {
        let what = format!("{} {} {}", model.display(), case.path, case.body["items"]);
        match &case.marker {
            None => {
                assert_eq!(*status, 200, "{what}: {reply}");
                assert_close(
                    &vector(&reply["data"][0]["embedding"]),
                    &alone,
                    1e-4,
                    1e-4,
                    &format!("{what}: batched with faulty prompts"),
                );
            }
            Some((marker, param)) => {
                assert_eq!(*status, 400, "{what} holding {marker}: {reply}");
                assert_eq!(reply["error"]["param"], *param, "{what}: {reply}");
                let message = reply["error"]["message"].as_str().unwrap_or_default();
                assert!(
                    message.contains(&format!("`{marker}`"))
                        && message.starts_with(param.trim_end_matches(".prompt")),
                    "{what}: the message names the string and the item: {message}"
                );
            }
        }
    }
}

#[test]
fn qwen_vl_refuses_its_placeholders_in_prompts_alone() {
    check_family(
        qwen_vl_models().join("qwen2_5_vl"),
        &["<|image_pad|>", "<|vision_start|>", "<|video_pad|>"],
    );
}

#[test]
fn llava_next_and_onevision_refuse_image_in_prompts_alone() {
    check_family(llava_models().join("llava_next-mistral"), &["<image>"]);
    check_family(llava_models().join("llava_onevision"), &["<image>"]);
}

#[test]
fn pixtral_refuses_its_image_tokens_in_prompts_alone() {
    check_family(
        pixtral_models().join("pixtral-hub"),
        &["[IMG]", "[IMG_BREAK]", "[IMG_END]"],
    );
}

#[test]
fn aya_vision_refuses_image_and_its_tile_tokens_in_prompts_alone() {
    let markers = [
        "<image>",
        "<|IMG_PATCH|>",
        "<|START_OF_IMG|>",
        "<|END_OF_IMG|>",
        "TILE_GLOBAL",
    ];
    check_family(aya_vision_models().join("aya_vision-hub"), &markers);
    check_family(aya_vision_models().join("aya_vision-ds3"), &markers);
}

#[test]
fn janus_refuses_its_image_and_marker_tokens_in_prompts_alone() {
    check_family(
        janus_models().join("janus-hub"),
        &["<image_placeholder>", "<begin_of_image>", "<end_of_image>"],
    );
}

#[test]
fn instructblip_refuses_its_image_token_in_prompts_alone() {
    check_family(instructblip_models().join("instructblip-hub"), &["<image>"]);
    // The image token the processor added to a tokenizer without one.
    check_family(instructblip_models().join("instructblip-f1"), &["<image>"]);
}

#[test]
fn smolvlm_refuses_image_and_its_tile_tokens_in_prompts_alone() {
    let markers = [
        "<image>",
        "<fake_token_around_image>",
        "<global-img>",
        "<row_1_col_2>",
        "<video>",
    ];
    check_family(smolvlm_models().join("smolvlm-hub"), &markers);
}

#[test]
fn internvl_refuses_its_image_tokens_in_prompts_alone_in_both_layouts() {
    check_family(
        internvl_models().join("internvl"),
        &["<IMG_CONTEXT>", "<img>", "</img>"],
    );
    // The original layout's string-content turn also reads `<image>`.
    check_family(
        internvl_models().join("internvl-chat"),
        &["<IMG_CONTEXT>", "<img>", "</img>", "<image>"],
    );
}

#[test]
fn sa2va_refuses_its_image_tokens_and_its_image_marker_in_prompts_alone() {
    // `predict_forward` replaces every `<image>` of the text.
    check_family(
        sa2va_models().join("sa2va"),
        &["<image>", "<IMG_CONTEXT>", "<img>", "</img>"],
    );
}

#[test]
fn gemma3_refuses_its_image_and_marker_tokens_in_prompts_alone() {
    check_family(
        gemma3_models().join("gemma3-hub"),
        &["<start_of_image>", "<image_soft_token>", "<end_of_image>"],
    );
}

#[test]
fn mllama_refuses_its_image_token_in_prompts_alone() {
    check_family(mllama_models().join("mllama-hub"), &["<|image|>"]);
}

#[test]
fn phi4_multimodal_refuses_its_image_tokens_in_prompts_alone_in_both_layouts() {
    // The tiny tokenizer's image token is `<|endoftext10|>` (the released
    // checkpoints name theirs in the same vocabulary slot); the hub layout's
    // turn writes `<|image_1|>`, which the processor expands.
    for layout in ["native", "hub"] {
        check_family(
            phi4_mm_models().join(layout),
            &["<|image_1|>", "<|endoftext10|>"],
        );
    }
}

#[test]
fn molmo_refuses_its_image_tokens_in_prompts_alone() {
    check_family(
        molmo_fixtures().join("tiny-d"),
        &["<im_patch>", "<im_start>", "<im_end>", "<im_col>"],
    );
}

#[test]
fn sail_refuses_its_vision_tokens_in_prompts_alone() {
    check_family(
        sail_fixtures().join("gqa-window"),
        &[
            "<vpatch>",
            "<vision>",
            "</vision>",
            "<vrow_sep>",
            "<|vis_cls|>",
        ],
    );
}

#[test]
fn moondream_refuses_its_special_tokens_in_prompts_alone() {
    // The prompt format is special token ids: BOS/EOS and the answer
    // marker (id 3), `<|endoftext|>` and `<|md_reserved_2|>` in the tiny
    // tokenizer.
    check_family(
        moondream_fixtures().join("moondream"),
        &["<|endoftext|>", "<|md_reserved_2|>"],
    );
}
