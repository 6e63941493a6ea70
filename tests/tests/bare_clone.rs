//! `make test` passes from a bare clone: no test, parity script or bench
//! reads data from outside the repository (the Molmo fixtures used to live
//! in a `shared` folder beside the checkout, which a user's clone lacks); the golden
//! data is committed (`tests/fixtures/molmo.tar.xz`) and `make setup`
//! unpacks it inside the checkout, where the tests look by default.

use std::process::Command;

use promptlam_tests::{molmo_fixtures, workspace_root};

/// Every tracked file, by `git ls-files`.
fn tracked_files() -> Vec<String> {
    let out = Command::new("git")
        .args(["ls-files"])
        .current_dir(workspace_root())
        .output()
        .expect("git ls-files");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(str::to_string)
        .collect()
}

#[test]
fn no_code_reads_data_from_outside_the_checkout() {
    // Spelt in pieces so that this file does not match itself.
    let needles = [
        concat!("shared", "/fixtures"),
        concat!("/work", "/shared"),
        // A path joined from parts, as pathlib writes it.
        concat!("\"shared\"", " / "),
        concat!(" / ", "\"shared\""),
    ];
    let mut offenders = Vec::new();
    for file in tracked_files() {
        let code = [".rs", ".py", ".sh", ".toml", "Makefile"]
            .iter()
            .any(|ext| file.ends_with(ext));
        if !code {
            continue;
        }
        let Ok(text) = std::fs::read_to_string(workspace_root().join(&file)) else {
            continue;
        };
        for (n, line) in text.lines().enumerate() {
            // The design brief beside the checkout is cited in comments;
            // data paths are what must not leave it.
            if needles.iter().any(|n| line.contains(n)) {
                offenders.push(format!("{file}:{}: {}", n + 1, line.trim()));
            }
        }
    }
    assert!(offenders.is_empty(), "{}", offenders.join("\n"));
}

#[test]
fn the_molmo_fixtures_are_committed_and_unpacked_inside_the_checkout() {
    assert!(
        tracked_files()
            .iter()
            .any(|f| f == "tests/fixtures/molmo.tar.xz"),
        "tests/fixtures/molmo.tar.xz is not tracked"
    );
    if std::env::var_os("PROMPTLAM_MOLMO_FIXTURES").is_none() {
        let dir = molmo_fixtures();
        assert!(
            dir.starts_with(workspace_root()),
            "{} is outside the checkout",
            dir.display()
        );
        for file in [
            "tiny-d/model.safetensors",
            "tiny-o/model.safetensors",
            "tokenizer-real/tokenizer.json",
            "expected/processor/synth_640x480.safetensors",
        ] {
            assert!(
                dir.join(file).is_file(),
                "{file} missing in {}",
                dir.display()
            );
        }
    }
}
