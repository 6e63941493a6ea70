//! `scripts/gpu-check.sh --dry-run`: the GPU check's every step end to end
//! on the CPU (the CPU binaries in a bundle laid out as for the GPU machine,
//! the tiny models of every family, a tiny stand-in for Molmo-7B-D), and
//! the summary it writes.

use std::process::Command;

use promptlam_tests::{
    bin_path, llava_models, qwen_vl_models, run_ok, tiny_models, workspace_root,
};
use serde_json::Value;

const FAMILIES: [&str; 7] = [
    "clip",
    "siglip",
    "dinov2",
    "molmo",
    "qwen2_vl",
    "llava_next",
    "llava_onevision",
];

#[test]
fn gpu_check_dry_run_runs_every_step_and_writes_the_summary() {
    // The script bundles the binaries of target/debug, which these are.
    assert!(bin_path("embed-server").starts_with(workspace_root().join("target/debug")));
    let out = std::env::temp_dir().join(format!("gpu-check-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    // The tiny models the other tests made already, rather than anew.
    let made = format!(
        "make_tiny_models.py={},make_qwen_vl.py={},make_llava.py={}",
        tiny_models().display(),
        qwen_vl_models().display(),
        llava_models().display()
    );
    let log = Command::new(workspace_root().join("scripts/gpu-check.sh"))
        .arg("--dry-run")
        .env("OUT", &out)
        .env("PROMPTLAM_PARITY_OUTPUTS", made)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&log.stderr);
    let summary: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("summary.json"))
            .unwrap_or_else(|e| panic!("no summary.json ({e}):\n{stderr}")),
    )
    .unwrap();
    let steps = &summary["steps"];
    for step in ["doctor", "lam_step", "parity", "molmo_7b"] {
        assert_eq!(steps[step]["ok"], true, "{step}: {}\n{stderr}", steps[step]);
    }
    assert!(log.status.success(), "{stderr}");
    assert_eq!(summary["device"], "cpu");

    let doctor = &steps["doctor"]["result"];
    assert_eq!(doctor["cuda_available"], false, "{doctor}");

    let lam = &steps["lam_step"]["result"];
    assert!(lam["tch"]["median_ms"].as_f64().unwrap() > 0.0, "{lam}");
    assert!(lam["ratio_tch_over_pytorch"].as_f64().unwrap() > 0.0);

    // CPU against CPU: f32 is the same computation, bf16 within its bounds.
    let parity = &steps["parity"]["result"];
    for family in FAMILIES {
        let r = &parity[family];
        assert_eq!(r["f32"]["max_rel_l2"], 0.0, "{family}: {r}");
        let bf16 = r["bf16"]["max_rel_l2"].as_f64().unwrap();
        assert!(bf16 > 0.0 && bf16 <= 5e-2, "{family}: {r}");
        assert_eq!(r["bf16"]["ok"], true, "{family}: {r}");
    }

    let molmo = &steps["molmo_7b"]["result"];
    assert_eq!(molmo["config"], "tiny stand-in (dry run)");
    for batch in ["1", "8", "32"] {
        assert!(
            molmo["images_per_s"][batch].as_f64().unwrap() > 0.0,
            "{molmo}"
        );
    }
    let frames = molmo["dataset_frames"].as_f64().unwrap();
    assert_eq!(frames, 5000.0 * 501.0);
    let best = ["1", "8", "32"]
        .iter()
        .map(|b| molmo["images_per_s"][b].as_f64().unwrap())
        .fold(0.0, f64::max);
    let hours = molmo["dataset_encode_hours"].as_f64().unwrap();
    assert!((hours - frames / best / 3600.0).abs() < 1e-9 * hours.max(1.0));
    assert!(molmo["memory_mib"].as_f64().unwrap() > 0.0);

    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    for needle in [
        "## doctor",
        "## lam_step",
        "## parity",
        "## molmo_7b",
        "llava_onevision",
    ] {
        assert!(md.contains(needle), "{needle} not in summary.md:\n{md}");
    }
    run_ok(Command::new("rm").arg("-rf").arg(&out));
}
