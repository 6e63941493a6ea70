//! The README's curl examples work as written: the block after the
//! `readme-test: curl` marker runs in bash against the real server (a tiny
//! CLIP instead of the hub model, on a free port instead of 8080).

use promptlam_tests::{Server, png_bytes, tiny_models, workspace_root};

fn curl_block() -> String {
    let readme = std::fs::read_to_string(workspace_root().join("README.md")).unwrap();
    let start = readme
        .find("<!-- readme-test: curl")
        .expect("README has the readme-test: curl marker");
    let block = &readme[start..];
    let open = block.find("```sh\n").expect("a sh block after the marker") + 6;
    let close = block[open..].find("```").expect("the block ends") + open;
    block[open..close].to_string()
}

#[test]
fn readme_curl_examples_work_as_written() {
    let block = curl_block();
    let models = tiny_models();
    let server = Server::start(&["--model", models.join("clip").to_str().unwrap()]);
    let host = server.base_url.trim_start_matches("http://").to_string();
    let dir = std::env::temp_dir().join(format!("readme-curl-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("frame.png"), png_bytes(64, 48, 5)).unwrap();
    // Everything but starting the server, which the test did.
    let script: String = block
        .lines()
        .filter(|l| !l.starts_with("embed-server "))
        .map(|l| l.replace("localhost:8080", &host) + "\n")
        .collect();
    assert!(script.matches("curl ").count() >= 5, "{script}");
    let out = std::process::Command::new("bash")
        .args(["-euo", "pipefail", "-c", &script])
        .current_dir(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the README block failed:\n{script}\nstdout:\n{stdout}\nstderr:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // 1 + 2 (multipart) + 1 + 1 vectors, and OpenAI's `"object":"embedding"`.
    assert_eq!(stdout.matches("\"embedding\"").count(), 6, "{stdout}");
    // The `outputs` request: two vectors for its one item.
    assert!(
        stdout.contains("\"n_tokens_per_output\":[17,17]"),
        "{stdout}"
    );
    assert!(
        stdout.contains("embed_server_requests_total{route=\"/v1/embed\",status=\"200\"} 4"),
        "{stdout}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
