//! The real promptlam-env binary renders frames and rejects bad input clearly.

use std::process::Command;

use promptlam_tests::bin_path;

#[test]
fn render_writes_an_upright_png_of_the_requested_size() {
    let dir = std::env::temp_dir().join(format!("promptlam-render-{}", std::process::id()));
    let out = dir.join("frame.png");
    let status = Command::new(bin_path("promptlam-env"))
        .args(["render", "--task", "reach", "--img-size", "96", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let img = image::open(&out).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (96, 96));
    // Upright: the sky (top rows) is brighter than the floor (bottom rows).
    let row_mean = |y: u32| {
        (0..96)
            .map(|x| img.get_pixel(x, y).0[2] as f64)
            .sum::<f64>()
            / 96.0
    };
    assert!(
        row_mean(2) > row_mean(93),
        "top {} bottom {}",
        row_mean(2),
        row_mean(93)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn unknown_task_names_the_task_and_the_choices() {
    let out = Command::new(bin_path("promptlam-env"))
        .args([
            "render",
            "--task",
            "fold-laundry",
            "--out",
            "/tmp/never.png",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("fold-laundry") && stderr.contains("pick-place"),
        "{stderr}"
    );
}
