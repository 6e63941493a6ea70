//! `trainer sweep models` and `trainer sweep compare` end to end with the
//! real binaries, on tiny random-weight image encoders (every number is
//! labelled as coming from random weights): two models swept in turn, each
//! on an embed-server the trainer starts and stops; the same command again
//! skips both; a third model on a server already running (marked as an
//! embedding VLM, so the comparison by kind has two groups); `compare` on
//! folders given by hand gives the same tables, and refuses one model
//! twice; an unfinished run is an empty cell with a note.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use promptlam_tests::{Server, bin_path, collect_dataset, run_ok, tiny_models};

/// `trainer sweep models` on one tiny task, one combination per model.
fn sweep_models(out: &Path, data: &[(&str, &Path)], models: &[(&str, String)]) -> String {
    let mut cmd = Command::new(bin_path("trainer"));
    cmd.args(["sweep", "models", "--device", "cpu", "--random-weights"])
        .args([
            "--layers",
            "-1",
            "--reduces",
            "mean",
            "--limit-trajectories",
            "2",
        ])
        .args(["--bootstrap-reps", "300", "--server-arg=--max-batch-size"])
        .args(["--server-arg", "8", "--out"])
        .arg(out);
    for (flag, path) in data {
        cmd.arg(flag).arg(path);
    }
    for (flag, model) in models {
        cmd.arg(flag).arg(model);
    }
    for set in [
        "general.frame_stack=2",
        "lam.idm_encoder_scale=1",
        "lam.idm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
        "lam.fdm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
        "lam.latent_action_dim=16",
        "lam.fdm_hidden_dim=32",
        "lam.fdm_num_layers=1",
        "lam.num_epochs=1",
    ] {
        cmd.args(["--set", set]);
    }
    run_ok(&mut cmd)
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn models_are_swept_in_turn_compared_and_resumed() {
    let dir = std::env::temp_dir().join(format!("sweep-models-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (noisy, clean) = (dir.join("reach.h5"), dir.join("reach-clean.h5"));
    collect_dataset(&noisy, 3, 1, 20, "procedural", 3);
    collect_dataset(&clean, 3, 1, 20, "none", 3);
    let data = [
        ("--dataset", noisy.as_path()),
        ("--clean-dataset", clean.as_path()),
    ];
    let tiny = tiny_models();
    let model = |name: &str| tiny.join(name).to_str().unwrap().to_string();
    let out = dir.join("bench");

    let started = Instant::now();
    let first = sweep_models(
        &out,
        &data,
        &[
            ("--model", model("dinov2")),
            ("--model", model("clip_vision")),
        ],
    );
    // Each model: its combination, LAPO with and without distractors.
    for slug in ["dinov2", "clip_vision"] {
        assert!(
            first.contains(&format!("{slug}: 3 runs: 3 trained")),
            "{first}"
        );
        let plan: serde_json::Value =
            serde_json::from_str(&read(&out.join(slug).join("plan.json"))).unwrap();
        assert_eq!(plan["served"]["kind"], "image-encoder", "{plan}");
        assert_eq!(plan["served"]["label"], slug, "{plan}");
        // The trainer started the server and stopped it with SIGTERM.
        let log = read(&out.join(slug).join("embed-server.log"));
        assert!(
            log.contains("listening on") && log.contains("shutting down"),
            "{log}"
        );
        assert!(log.contains("stopped"), "{log}");
    }
    assert!(first.contains("Random weights: "), "{first}");
    assert!(first.contains("2 models ranked"), "{first}");
    let md = read(&out.join("compare.md"));
    assert!(md.contains("random weights and mean nothing"), "{md}");
    assert!(
        md.contains("(random weights) | image encoder | 1 |"),
        "{md}"
    );
    let models_csv = read(&out.join("models.csv"));
    let rows: Vec<Vec<&str>> = models_csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    // Two models and both references, ranked by IQM (lower first).
    assert_eq!(rows.len(), 4, "{models_csv}");
    let iqm: Vec<f64> = rows.iter().map(|r| r[5].parse().unwrap()).collect();
    assert!(iqm.windows(2).all(|w| w[0] <= w[1]), "{models_csv}");
    assert!(
        iqm.iter().all(|v| v.is_finite() && *v > 0.0),
        "{models_csv}"
    );
    let kinds: Vec<&str> = rows.iter().map(|r| r[2]).collect();
    assert_eq!(
        kinds.iter().filter(|k| **k == "reference").count(),
        2,
        "{models_csv}"
    );
    let combos = read(&out.join("combinations.csv"));
    assert_eq!(combos.lines().count(), 1 + 2 + 2, "{combos}");
    for png in [
        "probe_by_model.png",
        "best_by_model.png",
        "probe_by_kind.png",
        "ranking.png",
    ] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
            .unwrap_or_else(|e| panic!("{png}: {e}"));
    }
    eprintln!("two models swept and compared in {:?}", started.elapsed());

    // Everything finished: no server is started, the tables are the same.
    let again_started = Instant::now();
    let again = sweep_models(
        &out,
        &data,
        &[
            ("--model", model("dinov2")),
            ("--model", model("clip_vision")),
        ],
    );
    assert!(
        again.contains("dinov2: every run finished before; skipped"),
        "{again}"
    );
    assert!(
        again.contains("clip_vision: every run finished before; skipped"),
        "{again}"
    );
    assert!(
        again_started.elapsed().as_secs() < 30,
        "{:?}",
        again_started.elapsed()
    );
    assert_eq!(read(&out.join("compare.md")), md);

    // The same folders compared by hand: the same tables.
    let by_hand = dir.join("by-hand");
    let compared = run_ok(
        Command::new(bin_path("trainer"))
            .args(["sweep", "compare", "--bootstrap-reps", "300", "--out"])
            .arg(&by_hand)
            .arg("--sweeps")
            .arg(out.join("dinov2"))
            .arg(out.join("clip_vision")),
    );
    assert!(compared.contains("6 of 6 runs finished"), "{compared}");
    assert_eq!(read(&by_hand.join("compare.md")), md);
    assert_eq!(read(&by_hand.join("models.csv")), models_csv);

    // One model twice is refused, naming it.
    let twice = Command::new(bin_path("trainer"))
        .args(["sweep", "compare", "--out"])
        .arg(dir.join("twice"))
        .arg("--sweeps")
        .arg(out.join("dinov2"))
        .arg(out.join("dinov2"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&twice.stderr);
    assert!(
        !twice.status.success() && stderr.contains("same model"),
        "{stderr}"
    );

    // A server already running, marked as an embedding VLM (SigLIP's tiny
    // vision tower stands in for one: the flag is what marks it), next to
    // the finished dinov2.
    let siglip = Server::start(&["--model", &model("siglip_vision"), "--max-batch-size", "8"]);
    let third = sweep_models(
        &out,
        &data,
        &[
            ("--model", model("dinov2")),
            ("--embedding-vlm-server", siglip.base_url.clone()),
        ],
    );
    assert!(
        third.contains("dinov2: every run finished before; skipped"),
        "{third}"
    );
    assert!(
        third.contains("siglip_vision: 3 runs: 3 trained"),
        "{third}"
    );
    let kinds = read(&out.join("kinds.csv"));
    let kind_names: Vec<&str> = kinds
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(kind_names, ["image encoder", "embedding VLM"], "{kinds}");
    drop(siglip);

    // An unfinished run is an empty cell with a note.
    let plan = read(&out.join("clip_vision/plan.jsonl"));
    let first_run: serde_json::Value = serde_json::from_str(plan.lines().next().unwrap()).unwrap();
    let summary = out
        .join("clip_vision")
        .join(first_run["run_dir"].as_str().unwrap())
        .join("lam_summary.json");
    std::fs::remove_file(&summary).unwrap();
    let partial = run_ok(
        Command::new(bin_path("trainer"))
            .args(["sweep", "compare", "--bootstrap-reps", "300", "--out"])
            .arg(dir.join("partial"))
            .arg("--sweeps")
            .arg(out.join("dinov2"))
            .arg(out.join("clip_vision")),
    );
    assert!(
        partial.contains("clip_vision: 1 of 3 runs have not finished"),
        "{partial}"
    );
    assert!(partial.contains("5 of 6 runs finished"), "{partial}");
    std::fs::remove_dir_all(&dir).unwrap();
}
