//! The real server under load: many concurrent clients all get correct
//! answers, overload is refused with 429 (never a crash), and SIGTERM drains
//! the requests in flight.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use promptlam_tests::{Server, max_abs_diff, png_b64, tiny_models};
use serde_json::{Value, json};

fn embed(client: &reqwest::blocking::Client, url: &str, images: &[&str]) -> (u16, Value) {
    let items: Vec<Value> = images.iter().map(|i| json!({"image": i})).collect();
    let r = client
        .post(url)
        .json(&json!({"items": items, "layer": -1}))
        .send()
        .expect("request");
    let status = r.status().as_u16();
    let retry_after = r.headers().get("retry-after").is_some();
    let mut body: Value = r.json().expect("JSON body");
    if status == 429 {
        assert!(retry_after, "429 without Retry-After");
        body["retry_after"] = json!(true);
    }
    (status, body)
}

fn dinov2(extra: &[&str]) -> Server {
    let models = tiny_models();
    let dir = models.join("dinov2");
    let mut args = vec!["--model", dir.to_str().unwrap()];
    args.extend_from_slice(extra);
    Server::start(&args)
}

#[test]
fn sixteen_clients_times_fifty_requests_all_correct_none_lost() {
    let server = dinov2(&["--max-batch-size", "16"]);
    let url = server.url("/v1/embed");
    let images: Vec<String> = (0..4)
        .map(|s| png_b64(30 + 7 * s, 41 - 5 * s, s as u8))
        .collect();
    let client = reqwest::blocking::Client::new();
    let reference: Vec<Value> = images
        .iter()
        .map(|i| embed(&client, &url, &[i]).1["data"][0]["embedding"].clone())
        .collect();
    let images = Arc::new(images);
    let reference = Arc::new(reference);
    let ok = Arc::new(AtomicUsize::new(0));
    let threads: Vec<_> = (0..16)
        .map(|t| {
            let (url, images, reference, ok) =
                (url.clone(), images.clone(), reference.clone(), ok.clone());
            std::thread::spawn(move || {
                let client = reqwest::blocking::Client::new();
                for r in 0..50 {
                    // One or two items per request, different images per thread.
                    let a = (t + r) % 4;
                    let b = (t + 2 * r + 1) % 4;
                    let pick: Vec<usize> = if r % 3 == 0 { vec![a, b] } else { vec![a] };
                    let batch: Vec<&str> = pick.iter().map(|&i| images[i].as_str()).collect();
                    let (status, body) = embed(&client, &url, &batch);
                    assert_eq!(status, 200, "thread {t} request {r}: {body}");
                    for (k, &i) in pick.iter().enumerate() {
                        let worst = max_abs_diff(&body["data"][k]["embedding"], &reference[i]);
                        assert!(worst < 1e-5, "thread {t} request {r} item {k}: {worst}");
                    }
                    ok.fetch_add(1, Ordering::Relaxed);
                }
            })
        })
        .collect();
    for t in threads {
        t.join().expect("a client thread failed");
    }
    assert_eq!(ok.load(Ordering::Relaxed), 800);
    let metrics = client
        .get(server.url("/metrics"))
        .send()
        .unwrap()
        .text()
        .unwrap();
    assert!(
        metrics
            .lines()
            .any(|l| l == "embed_server_requests_total{route=\"/v1/embed\",status=\"200\"} 804"),
        "{metrics}"
    );
}

#[test]
fn overload_gets_429_with_retry_after_and_the_server_stays_up() {
    // Room for 4 queued items, one item per batch: 24 concurrent requests of
    // 2 items each overflow it.
    let server = dinov2(&["--max-batch-size", "1", "--max-queued-items", "4"]);
    let url = server.url("/v1/embed");
    let image = Arc::new(png_b64(200, 150, 3));
    let threads: Vec<_> = (0..24)
        .map(|_| {
            let (url, image) = (url.clone(), image.clone());
            std::thread::spawn(move || {
                let client = reqwest::blocking::Client::new();
                embed(&client, &url, &[image.as_str(), image.as_str()])
            })
        })
        .collect();
    let answers: Vec<(u16, Value)> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    let refused = answers.iter().filter(|(s, _)| *s == 429).count();
    let served = answers.iter().filter(|(s, _)| *s == 200).count();
    assert_eq!(refused + served, 24, "{answers:?}");
    assert!(refused > 0, "no request was refused");
    assert!(served > 0, "every request was refused");
    for (status, body) in &answers {
        if *status == 429 {
            assert_eq!(body["error"]["type"], "overloaded");
            assert_eq!(body["retry_after"], true);
        }
    }
    let client = reqwest::blocking::Client::new();
    assert_eq!(
        client
            .get(server.url("/health/ready"))
            .send()
            .unwrap()
            .status(),
        200
    );
    let (status, _) = embed(&client, &url, &[image.as_str()]);
    assert_eq!(status, 200, "capacity comes back once the queue drains");
}

#[test]
fn sigterm_under_load_drains_the_requests_in_flight() {
    let server = dinov2(&["--max-batch-size", "2", "--drain-secs", "60"]);
    let url = server.url("/v1/embed");
    let images: Vec<String> = (0..32).map(|s| png_b64(320, 240, s as u8)).collect();
    let images = Arc::new(images);
    let started = Arc::new(AtomicUsize::new(0));
    let threads: Vec<_> = (0..8)
        .map(|_| {
            let (url, images, started) = (url.clone(), images.clone(), started.clone());
            std::thread::spawn(move || {
                let client = reqwest::blocking::Client::new();
                started.fetch_add(1, Ordering::SeqCst);
                let items: Vec<Value> = images.iter().map(|i| json!({"image": i})).collect();
                // A request that could not even connect (sent after the
                // listener closed) is not in flight; anything else must finish.
                match client.post(&url).json(&json!({"items": items})).send() {
                    Err(e) if e.is_connect() => None,
                    Err(e) => panic!("a request in flight failed: {e}"),
                    Ok(r) => Some((r.status().as_u16(), r.json::<Value>().expect("JSON body"))),
                }
            })
        })
        .collect();
    // Wait until work is queued, then ask the server to stop.
    let client = reqwest::blocking::Client::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let metrics = client
            .get(server.url("/metrics"))
            .send()
            .unwrap()
            .text()
            .unwrap();
        let queued = metrics
            .lines()
            .find_map(|l| l.strip_prefix("embed_server_queue_size "))
            .and_then(|v| v.parse::<usize>().ok())
            .unwrap_or(0);
        if queued > 0 && started.load(Ordering::SeqCst) == 8 {
            break;
        }
        assert!(Instant::now() < deadline, "no work was ever queued");
        std::thread::sleep(Duration::from_millis(5));
    }
    let status = server.terminate(Duration::from_secs(60));
    let answers: Vec<(u16, Value)> = threads
        .into_iter()
        .filter_map(|t| t.join().expect("a client thread failed"))
        .collect();
    assert!(status.success(), "exit status {status}");
    assert!(
        answers.len() >= 2,
        "only {} requests were in flight",
        answers.len()
    );
    for (code, body) in &answers {
        assert_eq!(*code, 200, "a request in flight was dropped: {body}");
        assert_eq!(body["data"].as_array().unwrap().len(), 32);
    }
}
