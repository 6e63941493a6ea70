//! The real embed-server binary: start, health, info, graceful stop.

use std::time::Duration;

use promptlam_tests::Server;

#[test]
fn server_answers_health_and_info_then_stops_on_sigterm() {
    let server = Server::start(&[]);
    let client = reqwest::blocking::Client::new();

    let live = client.get(server.url("/health/live")).send().unwrap();
    assert_eq!(live.status(), 200);
    let ready = client.get(server.url("/health/ready")).send().unwrap();
    assert_eq!(ready.status(), 200);

    let info: serde_json::Value = client
        .get(server.url("/info"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(info["name"], "embed-server");
    assert_eq!(info["backend"]["name"], "candle");

    let missing = client.get(server.url("/nope")).send().unwrap();
    assert_eq!(missing.status(), 404);
    let body: serde_json::Value = missing.json().unwrap();
    assert_eq!(body["error"]["code"], 404);

    let status = server.terminate(Duration::from_secs(10));
    assert!(status.success(), "exit status {status}");
}

#[test]
fn server_refuses_a_taken_port_with_a_clear_error() {
    let first = Server::start(&[]);
    let port = first.base_url.rsplit(':').next().unwrap().to_string();
    let out = std::process::Command::new(promptlam_tests::bin_path("embed-server"))
        .args(["--port", &port])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("could not bind") && stderr.contains("--port"),
        "{stderr}"
    );
}
