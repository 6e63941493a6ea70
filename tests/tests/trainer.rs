//! The real trainer binary: `doctor` trains, and the CUDA backend is loaded
//! at run time when libtorch's CUDA libraries are reachable.

use std::process::Command;

use promptlam_tests::{bin_path, workspace_root};

fn doctor(envs: &[(&str, String)]) -> serde_json::Value {
    let out = Command::new(bin_path("trainer"))
        .args(["doctor", "--steps", "30", "--device", "auto"])
        .envs(envs.iter().map(|(k, v)| (*k, v.as_str())))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn doctor_trains_a_conv_net_and_the_loss_falls() {
    let report = doctor(&[]);
    let losses: Vec<f64> = report["losses"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(losses.len(), 30);
    let head: f64 = losses[..5].iter().sum();
    let tail: f64 = losses[25..].iter().sum();
    assert!(tail < 0.5 * head, "loss did not fall: {losses:?}");
}

/// With the full PyTorch CUDA stack on LD_LIBRARY_PATH (here: the project
/// venv's torch 2.11, the same build as on the GPU machines), the trainer
/// built against the minimal CPU libtorch loads `libtorch_cuda.so` and
/// libtorch's CUDA backend answers: "no driver" on a CPU box, a GPU on a GPU
/// box. Without it, the backend is absent and libtorch says so.
#[test]
fn cuda_backend_is_loaded_when_its_libraries_are_reachable() {
    let without = doctor(&[]);
    let reason = without["cuda_backend_error"].as_str().unwrap_or_default();
    assert!(
        reason.contains("cannot open shared object file"),
        "{without}"
    );

    let torch_lib = workspace_root().join(".venv/lib/python3.11/site-packages/torch/lib");
    assert!(
        torch_lib.is_dir(),
        "{} missing: run `make setup`",
        torch_lib.display()
    );
    let with = doctor(&[("LD_LIBRARY_PATH", torch_lib.display().to_string())]);
    assert!(with["cuda_backend_error"].is_null(), "{with}");
    if !with["cuda_available"].as_bool().unwrap() {
        let init = with["cuda_init_error"].as_str().unwrap_or_default();
        assert!(init.contains("NVIDIA driver"), "{with}");
    }
}

/// `trainer report` over a folder where one run has finished and another
/// is still going (config.toml only): the finished one is reported, the
/// other listed as unfinished in report.md, report.json and on stderr.
#[test]
fn report_reports_finished_runs_and_lists_unfinished_ones() {
    let root = std::env::temp_dir().join(format!("promptlam-report-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let write = |path: &std::path::Path, text: &str| {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    };
    let done = root.join("runs/reach-s0");
    write(&done.join("config.toml"), "[general]\nseed = 0\n");
    write(
        &done.join("lam_summary.json"),
        r#"{"steps": 2, "final_fdm_loss": 1.0, "final_probe_mse": 0.5}"#,
    );
    write(
        &done.join("metrics.jsonl"),
        "{\"stage\":\"lam\",\"step\":1,\"fdm_loss\":1.0,\"probe_mse\":0.6}\n{\"stage\":\"lam\",\"step\":2,\"fdm_loss\":1.0,\"probe_mse\":0.5}\n",
    );
    let running = root.join("runs/reach-s1");
    write(&running.join("config.toml"), "[general]\nseed = 1\n");
    let out_dir = root.join("report");
    let out = Command::new(bin_path("trainer"))
        .args(["report", "--runs"])
        .arg(root.join("runs"))
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("unfinished") && stderr.contains("reach-s1"),
        "{stderr}"
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["runs"].as_array().unwrap().len(), 1, "{summary}");
    assert_eq!(
        summary["unfinished"][0]["dir"], "../runs/reach-s1",
        "{summary}"
    );
    let md = std::fs::read_to_string(out_dir.join("report.md")).unwrap();
    assert!(
        md.contains("Unfinished runs") && md.contains("reach-s1"),
        "{md}"
    );
    std::fs::remove_dir_all(&root).unwrap();
}
