//! The `trainer` binary on inconsistent datasets and configs: a clear error
//! naming the trajectory or key and exit status 1, never a panic (101).

use std::path::{Path, PathBuf};
use std::process::Command;

use promptlam_env::dataset::{DatasetInfo, Episode, traj_name, write_episode, write_info};

fn episode(img_size: u32, len: usize) -> Episode {
    let fl = (img_size * img_size * 3) as usize;
    Episode {
        episode_seed: 1,
        img_size,
        obs: vec![1; (len + 1) * fl],
        obs_clean: vec![2; (len + 1) * fl],
        states: vec![0.0; (len + 1) * promptlam_env::sawyer::OBS_DIM],
        actions: vec![0.5; len * 4],
        rewards: vec![0.0; len],
        success: vec![0; len],
    }
}

/// A dataset whose file says `img_size` 16, with these unlabelled trajectories.
fn write(dir: &Path, name: &str, episodes: &[Episode]) -> PathBuf {
    let path = dir.join(format!("{name}.h5"));
    let file = hdf5::File::create(&path).unwrap();
    let info = DatasetInfo {
        task: "reach".into(),
        seed: 0,
        img_size: 16,
        camera: "test".into(),
        distractors: "none".into(),
        distractors_enabled: false,
        episode_steps: 4,
        action_noise: 0.0,
    };
    write_info(&file, &info).unwrap();
    let split = file.create_group("unlabeled").unwrap();
    for (i, ep) in episodes.iter().enumerate() {
        write_episode(&split, &traj_name(i), ep).unwrap();
    }
    path
}

fn train_lam(dataset: &Path, run_dir: &Path, extra: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_trainer"))
        .args(["train-lam", "--device", "cpu", "--dataset"])
        .arg(dataset)
        .arg("--run-dir")
        .arg(run_dir)
        .args(extra)
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn inconsistent_datasets_and_zero_batch_sizes_are_errors_not_panics() {
    let dir = std::env::temp_dir().join(format!("trainer-bad-data-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();

    let mixed = write(&dir, "mixed", &[episode(16, 4), episode(8, 4)]);
    let (code, err) = train_lam(&mixed, &dir.join("run-mixed"), &[]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("unlabeled/traj_00001: obs is 8x8 but the file's img_size is 16"),
        "{err}"
    );

    let mut bad = episode(16, 4);
    bad.actions[5] = f32::NAN;
    let nan = write(&dir, "nan", &[episode(16, 4), bad]);
    let (code, err) = train_lam(&nan, &dir.join("run-nan"), &[]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("unlabeled/traj_00001") && err.contains("actions[1][1] is NaN"),
        "{err}"
    );

    let good = write(&dir, "good", &[episode(16, 4)]);
    let (code, err) = train_lam(&good, &dir.join("run-zero"), &["--set", "lam.batch_size=0"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("lam.batch_size") && err.contains("at least 1"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
