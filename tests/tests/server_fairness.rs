//! One request must not hold up the others: prompts of tens of megabytes
//! (within the body limit) are refused with 422 before any tokenising, so
//! a small request sent with them is served at once; and a prompt request
//! sent during a long generation is answered between its steps, well
//! before the generation ends.

use std::time::{Duration, Instant};

use promptlam_tests::{Server, png_b64, post_json, qwen_vl_models};
use serde_json::{Value, json};

fn client() -> reqwest::blocking::Client {
    reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(300))
        .build()
        .unwrap()
}

fn qwen(extra: &[&str]) -> Server {
    let dir = qwen_vl_models().join("qwen2_5_vl");
    let mut args = vec!["--model", dir.to_str().unwrap()];
    args.extend_from_slice(extra);
    Server::start(&args)
}

/// `bytes` of varied lowercase words (a tokenizer's cache does not help).
fn huge_prompt(bytes: usize) -> String {
    let mut out = String::with_capacity(bytes + 16);
    let mut state = 0x2545f4914f6cdd1du64;
    while out.len() < bytes {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let len = 3 + (state % 6) as usize;
        for k in 0..len {
            out.push((b'a' + ((state >> (8 + 5 * k)) % 26) as u8) as char);
        }
        out.push(' ');
    }
    out
}

#[test]
fn huge_prompts_are_refused_fast_and_do_not_delay_a_small_request() {
    let server = qwen(&[]);
    let url = server.url("/v1/embed");
    let image = png_b64(64, 48, 3);
    let small = json!({"items": [{"image": image, "prompt": "Focus on the drawer."}]});
    let (status, reply) = post_json(&client(), &url, &small);
    assert_eq!(status, 200, "{reply}");
    // As many as the server has preprocessing workers, 40 MB each (the body
    // limit is 64 MiB).
    let workers = std::thread::available_parallelism().map_or(2, |n| n.get().max(2));
    let prompt = huge_prompt(40 << 20);
    let big = json!({"items": [{"image": image, "prompt": prompt}]});
    drop(prompt);
    let big = serde_json::to_vec(&big).unwrap();
    std::thread::scope(|s| {
        let bigs: Vec<_> = (0..workers)
            .map(|_| {
                let (url, big) = (url.clone(), big.clone());
                s.spawn(move || {
                    let sent = Instant::now();
                    let r = client()
                        .post(&url)
                        .header("content-type", "application/json")
                        .body(big)
                        .send()
                        .unwrap();
                    let status = r.status().as_u16();
                    (status, r.json::<Value>().unwrap(), sent.elapsed())
                })
            })
            .collect();
        // Let the big bodies arrive first.
        std::thread::sleep(Duration::from_millis(1500));
        let sent = Instant::now();
        let (status, reply) = post_json(&client(), &url, &small);
        let small_took = sent.elapsed();
        assert_eq!(status, 200, "{reply}");
        assert!(
            small_took < Duration::from_secs(10),
            "a small request sent with {workers} huge prompts took {small_took:?}"
        );
        for big in bigs {
            let (status, reply, took) = big.join().unwrap();
            assert_eq!(status, 422, "{reply}");
            assert_eq!(reply["error"]["param"], "items[0].prompt", "{reply}");
            let message = reply["error"]["message"].as_str().unwrap();
            assert!(
                message.contains("at most 262144"),
                "names the limit (4096 positions x 64 bytes): {message}"
            );
            assert!(
                took < Duration::from_secs(20),
                "a huge prompt was refused after {took:?}"
            );
        }
    });
}

#[test]
fn a_prompt_request_is_served_during_a_long_generation() {
    const ANSWER: u64 = 2500;
    let server = qwen(&["--max-new-tokens-limit", "3000"]);
    let url = server.url("/v1/embed");
    let image = png_b64(64, 48, 3);
    let item = json!([{"image": image, "prompt": "Describe the drawer."}]);
    let generate = json!({"items": item, "source": "generated", "max_new_tokens": ANSWER});
    let prompt = json!({"items": item});
    let (status, reply) = post_json(&client(), &url, &prompt);
    assert_eq!(status, 200, "{reply}");
    let started = Instant::now();
    std::thread::scope(|s| {
        let long = s.spawn(|| {
            let r = post_json(&client(), &url, &generate);
            (r, started.elapsed())
        });
        std::thread::sleep(Duration::from_millis(500));
        let sent = Instant::now();
        let (status, reply) = post_json(&client(), &url, &prompt);
        let prompt_done = started.elapsed();
        let prompt_took = sent.elapsed();
        assert_eq!(status, 200, "{reply}");
        let ((status, reply), generation_done) = long.join().unwrap();
        assert_eq!(status, 200, "{reply}");
        assert_eq!(
            reply["data"][0]["n_tokens"], ANSWER,
            "the answer ran its full length (no EOS)"
        );
        assert!(
            generation_done > Duration::from_secs(2),
            "the generation is long enough to tell: {generation_done:?}"
        );
        assert!(
            prompt_done < generation_done / 2,
            "the prompt request (sent at 0.5 s, took {prompt_took:?}) finished at {prompt_done:?}, the generation at {generation_done:?}"
        );
    });
}
