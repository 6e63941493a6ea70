//! `trainer latent-size` end to end with the real binaries: embed-server on
//! the tiny random-weight DINOv2 for the LAPO+VLM target, one tiny task with
//! and without distractors, two latent action dimensions × three methods
//! through the whole pipeline, the table and the plot; a second invocation
//! skips every run.

use std::path::Path;
use std::process::Command;

use promptlam_tests::{Server, bin_path, tiny_models};

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().expect("start");
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn collect(distractors: &str, out: &Path) {
    run(Command::new(bin_path("promptlam-env"))
        .args(["collect", "--task", "reach", "--episodes", "3"])
        .args([
            "--labeled",
            "1",
            "--img-size",
            "64",
            "--episode-steps",
            "20",
        ])
        .args(["--distractors", distractors, "--seed", "3", "--out"])
        .arg(out));
}

#[test]
fn latent_size_runs_every_method_and_dimension_to_success_rates() {
    let dir = std::env::temp_dir().join(format!("latent-size-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let dinov2 = tiny_models().join("dinov2");
    let server = Server::start(&["--model", dinov2.to_str().unwrap(), "--max-batch-size", "8"]);
    let (noisy, clean) = (dir.join("reach.h5"), dir.join("reach-clean.h5"));
    collect("procedural", &noisy);
    collect("none", &clean);
    let out = dir.join("latent");
    let latent_size = || {
        let mut cmd = Command::new(bin_path("trainer"));
        cmd.args(["latent-size", "--device", "cpu", "--dataset"])
            .arg(&noisy)
            .arg("--clean-dataset")
            .arg(&clean)
            .args(["--latent-action-dim", "8,16", "--seeds", "0"])
            .args([
                "--vlm-target",
                "embedding:auto",
                "--server",
                &server.base_url,
            ])
            .arg("--out")
            .arg(&out);
        for set in [
            "general.frame_stack=2",
            "general.eval_episodes=1",
            "general.eval_max_steps=20",
            "lam.idm_encoder_scale=1",
            "lam.idm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
            "lam.fdm_encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
            "lam.fdm_hidden_dim=32",
            "lam.fdm_num_layers=1",
            "lam.num_epochs=1",
            "bc.encoder_scale=1",
            "bc.encoder_channels=[4, 4, 8, 8, 8, 8, 8]",
            "bc.num_epochs=1",
            "decoder.num_labeled_trajectories=[1]",
            "decoder.total_updates=20",
        ] {
            cmd.args(["--set", set]);
        }
        run(&mut cmd)
    };
    let first = latent_size();
    assert!(first.contains("6 runs: 6 trained, 0 skipped"), "{first}");
    for method in ["lapo", "lapo-clean", "lapo-vlm"] {
        for dim in [8, 16] {
            let run_dir = out.join(format!("runs/{method}/reach/dim{dim}/seed0"));
            let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
            assert!(
                config.contains(&format!("latent_action_dim = {dim}")),
                "{config}"
            );
            assert!(run_dir.join("eval.json").is_file(), "{method} {dim}");
        }
    }

    let csv = std::fs::read_to_string(out.join("latent_size.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert!(
        lines[0].starts_with("method,latent_action_dim,num_labeled_trajectories,runs,"),
        "{csv}"
    );
    let mut cells: Vec<(String, String)> = lines[1..]
        .iter()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f[2], "1", "{csv}");
            let iqm: f64 = f[6].parse().unwrap();
            assert!((0.0..=1.0).contains(&iqm), "{csv}");
            (f[0].to_string(), f[1].to_string())
        })
        .collect();
    cells.sort();
    let mut expected: Vec<(String, String)> = ["LAPO", "LAPO w/o distractors", "LAPO+VLM"]
        .iter()
        .flat_map(|m| ["16", "8"].map(|d| (m.to_string(), d.to_string())))
        .collect();
    expected.sort();
    assert_eq!(cells, expected, "every method × dimension: {csv}");
    let md = std::fs::read_to_string(out.join("latent_size.md")).unwrap();
    assert_eq!(
        md.lines().filter(|l| l.starts_with("| ")).count(),
        1 + 6,
        "{md}"
    );
    let bytes = std::fs::read(out.join("success_rate_by_latent_dim.png")).unwrap();
    image::load_from_memory_with_format(&bytes, image::ImageFormat::Png).unwrap();

    // Restarted, it trains nothing and writes the same table.
    let second = latent_size();
    assert!(second.contains("6 runs: 0 trained, 6 skipped"), "{second}");
    assert_eq!(
        std::fs::read_to_string(out.join("latent_size.csv")).unwrap(),
        csv
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
