//! The server against a hostile client: bad input of every kind gets the
//! JSON envelope and is counted; a request that fails, is abandoned or runs
//! out of time stops its preprocessing; slow clients are timed out and do not
//! hold up shutdown.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use base64::Engine;
use promptlam_tests::{Server, png_b64, tiny_models, workspace_root};
use serde_json::{Value, json};

const KEY: &str = "k3y";

fn dinov2(extra: &[&str]) -> Server {
    let models = tiny_models();
    let dir = models.join("dinov2");
    let mut args = vec!["--model", dir.to_str().unwrap(), "--api-key", KEY];
    args.extend_from_slice(extra);
    Server::start(&args)
}

fn client() -> reqwest::blocking::Client {
    let mut headers = reqwest::header::HeaderMap::new();
    headers.insert(
        "authorization",
        format!("Bearer {KEY}").parse().expect("header value"),
    );
    reqwest::blocking::Client::builder()
        .default_headers(headers)
        .timeout(Duration::from_secs(120))
        .build()
        .expect("client")
}

fn post(client: &reqwest::blocking::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = client.post(url).json(body).send().expect("request");
    let status = r.status().as_u16();
    (status, r.json().expect("JSON body"))
}

/// A metric's value in the exposition text (0 when absent).
fn metric(text: &str, series: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or(0.0)
}

fn metrics(server: &Server) -> String {
    reqwest::blocking::get(server.url("/metrics"))
        .and_then(|r| r.text())
        .expect("GET /metrics")
}

/// Polls the item counters until `preprocessed + abandoned` reaches `total`.
fn settled_items(server: &Server, total: f64) -> (f64, f64) {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let text = metrics(server);
        let done = metric(&text, "embed_server_items_preprocessed_total");
        let abandoned = metric(&text, "embed_server_items_abandoned_total");
        if done + abandoned >= total || Instant::now() > deadline {
            return (done, abandoned);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A PNG that is small to send and slow to decode (16 Mpx of one colour).
fn heavy_png_b64() -> String {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let img = image::RgbImage::from_pixel(4000, 4000, image::Rgb([40, 90, 160]));
    let mut bytes = Vec::new();
    PngEncoder::new_with_quality(&mut bytes, CompressionType::Best, FilterType::NoFilter)
        .write_image(img.as_raw(), 4000, 4000, image::ExtendedColorType::Rgb8)
        .expect("encode PNG");
    assert!(bytes.len() < 100_000, "{} bytes", bytes.len());
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

fn jpeg_bytes() -> Vec<u8> {
    let img =
        image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 3) as u8, (y * 5) as u8, 9]));
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Jpeg,
    )
    .expect("encode JPEG");
    bytes
}

/// Sends raw bytes and returns whatever the server answers until it closes
/// the connection or `wait` passes.
fn raw_exchange(server: &Server, request: &[u8], wait: Duration) -> String {
    let mut stream = TcpStream::connect(("127.0.0.1", server.port())).expect("connect");
    stream.set_read_timeout(Some(wait)).expect("timeout");
    stream.write_all(request).expect("write");
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match stream.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => {
                out.extend_from_slice(&buf[..n]);
                if out.windows(4).any(|w| w == b"\r\n\r\n") && out.ends_with(b"}") {
                    break;
                }
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// The envelope in a raw HTTP response.
fn envelope(raw: &str) -> Value {
    let body = raw.split("\r\n\r\n").nth(1).unwrap_or_default();
    serde_json::from_str(body).unwrap_or_else(|e| panic!("no JSON envelope ({e}) in {raw:?}"))
}

#[test]
fn bad_input_gets_the_envelope_and_every_request_is_counted() {
    let server = dinov2(&["--max-queued-items", "40"]);
    let client = client();
    let url = server.url("/v1/embed");
    let png = png_b64(24, 20, 3);

    // /info states the limits that clients size their requests by.
    let info: Value = client
        .get(server.url("/info"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(info["limits"]["max_queued_items"], 40, "{info}");
    assert_eq!(info["limits"]["max_items_per_request"], 40, "{info}");
    assert_eq!(info["limits"]["max_new_tokens"], 256, "{info}");

    let item = |image: String| json!({"items": [{"image": image}], "layer": -1});
    let jpeg = jpeg_bytes();
    let b64 = |b: &[u8]| base64::engine::general_purpose::STANDARD.encode(b);
    let cases: Vec<(&str, Value, u16, &str, Option<&str>)> = vec![
        (
            "upper-case data URI",
            item(format!("data:IMAGE/PNG;BASE64,{png}")),
            200,
            "",
            None,
        ),
        ("whole JPEG", item(b64(&jpeg)), 200, "", None),
        (
            "truncated JPEG",
            item(b64(&jpeg[..jpeg.len() * 2 / 3])),
            400,
            "invalid_request",
            Some("items[0].image"),
        ),
        (
            "JPEG cut before EOI",
            item(b64(&jpeg[..jpeg.len() - 2])),
            400,
            "invalid_request",
            Some("items[0].image"),
        ),
        (
            "more items than the server ever admits",
            json!({"items": vec![json!({"image": png}); 41]}),
            413,
            "payload_too_large",
            Some("items"),
        ),
        (
            "an image over the byte limit",
            item(b64(&vec![0u8; (20 << 20) + 1])),
            413,
            "payload_too_large",
            Some("items[0].image"),
        ),
    ];
    for (what, body, want, kind, param) in &cases {
        let (status, got) = post(&client, &url, body);
        assert_eq!(status, *want, "{what}: {got}");
        if *want != 200 {
            assert_eq!(got["error"]["type"], *kind, "{what}: {got}");
            assert_eq!(got["error"]["code"], *want, "{what}: {got}");
            if let Some(p) = param {
                assert_eq!(got["error"]["param"], *p, "{what}: {got}");
            }
        }
    }
    let too_many = post(&client, &url, &cases[4].1).1;
    let message = too_many["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("40") && message.contains("--max-queued-items"),
        "{message}"
    );

    // The auth scheme is case-insensitive.
    let r = reqwest::blocking::Client::new()
        .post(&url)
        .header("authorization", format!("bearer {KEY}"))
        .json(&item(png.clone()))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);

    // Raw requests: 405, 414 and 431 carry the envelope too.
    let auth = format!("Authorization: Bearer {KEY}\r\n");
    let raw_cases = [
        (
            format!("GET /v1/embed HTTP/1.1\r\nHost: x\r\n{auth}Connection: close\r\n\r\n"),
            405,
            "method_not_allowed",
        ),
        (
            format!(
                "GET /info?{} HTTP/1.1\r\nHost: x\r\n{auth}Connection: close\r\n\r\n",
                "q".repeat(10_000)
            ),
            414,
            "uri_too_long",
        ),
        (
            format!(
                "GET /info HTTP/1.1\r\nHost: x\r\n{auth}{}Connection: close\r\n\r\n",
                (0..150)
                    .map(|i| format!("x-h{i}: v\r\n"))
                    .collect::<String>()
            ),
            431,
            "headers_too_large",
        ),
    ];
    for (request, want, kind) in &raw_cases {
        let raw = raw_exchange(&server, request.as_bytes(), Duration::from_secs(10));
        assert!(
            raw.starts_with(&format!("HTTP/1.1 {want}")),
            "{kind}: {}",
            &raw[..raw.len().min(200)]
        );
        let e = envelope(&raw);
        assert_eq!(e["error"]["type"], *kind, "{e}");
        assert_eq!(e["error"]["code"], *want, "{e}");
    }

    // 401s and unknown routes are counted, not only matched routes.
    let plain = reqwest::blocking::Client::new();
    assert_eq!(
        plain
            .post(&url)
            .json(&item(png.clone()))
            .send()
            .unwrap()
            .status(),
        401
    );
    assert_eq!(
        client
            .get(server.url("/no/such/route"))
            .send()
            .unwrap()
            .status(),
        404
    );
    let text = metrics(&server);
    for (series, at_least) in [
        (
            "embed_server_requests_total{route=\"/v1/embed\",status=\"401\"}",
            1.0,
        ),
        (
            "embed_server_requests_total{route=\"unmatched\",status=\"404\"}",
            1.0,
        ),
        (
            "embed_server_requests_total{route=\"/v1/embed\",status=\"405\"}",
            1.0,
        ),
        (
            "embed_server_requests_total{route=\"/v1/embed\",status=\"413\"}",
            3.0,
        ),
        (
            "embed_server_request_failures_total{type=\"unauthorized\"}",
            1.0,
        ),
        (
            "embed_server_request_failures_total{type=\"uri_too_long\"}",
            1.0,
        ),
        (
            "embed_server_request_failures_total{type=\"headers_too_large\"}",
            1.0,
        ),
    ] {
        assert!(
            metric(&text, series) >= at_least,
            "{series} < {at_least} in\n{text}"
        );
    }
}

/// `jpeg` with a comment segment right after SOI that holds a whole
/// start-of-scan ... end-of-image pair, as a byte scan would misread.
fn jpeg_with_marker_comment(jpeg: &[u8]) -> Vec<u8> {
    let payload = b"\xFF\xDA\x00\x08 not a scan \xFF\xD9";
    let mut out = jpeg[..2].to_vec();
    out.extend_from_slice(&[0xFF, 0xFE]);
    out.extend_from_slice(&u16::try_from(payload.len() + 2).unwrap().to_be_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&jpeg[2..]);
    out
}

/// Truncated JPEGs are found by walking their segments, so marker bytes
/// inside a comment or an EXIF thumbnail do not pass a cut file (which the
/// decoder would fill with grey); whole camera-style and progressive files
/// (Pillow's, tests/data/jpeg) pass. A long strip over the side limit is
/// refused naming the side limit.
#[test]
fn jpegs_are_walked_segment_by_segment_and_limits_are_named() {
    let server = dinov2(&[]);
    let client = client();
    let url = server.url("/v1/embed");
    let b64 = |b: &[u8]| base64::engine::general_purpose::STANDARD.encode(b);
    let item = |bytes: &[u8]| json!({"items": [{"image": b64(bytes)}], "layer": -1});
    let data = workspace_root().join("embed-server/tests/data/jpeg");
    let exif = std::fs::read(data.join("exif_thumbnail.jpg")).expect("exif_thumbnail.jpg");
    let progressive = std::fs::read(data.join("progressive.jpg")).expect("progressive.jpg");
    let trap = jpeg_with_marker_comment(&jpeg_bytes());
    let cases: Vec<(&str, Vec<u8>, u16)> = vec![
        ("comment with FF DA .. FF D9, whole", trap.clone(), 200),
        (
            "comment with FF DA .. FF D9, cut in the scan",
            trap[..trap.len() * 2 / 3].to_vec(),
            400,
        ),
        ("EXIF thumbnail (Pillow), whole", exif.clone(), 200),
        (
            "EXIF thumbnail, main scan cut",
            exif[..exif.len() - 300].to_vec(),
            400,
        ),
        (
            "EXIF thumbnail, cut inside the EXIF",
            exif[..200].to_vec(),
            400,
        ),
        (
            "progressive with restarts (Pillow), whole",
            progressive.clone(),
            200,
        ),
        (
            "progressive, cut in its scans",
            progressive[..progressive.len() * 2 / 3].to_vec(),
            400,
        ),
    ];
    for (what, bytes, want) in &cases {
        let (status, got) = post(&client, &url, &item(bytes));
        assert_eq!(status, *want, "{what}: {got}");
        if *want != 200 {
            assert_eq!(got["error"]["param"], "items[0].image", "{what}: {got}");
            let message = got["error"]["message"].as_str().unwrap();
            assert!(message.contains("JPEG"), "{what}: {message}");
        }
    }

    // 20000x100 is 2 Mpx, far under the pixel limit: the side is the reason.
    let strip = {
        let img = image::RgbImage::from_pixel(20_000, 100, image::Rgb([10, 20, 30]));
        let mut bytes = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .expect("encode PNG");
        bytes
    };
    let (status, got) = post(&client, &url, &item(&strip));
    assert_eq!(status, 400, "{got}");
    let message = got["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("20000x100") && message.contains("16384 pixels per side"),
        "{message}"
    );
    assert!(!message.contains("= 2000000 pixels"), "{message}");
}

/// A `dimensions` the model cannot give is refused (422) before any image
/// is decoded: no item is preprocessed, and a broken image in the same
/// request is not what the client hears about.
#[test]
fn dimensions_are_checked_before_any_image_is_decoded() {
    let server = dinov2(&[]);
    let client = client();
    let url = server.url("/v1/embeddings");
    let info: Value = client
        .get(server.url("/info"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    let width = info["model"]["hidden_size"].as_u64().unwrap();
    let png = format!("data:image/png;base64,{}", png_b64(24, 20, 3));
    let cut = {
        let bytes = promptlam_tests::png_bytes(24, 20, 3);
        let half = &bytes[..bytes.len() / 2];
        format!(
            "data:image/png;base64,{}",
            base64::engine::general_purpose::STANDARD.encode(half)
        )
    };
    let before = metric(&metrics(&server), "embed_server_items_preprocessed_total");
    for input in [&png, &cut] {
        let (status, got) = post(
            &client,
            &url,
            &json!({"input": [input], "dimensions": width + 1}),
        );
        assert_eq!(status, 422, "{got}");
        assert_eq!(got["error"]["param"], "dimensions", "{got}");
        let message = got["error"]["message"].as_str().unwrap();
        assert!(message.contains(&format!("have {width}")), "{message}");
    }
    let after = metric(&metrics(&server), "embed_server_items_preprocessed_total");
    assert_eq!(after, before, "a refused request preprocessed its images");
    let (status, got) = post(
        &client,
        &url,
        &json!({"input": [&png], "dimensions": width}),
    );
    assert_eq!(status, 200, "{got}");
}

#[test]
fn failed_abandoned_and_late_requests_stop_their_preprocessing() {
    // The failed and abandoned requests do not depend on a deadline: a long
    // one keeps a loaded machine from turning their answers into 504s. The
    // late request gets a server of its own with a 4 s deadline.
    let server = dinov2(&["--max-queued-items", "300", "--request-timeout-secs", "60"]);
    let client = client();
    let url = server.url("/v1/embed");
    let heavy = heavy_png_b64();
    let corrupt = base64::engine::general_purpose::STANDARD.encode(b"\x89PNG\r\n\x1a\nnot a png");

    // A bad first item: 400 at once, and the 199 heavy items behind it are
    // never decoded (only those already on a worker finish).
    let mut items = vec![json!({"image": corrupt})];
    items.extend((0..199).map(|_| json!({"image": heavy})));
    let started = Instant::now();
    let (status, body) = post(&client, &url, &json!({"items": items}));
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["param"], "items[0].image");
    let (done, abandoned) = settled_items(&server, 200.0);
    println!(
        "bad first item: 400 after {:?}; {done} preprocessed, {abandoned} abandoned",
        started.elapsed()
    );
    assert_eq!(done + abandoned, 200.0);
    assert!(
        done <= 12.0,
        "{done} items were preprocessed for a failed request"
    );

    // A client that hangs up: its items are not decoded after it left (they
    // are abandoned, or never admitted when it left during the upload), and
    // the request is counted as closed by the client (499).
    let impatient = reqwest::blocking::Client::builder()
        .timeout(Duration::from_millis(700))
        .build()
        .unwrap();
    let items: Vec<Value> = (0..200).map(|_| json!({"image": heavy})).collect();
    let sent = impatient
        .post(&url)
        .header("authorization", format!("Bearer {KEY}"))
        .json(&json!({"items": items}))
        .send();
    assert!(
        sent.is_err(),
        "the request should outlast the client's patience"
    );
    // Long enough for the old behaviour (decoding all 200) to show.
    let deadline = Instant::now() + Duration::from_secs(15);
    let (mut done2, mut abandoned2) = (done, abandoned);
    while Instant::now() < deadline && done2 + abandoned2 < 400.0 {
        std::thread::sleep(Duration::from_millis(200));
        let text = metrics(&server);
        done2 = metric(&text, "embed_server_items_preprocessed_total");
        abandoned2 = metric(&text, "embed_server_items_abandoned_total");
    }
    println!(
        "hung up: {} preprocessed, {} abandoned",
        done2 - done,
        abandoned2 - abandoned
    );
    assert!(
        done2 - done <= 20.0,
        "{} of 200 decoded after the client left",
        done2 - done
    );
    let deadline = Instant::now() + Duration::from_secs(10);
    while metric(
        &metrics(&server),
        "embed_server_requests_total{route=\"/v1/embed\",status=\"499\"}",
    ) < 1.0
    {
        assert!(
            Instant::now() < deadline,
            "the hang-up was not counted:\n{}",
            metrics(&server)
        );
        std::thread::sleep(Duration::from_millis(100));
    }

    // A request that cannot be preprocessed within its 4 s deadline gets 504
    // at the deadline, and the next request is not held up behind it.
    let strict = dinov2(&["--max-queued-items", "300", "--request-timeout-secs", "4"]);
    let url = strict.url("/v1/embed");
    let items: Vec<Value> = (0..250).map(|_| json!({"image": heavy})).collect();
    let started = Instant::now();
    let (status, body) = post(&client, &url, &json!({"items": items}));
    let late = started.elapsed();
    assert_eq!(status, 504, "{body}");
    assert!(
        late < Duration::from_secs(7),
        "504 after {late:?} for a 4 s deadline"
    );
    let started = Instant::now();
    let (status, body) = post(
        &client,
        &url,
        &json!({"items": [{"image": png_b64(20, 20, 1)}]}),
    );
    let next = started.elapsed();
    println!("late request: 504 after {late:?}; the next one 200 after {next:?}");
    assert_eq!(status, 200, "{body}");
    assert!(
        next < Duration::from_secs(4),
        "the next request waited {next:?}"
    );
}

#[test]
fn slow_clients_time_out_and_do_not_hold_up_shutdown() {
    let server = dinov2(&["--client-timeout-secs", "2", "--drain-secs", "30"]);

    // A head that never completes: the connection is closed after ~2 s.
    let started = Instant::now();
    let raw = raw_exchange(
        &server,
        b"POST /v1/embed HTTP/1.1\r\nHost: x\r\n",
        Duration::from_secs(20),
    );
    let closed = started.elapsed();
    assert!(
        closed >= Duration::from_millis(1500) && closed < Duration::from_secs(10),
        "closed after {closed:?}: {raw:?}"
    );

    // A body that never completes: 408 with the envelope.
    let request = format!(
        "POST /v1/embed HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{{\"items\":"
    );
    let raw = raw_exchange(&server, request.as_bytes(), Duration::from_secs(20));
    assert!(raw.starts_with("HTTP/1.1 408"), "{raw:?}");
    assert_eq!(envelope(&raw)["error"]["type"], "request_timeout");

    // A half-sent request does not delay shutdown by --drain-secs.
    let mut half = TcpStream::connect(("127.0.0.1", server.port())).unwrap();
    half.write_all(b"POST /v1/embed HTTP/1.1\r\nHost: x\r\n")
        .unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let started = Instant::now();
    let pid = server.process.0.id() as libc::pid_t;
    let log = &server.log;
    // SAFETY: plain kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let mut lines = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    while let Ok(line) = log.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
        let stopped = line.contains("stopped");
        lines.push(line);
        if stopped {
            break;
        }
    }
    let took = started.elapsed();
    assert!(
        took < Duration::from_secs(5),
        "shutdown took {took:?}: {lines:?}"
    );
    assert!(
        !lines
            .iter()
            .any(|l| l.contains("in flight") && l.contains("deadline")),
        "{lines:?}"
    );
}
