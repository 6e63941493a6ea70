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

    let info = server.get_json("/info");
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

#[test]
fn docker_files_only_set_variables_the_server_reads() {
    let help = std::process::Command::new(promptlam_tests::bin_path("embed-server"))
        .arg("--help")
        .output()
        .unwrap();
    let help = String::from_utf8_lossy(&help.stdout);
    let root = promptlam_tests::workspace_root();
    let mut checked = 0;
    for file in [
        "docker/compose.yaml",
        "docker/Dockerfile",
        "docker/Dockerfile.cuda",
    ] {
        let text = std::fs::read_to_string(root.join(file)).unwrap();
        for (i, _) in text.match_indices("EMBED_SERVER_") {
            let name: String = text[i..]
                .chars()
                .take_while(|c| c.is_ascii_uppercase() || *c == '_')
                .collect();
            // The published host port is compose's own variable.
            if name == "EMBED_SERVER_PORT" && text[i..].starts_with("EMBED_SERVER_PORT:-") {
                continue;
            }
            assert!(
                help.contains(&format!("[env: {name}")),
                "{file} sets {name}, which `embed-server --help` does not list"
            );
            checked += 1;
        }
    }
    assert!(checked > 10, "only {checked} variables found");
}
