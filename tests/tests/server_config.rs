//! How the server is configured: the API key guard, and models resolved
//! through a Hugging Face cache (HF_HOME, HF_HUB_OFFLINE, --revision).

use promptlam_tests::{Server, bin_path, png_b64, put_in_hub_cache, tiny_models};
use serde_json::{Value, json};

#[test]
fn api_key_guards_everything_but_health_and_metrics() {
    let models = tiny_models();
    let server = Server::start(&[
        "--model",
        models.join("dinov2").to_str().unwrap(),
        "--api-key",
        "s3cret",
    ]);
    let client = reqwest::blocking::Client::new();
    for open in ["/health/live", "/health/ready", "/metrics"] {
        assert_eq!(
            client.get(server.url(open)).send().unwrap().status(),
            200,
            "{open}"
        );
    }
    let body = json!({"items": [{"image": png_b64(20, 20, 1)}]});
    for (auth, want) in [
        (None, 401),
        (Some("Bearer wrong"), 401),
        (Some("s3cret"), 401),
        (Some("Bearer s3cret"), 200),
    ] {
        for (method, path) in [
            ("GET", "/info"),
            ("POST", "/v1/embed"),
            ("GET", "/api-doc/openapi.json"),
            ("GET", "/v1/models"),
        ] {
            let mut request = match method {
                "GET" => client.get(server.url(path)),
                _ => client.post(server.url(path)).json(&body),
            };
            if let Some(a) = auth {
                request = request.header("authorization", a);
            }
            let r = request.send().unwrap();
            assert_eq!(r.status().as_u16(), want, "{method} {path} with {auth:?}");
            if want == 401 {
                assert_eq!(r.headers()["www-authenticate"], "Bearer");
                let err: Value = r.json().unwrap();
                assert_eq!(err["error"]["type"], "unauthorized");
            }
        }
    }
}

/// An empty key (`--api-key "$UNSET"`) is refused at start-up instead of
/// silently serving without authentication, from the flag and the env.
#[test]
fn an_empty_api_key_is_refused_at_start_up() {
    let models = tiny_models();
    let model = models.join("dinov2");
    for (args, env) in [
        (vec!["--api-key", ""], vec![]),
        (vec!["--api-key", "  "], vec![]),
        (vec![], vec![("EMBED_SERVER_API_KEY", "")]),
    ] {
        let out = std::process::Command::new(bin_path("embed-server"))
            .args(["--port", "0", "--model", model.to_str().unwrap()])
            .args(&args)
            .envs(env.iter().copied())
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        // clap may treat an empty env var as unset; then the server starts
        // without a key, as with no option at all, and would not exit.
        assert!(!out.status.success(), "{args:?} {env:?} started: {stderr}");
        assert!(
            stderr.contains("--api-key") && stderr.contains("empty"),
            "{args:?} {env:?}: {stderr}"
        );
    }
}

#[test]
fn hub_ids_load_from_the_cache_offline_at_a_branch_or_a_commit() {
    let models = tiny_models();
    let home = std::env::temp_dir().join(format!("hf-home-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&home);
    // The layout huggingface_hub writes: refs/<branch> holds the commit,
    // snapshots/<commit>/ holds the files.
    let commit = "0123456789abcdef0123456789abcdef01234567";
    put_in_hub_cache(
        &home,
        "promptlam/tiny-dinov2",
        &models.join("dinov2"),
        commit,
    );
    let env = [("HF_HOME", home.to_str().unwrap()), ("HF_HUB_OFFLINE", "1")];

    let client = reqwest::blocking::Client::new();
    let image = png_b64(33, 21, 4);
    let mut vectors = Vec::new();
    for revision in [None, Some(commit)] {
        let mut args = vec!["--model", "promptlam/tiny-dinov2"];
        if let Some(r) = revision {
            args.extend(["--revision", r]);
        }
        let server = Server::start_with_env(&args, &env);
        let info = server.get_json("/info");
        assert_eq!(info["model"]["name"], "promptlam/tiny-dinov2");
        assert_eq!(info["model"]["revision"], revision.unwrap_or("main"));
        let r: Value = client
            .post(server.url("/v1/embed"))
            .json(&json!({"items": [{"image": image}]}))
            .send()
            .unwrap()
            .json()
            .unwrap();
        assert_eq!(r["model"], "promptlam/tiny-dinov2");
        vectors.push(r["data"][0]["embedding"].clone());
    }
    assert_eq!(vectors[0], vectors[1]);

    // Offline, a model that is not cached is a clear start-up error.
    let out = std::process::Command::new(bin_path("embed-server"))
        .args(["--port", "0", "--model", "promptlam/not-cached"])
        .envs(env)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("HF_HUB_OFFLINE") && stderr.contains("config.json"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&home).unwrap();
}
