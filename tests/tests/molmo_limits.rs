//! Molmo against hostile requests: absurd `max_new_tokens`, images too thin
//! for its crops, and generations that outlive their deadline.

use std::time::{Duration, Instant};

use promptlam_tests::{Server, molmo_fixtures, png_b64};
use serde_json::{Value, json};

fn post(client: &reqwest::blocking::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = client.post(url).json(body).send().expect("request");
    let status = r.status().as_u16();
    (status, r.json().expect("JSON body"))
}

fn molmo(extra: &[&str]) -> Server {
    let dir = molmo_fixtures().join("tiny-d");
    let mut args = vec!["--model", dir.to_str().unwrap(), "--max-batch-size", "4"];
    args.extend_from_slice(extra);
    // Internal errors must not carry backtraces to clients even with this set.
    Server::start_with_env(&args, &[("RUST_BACKTRACE", "1")])
}

const PROMPT: &str = "Focus on the robot arm and the drawer.";

#[test]
fn absurd_token_counts_and_thin_images_are_refused_with_reasons() {
    let server = molmo(&["--max-new-tokens-limit", "5000"]);
    let client = reqwest::blocking::Client::new();
    let url = server.url("/v1/embed");
    let image = png_b64(48, 40, 5);
    let generated = |n: Value| json!({"items": [{"image": image, "prompt": PROMPT}], "source": "generated", "max_new_tokens": n});
    for (n, needle) in [
        (json!(u64::MAX), "at most 5000"),
        (json!(5001), "at most 5000"),
        (json!(4090), "exceed the model's 4096 positions"),
    ] {
        let (status, body) = post(&client, &url, &generated(n.clone()));
        assert_eq!(status, 422, "max_new_tokens {n}: {body}");
        assert_eq!(body["error"]["param"], "max_new_tokens", "{body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(message.contains(needle), "max_new_tokens {n}: {message}");
        assert!(
            message.len() < 400 && !message.contains("backtrace"),
            "{message}"
        );
    }
    for (w, h) in [(1, 337), (337, 1), (10_000, 1), (1, 2000)] {
        let body = json!({"items": [{"image": png_b64(w, h, 1), "prompt": PROMPT}]});
        let (status, body) = post(&client, &url, &body);
        assert_eq!(status, 400, "{w}x{h}: {body}");
        assert_eq!(body["error"]["param"], "items[0].image", "{body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(message.contains("too thin"), "{w}x{h}: {message}");
    }
    // Thin but servable images still work.
    let body = json!({"items": [{"image": png_b64(40, 400, 1), "prompt": PROMPT}]});
    let (status, body) = post(&client, &url, &body);
    assert_eq!(status, 200, "{body}");
}

#[test]
fn a_generation_past_its_deadline_stops_and_does_not_block_the_next_request() {
    let server = molmo(&[
        "--request-timeout-secs",
        "3",
        "--max-new-tokens-limit",
        "4000",
    ]);
    let client = reqwest::blocking::Client::new();
    let url = server.url("/v1/embed");
    let image = png_b64(48, 40, 5);
    let items: Vec<Value> = (0..4)
        .map(|_| json!({"image": image, "prompt": PROMPT}))
        .collect();
    let started = Instant::now();
    let (status, body) = post(
        &client,
        &url,
        &json!({"items": items, "source": "generated", "max_new_tokens": 3500}),
    );
    let late = started.elapsed();
    assert_eq!(status, 504, "{body}");
    assert!(late < Duration::from_secs(8), "504 after {late:?}");
    // The generation stopped with its request: the next ones are served.
    for i in 0..3 {
        let started = Instant::now();
        let (status, body) = post(
            &client,
            &url,
            &json!({"items": [{"image": image, "prompt": PROMPT}], "layer": -2}),
        );
        let took = started.elapsed();
        println!("request {i} after the late generation: {status} in {took:?}");
        assert_eq!(status, 200, "request {i}: {body}");
    }
}
