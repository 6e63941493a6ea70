//! End to end with the real binaries: collect two tiny datasets, run the
//! whole trainer pipeline on each (LAM, BC, decoders, evaluation), and check
//! what every stage leaves in its run folder.

use std::path::Path;
use std::process::Command;

use promptlam_tests::bin_path;

fn run(cmd: &mut Command) {
    let out = cmd.output().expect("start");
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

#[test]
fn pipeline_runs_every_stage_on_two_tiny_tasks() {
    let dir = std::env::temp_dir().join(format!("pipeline-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for task in ["reach", "push"] {
        let data = dir.join(format!("{task}.h5"));
        run(Command::new(bin_path("promptlam-env"))
            .args([
                "collect",
                "--task",
                task,
                "--episodes",
                "4",
                "--labeled",
                "2",
                "--img-size",
                "64",
                "--episode-steps",
                "40",
                "--distractors",
                "procedural",
                "--seed",
                "1",
                "--out",
            ])
            .arg(&data));
        let run_dir = dir.join(format!("run-{task}"));
        run(Command::new(bin_path("trainer"))
            .args(["pipeline", "--device", "cpu", "--dataset"])
            .arg(&data)
            .arg("--run-dir")
            .arg(&run_dir)
            .args([
                "--set",
                "general.frame_stack=2",
                "--set",
                "general.eval_episodes=2",
                "--set",
                "general.eval_max_steps=40",
                "--set",
                "lam.idm_encoder_scale=1",
                "--set",
                "lam.idm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
                "--set",
                "lam.fdm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
                "--set",
                "lam.latent_action_dim=16",
                "--set",
                "lam.num_epochs=2",
                "--set",
                "bc.encoder_scale=1",
                "--set",
                "bc.encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
                "--set",
                "bc.num_epochs=1",
                "--set",
                "decoder.num_labeled_trajectories=[2, 1]",
                "--set",
                "decoder.total_updates=100",
            ]));
        let lam = json(&run_dir.join("lam_summary.json"));
        let probe = lam["final_probe_mse"].as_f64().unwrap();
        assert!(probe.is_finite() && probe > 0.0, "{lam}");
        assert_eq!(
            lam["steps"], 4,
            "160 transitions / batch 64 = 2 steps per epoch, 2 epochs"
        );
        let eval = json(&run_dir.join("eval.json"));
        let results = eval.as_array().unwrap();
        assert_eq!(results.len(), 2);
        for (result, n) in results.iter().zip([2, 1]) {
            assert_eq!(result["task"], task);
            assert_eq!(result["num_labeled_trajectories"], n);
            assert_eq!(result["episodes"], 2);
            let rate = result["success_rate"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&rate));
        }
        let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
        assert!(
            config.contains("frame_stack = 2") && config.contains("total_updates = 100"),
            "resolved config saved"
        );
        let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
        assert!(
            metrics.lines().any(|l| l.contains("\"probe_mse\""))
                && metrics.lines().any(|l| l.contains("\"bc_loss\""))
        );

        // A second pipeline without --resume refuses to overwrite the run.
        let again = Command::new(bin_path("trainer"))
            .args(["pipeline", "--device", "cpu", "--dataset"])
            .arg(&data)
            .arg("--run-dir")
            .arg(&run_dir)
            .args(["--set", "general.frame_stack=2"])
            .output()
            .unwrap();
        assert!(!again.status.success());
        assert!(String::from_utf8_lossy(&again.stderr).contains("different config"));
    }
    // The ladder's references on the same evaluation episodes of reach.
    for (policy, name) in [("expert", "scripted expert"), ("random", "random policy")] {
        let ref_dir = dir.join(format!("reference-{policy}"));
        run(Command::new(bin_path("trainer"))
            .args([
                "eval-reference",
                "--device",
                "cpu",
                "--policy",
                policy,
                "--dataset",
            ])
            .arg(dir.join("reach.h5"))
            .arg("--run-dir")
            .arg(&ref_dir)
            .args([
                "--set",
                "general.eval_episodes=2",
                "--set",
                "general.eval_max_steps=40",
            ]));
        let eval = json(&ref_dir.join("eval.json"));
        assert_eq!(eval[0]["method"], name, "{eval}");
        assert_eq!(
            (eval[0]["task"].as_str(), eval[0]["episodes"].as_u64()),
            (Some("reach"), Some(2))
        );
    }
    // The ladder's ceiling from pixels: BC on the true actions, no LAM.
    let ceiling = dir.join("bc-actions");
    run(Command::new(bin_path("trainer"))
        .args(["bc-actions", "--device", "cpu", "--dataset"])
        .arg(dir.join("reach.h5"))
        .arg("--run-dir")
        .arg(&ceiling)
        .args([
            "--set",
            "general.eval_episodes=2",
            "--set",
            "general.eval_max_steps=40",
            "--set",
            "bc.encoder_scale=1",
            "--set",
            "bc.encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
            "--set",
            "bc.num_epochs=2",
        ]));
    let summary = json(&ceiling.join("bc_actions_summary.json"));
    assert!(summary["steps"].as_u64().unwrap() > 0, "{summary}");
    assert!(
        summary["final_loss"].as_f64().unwrap().is_finite(),
        "{summary}"
    );
    assert!(
        !ceiling.join("lam_summary.json").exists(),
        "no LAM is trained"
    );
    let eval = json(&ceiling.join("eval.json"));
    assert_eq!(eval[0]["method"], "BC (true actions)", "{eval}");
    assert_eq!(eval[0]["episodes"], 2);
    let bad = Command::new(bin_path("trainer"))
        .args(["eval-reference", "--policy", "oracle", "--dataset"])
        .arg(dir.join("reach.h5"))
        .arg("--run-dir")
        .arg(dir.join("reference-oracle"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("use expert or random"));
    let report = dir.join("report");
    run(Command::new(bin_path("trainer"))
        .args(["report", "--runs"])
        .arg(&dir)
        .arg("--out")
        .arg(&report));
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(md.contains("LAPO") && md.contains("IQM"), "{md}");
    assert!(
        md.contains("scripted expert")
            && md.contains("random policy")
            && md.contains("BC (true actions)"),
        "{md}"
    );
    for png in [
        "probe_mse_curve.png",
        "final_probe_mse.png",
        "success_rate.png",
    ] {
        let bytes = std::fs::read(report.join(png)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{png}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
