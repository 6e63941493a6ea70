//! `trainer bench-lam` end to end on a tiny LAM: it trains, times and
//! writes its JSON result.

use std::process::Command;

fn bench_lam(out: &std::path::Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_trainer"))
        .args(["bench-lam", "--device", "cpu", "--img-size", "32"])
        .args([
            "--set",
            "lam.idm_encoder_scale=1",
            "--set",
            "lam.batch_size=8",
        ])
        .args(["--warmup", "1"])
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .expect("the trainer binary runs")
}

#[test]
fn bench_lam_times_steps_and_writes_json() {
    let dir = std::env::temp_dir().join(format!("bench-lam-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = dir.join("result.json");
    let run = bench_lam(&out, &["--steps", "2"]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&out).expect("--out was written")).unwrap();
    let steps = json["step_ms"].as_array().expect("step_ms");
    assert_eq!(steps.len(), 2, "{json}");
    assert!(steps.iter().all(|ms| ms.as_f64().is_some_and(|v| v > 0.0)));
    assert!(
        json["median_ms"].as_f64().is_some_and(|v| v > 0.0),
        "{json}"
    );
    assert!(json["mean_ms"].as_f64().is_some_and(|v| v > 0.0), "{json}");
    assert!(json["final_fdm_loss"].as_f64().is_some_and(f64::is_finite));
    assert!(json["threads"].as_i64().is_some_and(|t| t >= 1));
    assert_eq!(json["model"]["img_size"], 32);
    assert_eq!(json["model"]["batch_size"], 8);
    assert!(json["parameters"]["idm"].as_i64().is_some_and(|n| n > 0));
    assert!(json["parameters"]["fdm"].as_i64().is_some_and(|n| n > 0));
    assert!(!dir.join("result.json.tmp").exists());

    let none = dir.join("none.json");
    let run = bench_lam(&none, &["--steps", "0"]);
    assert!(!run.status.success(), "no timed steps is an error");
    assert!(!none.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}
