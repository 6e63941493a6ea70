//! The baselines end to end with the real binaries.
//!
//! UniVLA: per-frame features from embed-server on the tiny random DINOv2
//! (`trainer encode`), the task instruction through a tiny random T5
//! encoder served by embed-server, as UniVLA embeds it (`trainer encode
//! --instruction`), then `trainer pipeline --preset univla` through every
//! stage to success rates and its report, and `trainer sweep` with UniVLA
//! beside LAPO.
//!
//! OTTER: `trainer pipeline` encoding a tiny random CLIP's text-aware
//! features (`--source otter`, weighted by the task instruction) as the
//! LAPO+VLM target, named OTTER in its report, and `trainer sweep --otter`.

use std::path::Path;
use std::process::Command;

use promptlam_tests::{Server, bin_path, otter_models, t5_models, tiny_models};

/// The tiny T5 the instruction goes through, under `t5_models()`: a whole
/// `T5ForConditionalGeneration`, as the released T5 checkpoints are.
const INSTRUCTION_MODEL: &str = "t5_gated";

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().expect("start");
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn json(text: &str) -> serde_json::Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("{e}: {text}"))
}

/// Tiny UniVLA nets and stages, for every command.
const SETS: [&str; 18] = [
    "general.frame_stack=2",
    "general.eval_episodes=1",
    "general.eval_max_steps=20",
    "lam.latent_action_dim=8",
    "lam.idm_hidden_dim=16",
    "lam.idm_num_layers=1",
    "lam.idm_num_heads=2",
    "lam.fdm_hidden_dim=16",
    "lam.fdm_num_layers=1",
    "lam.fdm_num_heads=2",
    "lam.num_epochs=2",
    "lam.batch_size=16",
    "lam.idm_encoder_scale=1",
    "lam.idm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
    "lam.fdm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
    "bc.encoder_scale=1",
    "bc.encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
    "bc.num_epochs=1",
];

fn with_sets(cmd: &mut Command) -> &mut Command {
    for set in SETS {
        cmd.args(["--set", set]);
    }
    cmd
}

fn collect(out: &Path) {
    run(Command::new(bin_path("promptlam-env"))
        .args(["collect", "--task", "reach", "--episodes", "3"])
        .args(["--labeled", "1", "--img-size", "32"])
        .args(["--episode-steps", "20", "--distractors", "procedural"])
        .args(["--seed", "5", "--out"])
        .arg(out));
}

#[test]
fn univla_runs_through_pipeline_and_sweep() {
    let dir = std::env::temp_dir().join(format!("univla-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("reach.h5");
    collect(&data);

    let dinov2 = tiny_models().join("dinov2");
    let image = Server::start(&["--model", dinov2.to_str().unwrap(), "--max-batch-size", "8"]);
    let features = json(&run(Command::new(bin_path("trainer"))
        .args(["encode", "--dataset"])
        .arg(&data)
        .args(["--server", &image.base_url, "--layer", "-1"])));
    let features = features["key"].as_str().unwrap().to_string();

    let text_model = t5_models().join(INSTRUCTION_MODEL);
    let text = Server::start(&["--model", text_model.to_str().unwrap()]);
    let encode_instruction = || {
        json(&run(Command::new(bin_path("trainer"))
            .args(["encode", "--instruction", "--dataset"])
            .arg(&data)
            .args(["--server", &text.base_url, "--layer", "-1"])))
    };
    let instruction = encode_instruction();
    assert_eq!(instruction["text"], "reach the goal position");
    assert_eq!(instruction["encoded"], true);
    let key = instruction["key"].as_str().unwrap().to_string();
    assert!(
        key.contains("__instruction__layer-1-prompt-mean-text__"),
        "{key}"
    );
    let again = encode_instruction();
    assert_eq!(
        (&again["key"], &again["encoded"]),
        (&instruction["key"], &false.into())
    );
    // An image encoder has no text tower to embed the instruction with.
    let refused = Command::new(bin_path("trainer"))
        .args(["encode", "--instruction", "--dataset"])
        .arg(&data)
        .args(["--server", &image.base_url])
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("no text tower"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );

    let run_dir = dir.join("runs/univla");
    run(with_sets(
        Command::new(bin_path("trainer"))
            .args([
                "pipeline",
                "--device",
                "cpu",
                "--preset",
                "univla",
                "--dataset",
            ])
            .arg(&data)
            .arg("--run-dir")
            .arg(&run_dir)
            .args(["--set", &format!("lam.target=embedding:{features}")])
            .args(["--set", &format!("lam.instruction={key}")])
            .args(["--set", "decoder.num_labeled_trajectories=[1]"])
            .args(["--set", "decoder.total_updates=20"]),
    ));
    let read = |name: &str| json(&std::fs::read_to_string(run_dir.join(name)).unwrap());
    // 60 transitions / batch 16 = 3 steps per epoch, one epoch per stage.
    assert_eq!(read("lam_stage1_summary.json")["steps"], 3);
    let lam = read("lam_summary.json");
    assert_eq!(lam["steps"], 3);
    assert!(
        lam["final_probe_mse"].as_f64().unwrap().is_finite(),
        "{lam}"
    );
    let eval = read("eval.json");
    let rate = eval[0]["success_rate"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&rate), "{eval}");
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    for stage in ["\"lam-stage1\"", "\"lam\"", "\"bc\"", "\"decoder-1\""] {
        assert!(metrics.contains(stage), "{stage}: {metrics}");
    }
    let report = std::fs::read_to_string(run_dir.join("report/report.md")).unwrap();
    assert!(report.contains("| UniVLA |"), "{report}");
    // Runs are named from the report's folder, never by this machine's path.
    assert!(!report.contains(&*dir.to_string_lossy()), "{report}");
    assert!(report.contains("| .. | UniVLA | reach |"), "{report}");

    // The sweep: one DINOv2 combination, LAPO and UniVLA.
    let out = dir.join("sweep");
    let swept = run(with_sets(
        Command::new(bin_path("trainer"))
            .args(["sweep", "--device", "cpu", "--server", &image.base_url])
            .args(["--random-weights", "--univla-random-weights"])
            .args([
                "--layers",
                "-1",
                "--reduces",
                "mean",
                "--limit-trajectories",
                "2",
            ])
            .args(["--univla-features", &features, "--univla-instruction", &key])
            .arg("--dataset")
            .arg(&data)
            .arg("--out")
            .arg(&out),
    ));
    assert!(swept.contains("3 runs: 3 trained, 0 skipped"), "{swept}");
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let univla: Vec<&str> = csv
        .lines()
        .find(|l| l.contains(",UniVLA,"))
        .unwrap_or_else(|| panic!("{csv}"))
        .split(',')
        .collect();
    assert_eq!(univla[6], "baseline", "{csv}");
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert!(md.contains("from random-weight models"), "{md}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// What OTTER weighs the patches by here: the tiny CLIP's text tower takes
/// 16 tokens, one too few for reach's whole instruction in its tokenizer.
const TINY_INSTRUCTION: &str = "[task-obj]";

/// Tiny LAPO+VLM nets (the OTTER runs) on top of [`SETS`].
const VLM_SETS: [&str; 2] = ["lam.fdm_num_layers=1", "lam.fdm_expand=1"];

#[test]
fn otter_runs_through_pipeline_and_sweep() {
    let dir = std::env::temp_dir().join(format!("otter-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("reach.h5");
    collect(&data);
    // make_otter.py's CLIP: its text tower takes the instruction's tokens.
    let clip = otter_models().join("clip");
    let server = Server::start(&["--model", clip.to_str().unwrap(), "--max-batch-size", "8"]);
    let otter_sets = |cmd: &mut Command| {
        with_sets(cmd);
        for set in VLM_SETS {
            cmd.args(["--set", set]);
        }
    };

    // The pipeline encodes the missing features itself, then trains on them.
    let run_dir = dir.join("runs/otter");
    let mut pipeline = Command::new(bin_path("trainer"));
    pipeline
        .args(["pipeline", "--device", "cpu", "--preset", "lapo-vlm"])
        .args(["--target", "embedding:auto", "--server", &server.base_url])
        .args([
            "--source",
            "otter",
            "--prompt",
            TINY_INSTRUCTION,
            "--layer",
            "-1",
        ])
        .arg("--dataset")
        .arg(&data)
        .arg("--run-dir")
        .arg(&run_dir)
        .args(["--set", "decoder.num_labeled_trajectories=[1]"])
        .args(["--set", "decoder.total_updates=20"]);
    otter_sets(&mut pipeline);
    run(&mut pipeline);
    let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    let target = config
        .lines()
        .find_map(|l| l.strip_prefix("target = \"embedding:"))
        .unwrap_or_else(|| panic!("{config}"))
        .trim_end_matches('"');
    assert!(
        target.contains("__custom-goal-position__layer-1-otter-mean-"),
        "{target}"
    );
    // One OTTER vector per frame, as wide as CLIP's joint space. (The file
    // is closed before the sweep writes to it: HDF5 locks it.)
    let vectors = hdf5::File::open(&data)
        .and_then(|f| f.dataset(&format!("unlabeled/traj_00000/embeddings/{target}")))
        .and_then(|d| d.read_2d::<f32>())
        .unwrap_or_else(|e| panic!("{target}: {e}"));
    let width = server.get_json("/info")["model"]["otter"]["projection_dim"]
        .as_u64()
        .unwrap() as usize;
    assert_eq!(vectors.dim(), (21, width));
    assert!(vectors.iter().all(|v| v.is_finite()));
    assert_ne!(vectors.row(0), vectors.row(20), "frames differ");
    let eval = json(&std::fs::read_to_string(run_dir.join("eval.json")).unwrap());
    assert!(
        (0.0..=1.0).contains(&eval[0]["success_rate"].as_f64().unwrap()),
        "{eval}"
    );
    let report = std::fs::read_to_string(run_dir.join("report/report.md")).unwrap();
    assert!(report.contains("| .. | OTTER | reach |"), "{report}");

    // The sweep: the CLIP combination (its image features), LAPO and OTTER.
    let sweep = |server: &str, out: &Path| {
        let mut cmd = Command::new(bin_path("trainer"));
        cmd.args(["sweep", "--device", "cpu", "--server", server])
            .args([
                "--random-weights",
                "--otter",
                "--otter-prompt",
                TINY_INSTRUCTION,
            ])
            .args(["--layers", "-1"])
            .args(["--reduces", "mean", "--limit-trajectories", "2"])
            .arg("--dataset")
            .arg(&data)
            .arg("--out")
            .arg(out);
        otter_sets(&mut cmd);
        cmd
    };
    let out = dir.join("sweep");
    let swept = run(&mut sweep(&server.base_url, &out));
    assert!(swept.contains("3 runs: 3 trained, 0 skipped"), "{swept}");
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let otter: Vec<&str> = csv
        .lines()
        .find(|l| l.contains(",OTTER,"))
        .unwrap_or_else(|| panic!("{csv}"))
        .split(',')
        .collect();
    assert_eq!(otter[6], "baseline", "{csv}");
    assert!(otter[7].parse::<f64>().unwrap().is_finite(), "{csv}");
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert!(
        md.contains(
            "`clip`'s text-aware patch features (`source: otter`), weighted by `[task-obj]`"
        ),
        "{md}"
    );

    // A model without OTTER features is refused before anything runs.
    let dinov2 = tiny_models().join("dinov2");
    let image = Server::start(&["--model", dinov2.to_str().unwrap()]);
    let refused = sweep(&image.base_url, &dir.join("refused"))
        .output()
        .unwrap();
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        stderr.contains("--otter needs a server with OTTER features"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
