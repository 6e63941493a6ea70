//! `trainer sweep` end to end with the real binaries: embed-server on the
//! tiny random-weight DINOv2 (an image encoder, so the grid collapses to
//! layer × reduce), two tiny tasks with and without distractors, the ranked
//! table and both plots, a second invocation that skips every run, and the
//! same sweep as `plan`, two `run` processes and `collect`.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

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

fn collect(task: &str, distractors: &str, out: &Path) {
    run(Command::new(bin_path("promptlam-env"))
        .args([
            "collect",
            "--task",
            task,
            "--episodes",
            "3",
            "--labeled",
            "1",
        ])
        .args(["--img-size", "32", "--episode-steps", "20"])
        .args(["--distractors", distractors, "--seed", "3", "--out"])
        .arg(out));
}

#[test]
fn sweep_ranks_the_grid_with_references_and_resumes() {
    let dir = std::env::temp_dir().join(format!("sweep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let dinov2 = tiny_models().join("dinov2");
    let server = Server::start(&["--model", dinov2.to_str().unwrap(), "--max-batch-size", "8"]);
    let mut data = Vec::new();
    for task in ["reach", "push"] {
        let (noisy, clean) = (
            dir.join(format!("{task}.h5")),
            dir.join(format!("{task}-clean.h5")),
        );
        collect(task, "procedural", &noisy);
        collect(task, "none", &clean);
        data.extend([("--dataset", noisy), ("--clean-dataset", clean)]);
    }
    let out = dir.join("sweep");
    // `trainer sweep` or `trainer sweep plan` (`step`) into `out`.
    let sweep_into = |step: &[&str], out: &Path| {
        let mut cmd = Command::new(bin_path("trainer"));
        cmd.arg("sweep")
            .args(step)
            .args(["--device", "cpu", "--server", &server.base_url])
            .args(["--random-weights", "--limit-trajectories", "2", "--out"])
            .arg(out);
        for (flag, path) in &data {
            cmd.arg(flag).arg(path);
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
        run(&mut cmd)
    };
    let sweep = || sweep_into(&[], &out);
    let first = sweep();
    assert!(
        first.contains("numbers come from random weights and mean nothing"),
        "{first}"
    );
    assert!(first.contains("not promptable"), "{first}");
    // 2 layers x 2 reduces, plus LAPO with and without distractors; 2 tasks.
    assert!(first.contains("12 runs: 12 trained, 0 skipped"), "{first}");
    // One encode pass per task stores all four representations: every frame
    // (2 trajectories x 21 frames x 2 tasks) went through the model once.
    assert!(first.contains("2 encode passes"), "{first}");
    let metrics = reqwest::blocking::get(server.url("/metrics"))
        .and_then(|r| r.text())
        .unwrap();
    assert!(
        metrics
            .lines()
            .any(|l| l == "embed_server_item_passes_total{pass=\"forward\"} 84"),
        "{metrics}"
    );

    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(
        lines[0],
        "rank,model,prompt,layer,source,reduce,reference,probe_mse_reach,probe_mse_push,mean,iqm"
    );
    let rows: Vec<Vec<&str>> = lines[1..].iter().map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 4 + 2, "{csv}");
    let means: Vec<f64> = rows.iter().map(|r| r[9].parse().unwrap()).collect();
    assert!(means.windows(2).all(|w| w[0] <= w[1]), "ranked: {means:?}");
    assert_eq!(rows.iter().filter(|r| r[2] == "noprompt").count(), 4);
    for reference in ["with distractors", "without distractors"] {
        assert_eq!(
            rows.iter().filter(|r| r[6] == reference).count(),
            1,
            "{csv}"
        );
    }
    for r in &rows {
        for v in &r[7..] {
            let v: f64 = v.parse().unwrap();
            assert!(v.is_finite() && v > 0.0, "{csv}");
        }
    }
    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    assert!(md.contains("random weights and mean nothing"), "{md}");
    assert_eq!(
        md.lines().filter(|l| l.starts_with("| ")).count(),
        1 + 6,
        "{md}"
    );
    assert!(md.contains("**LAPO**"), "{md}");
    for png in ["probe_by_model.png", "ranking.png"] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
            .unwrap_or_else(|e| panic!("{png}: {e}"));
    }

    // Everything is done: a second invocation trains nothing.
    let started = Instant::now();
    let second = sweep();
    assert!(
        second.contains("12 runs: 0 trained, 12 skipped (finished before), 0 encode passes"),
        "{second}"
    );
    assert!(started.elapsed().as_secs() < 30, "{:?}", started.elapsed());
    assert_eq!(std::fs::read_to_string(out.join("sweep.csv")).unwrap(), csv);

    // The same sweep planned, run by two processes at once with interleaved
    // indices, then collected, gives the same table (the datasets hold the
    // embeddings already, so both train on the same vectors).
    let spread = dir.join("spread");
    let planned = sweep_into(&["plan"], &spread);
    assert!(planned.contains("12 runs planned"), "{planned}");
    let plan = std::fs::read_to_string(spread.join("plan.jsonl")).unwrap();
    assert_eq!(plan.lines().count(), 12, "{plan}");
    let workers: Vec<_> = ["0,2,4,6,8,10", "1,3,5,7,9,11"]
        .iter()
        .map(|indices| {
            Command::new(bin_path("trainer"))
                .args([
                    "sweep", "run", "--device", "cpu", "--index", indices, "--out",
                ])
                .arg(&spread)
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .expect("start")
        })
        .collect();
    for worker in workers {
        let done = worker.wait_with_output().unwrap();
        let stdout = String::from_utf8_lossy(&done.stdout);
        assert!(
            done.status.success() && stdout.contains("6 runs: 6 trained, 0 skipped"),
            "{stdout}\n{}",
            String::from_utf8_lossy(&done.stderr)
        );
    }
    let collected = run(Command::new(bin_path("trainer"))
        .args(["sweep", "collect", "--out"])
        .arg(&spread));
    assert!(
        collected.contains("12 of 12 runs finished (0 diverged, 0 missing)"),
        "{collected}"
    );
    assert_eq!(
        std::fs::read_to_string(spread.join("sweep.csv")).unwrap(),
        csv
    );
    assert_eq!(
        std::fs::read_to_string(spread.join("sweep.md")).unwrap(),
        md
    );
    // Run again, an index is done: nothing is trained.
    let again = run(Command::new(bin_path("trainer"))
        .args([
            "sweep", "run", "--device", "cpu", "--index", "0..3", "--out",
        ])
        .arg(&spread));
    assert!(again.contains("3 runs: 0 trained, 3 skipped"), "{again}");
    drop(server);
    std::fs::remove_dir_all(&dir).unwrap();
}
