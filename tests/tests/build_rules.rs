//! Properties of the build itself: the dependency rules between crates, and
//! that every binary's shared libraries resolve without LD_LIBRARY_PATH.

use std::process::Command;

use promptlam_tests::{bin_path, workspace_root};

fn dependency_names(package: &str) -> Vec<String> {
    let out = Command::new(env!("CARGO"))
        .args([
            "tree",
            "--offline",
            "-p",
            package,
            "--prefix",
            "none",
            "-e",
            "normal,build",
        ])
        .current_dir(workspace_root())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect()
}

#[test]
fn embed_server_never_depends_on_tch_and_trainer_never_on_candle() {
    let server = dependency_names("embed-server");
    assert!(server.iter().any(|d| d == "candle-core"), "{server:?}");
    assert!(
        !server.iter().any(|d| d == "tch" || d == "torch-sys"),
        "{server:?}"
    );

    let trainer = dependency_names("promptlam-trainer");
    assert!(trainer.iter().any(|d| d == "tch"), "{trainer:?}");
    assert!(
        !trainer.iter().any(|d| d.starts_with("candle")),
        "{trainer:?}"
    );
}

#[test]
fn every_binary_resolves_its_libraries_without_ld_library_path() {
    for name in ["embed-server", "trainer", "promptlam-env"] {
        let out = Command::new("ldd")
            .arg(bin_path(name))
            .env_remove("LD_LIBRARY_PATH")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "ldd {name}: {text}");
        assert!(!text.contains("not found"), "{name}:\n{text}");
    }
}
