//! The real `promptlam-env collect` binary: the dataset it writes, what
//! Python's h5py reads of it, resuming after a kill, and bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use promptlam_env::dataset::{self, Split};

fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_promptlam-env"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("collect-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn collect_args(out: &Path) -> Vec<String> {
    [
        "collect",
        "--task",
        "reach",
        "--episodes",
        "3",
        "--labeled",
        "2",
        "--img-size",
        "32",
        "--episode-steps",
        "60",
        "--distractors",
        "procedural",
        "--seed",
        "5",
        "--workers",
        "2",
        "--out",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([out.display().to_string()])
    .collect()
}

/// All trajectories of a file, per split, in order.
fn read_all(path: &Path) -> Vec<dataset::Episode> {
    let file = hdf5::File::open(path).unwrap();
    let mut out = Vec::new();
    for split in Split::ALL {
        for name in dataset::episode_names(path, &file, split).unwrap() {
            let group = file.group(&format!("{}/{name}", split.name())).unwrap();
            out.push(dataset::read_episode(&group).unwrap());
        }
    }
    out
}

#[test]
fn collect_writes_a_dataset_python_reads_and_resume_after_kill_matches() {
    let dir = scratch("resume");
    let full = dir.join("full.h5");
    assert!(
        Command::new(bin())
            .args(collect_args(&full))
            .status()
            .unwrap()
            .success()
    );
    let episodes = read_all(&full);
    assert_eq!(episodes.len(), 5);
    for ep in &episodes {
        assert_eq!(ep.len(), 60);
        assert_eq!(ep.obs.len(), 61 * 32 * 32 * 3);
        assert_eq!(ep.states.len(), 61 * 39);
        assert!(ep.solved(), "the reach expert solves reach within 60 steps");
    }

    // h5py reads the layout the README promises.
    let python = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    let check = format!(
        "import h5py\nf = h5py.File({:?}, 'r')\nassert f.attrs['task'] == 'reach' and f.attrs['img_size'] == 32\n\
         g = f['labeled/traj_00001']\nassert g['obs'].shape == (61, 32, 32, 3) and g['obs'].dtype == 'uint8'\n\
         assert g['obs_clean'].shape == g['obs'].shape and g['actions'].shape == (60, 4)\n\
         assert g['states'].shape == (61, 39) and g['rewards'].shape == (60,) and g['success'].shape == (60,)\n\
         assert len(f['unlabeled']) == 3 and len(f['labeled']) == 2\nprint('h5py ok')",
        full.display().to_string()
    );
    let out = Command::new(python).args(["-c", &check]).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // Kill a second collection once its first episode is on disk, resume it,
    // and get exactly the same dataset.
    let resumed = dir.join("resumed.h5");
    let parts = dir.join("resumed.h5.parts");
    let log_path = dir.join("killed-collect.log");
    let mut child = Command::new(bin())
        .args(collect_args(&resumed))
        .stderr(Stdio::from(std::fs::File::create(&log_path).unwrap()))
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    let parts_written = || {
        std::fs::read_dir(&parts)
            .map(|d| {
                d.flatten()
                    .filter(|e| e.path().extension().is_some_and(|x| x == "h5"))
                    .count()
            })
            .unwrap_or(0)
    };
    while parts_written() == 0 {
        if let Some(status) = child.try_wait().unwrap() {
            panic!(
                "the collection ended ({status}) before an episode was on disk:\n{}",
                std::fs::read_to_string(&log_path).unwrap_or_default()
            );
        }
        assert!(Instant::now() < deadline, "no episode written in time");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !resumed.exists(),
        "a killed collection leaves no dataset file"
    );

    let refused = Command::new(bin())
        .args(collect_args(&resumed))
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--resume"));

    let mut args = collect_args(&resumed);
    args.push("--resume".into());
    assert!(Command::new(bin()).args(&args).status().unwrap().success());
    let resumed_episodes = read_all(&resumed);
    assert_eq!(resumed_episodes.len(), episodes.len());
    for (i, (a, b)) in resumed_episodes.iter().zip(&episodes).enumerate() {
        assert!(
            a == b,
            "trajectory {i} of the resumed dataset differs from the uninterrupted one"
        );
    }
    assert!(!parts.exists(), "parts are removed once merged");

    let again = Command::new(bin())
        .args(collect_args(&full))
        .output()
        .unwrap();
    assert!(
        !again.status.success(),
        "an existing dataset is never overwritten"
    );
    assert!(String::from_utf8_lossy(&again.stderr).contains("already exists"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn twin_and_distracted_frames_differ_only_in_the_background() {
    let dir = scratch("twin");
    let out = dir.join("twin.h5");
    assert!(
        Command::new(bin())
            .args(collect_args(&out))
            .status()
            .unwrap()
            .success()
    );
    let ep = &read_all(&out)[0];
    let pixels = 32 * 32;
    let is_arm_red = |p: &[u8]| p[0] > 120 && p[1] < 60 && p[2] < 60;
    for t in [0, 30, 60] {
        let (obs, clean) = (
            &ep.obs[t * pixels * 3..(t + 1) * pixels * 3],
            &ep.obs_clean[t * pixels * 3..(t + 1) * pixels * 3],
        );
        let changed = (0..pixels)
            .filter(|i| obs[3 * i..3 * i + 3] != clean[3 * i..3 * i + 3])
            .count();
        // About half the frame is sky and floor; the rest (table, arm) is untouched.
        assert!(
            changed > pixels / 5 && changed < pixels * 4 / 5,
            "frame {t}: {changed} of {pixels} pixels changed"
        );
        let red_clean = (0..pixels)
            .filter(|i| is_arm_red(&clean[3 * i..3 * i + 3]))
            .count();
        let red_kept = (0..pixels)
            .filter(|i| {
                is_arm_red(&clean[3 * i..3 * i + 3])
                    && obs[3 * i..3 * i + 3] == clean[3 * i..3 * i + 3]
            })
            .count();
        assert!(
            red_clean > 20,
            "frame {t}: the red arm is visible ({red_clean} px)"
        );
        assert_eq!(
            red_kept, red_clean,
            "frame {t}: the arm's pixels are identical in both frames"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_inputs_name_the_problem() {
    let run = |args: &[&str]| {
        let out = Command::new(bin()).args(args).output().unwrap();
        assert!(!out.status.success(), "{args:?} should fail");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = run(&[
        "collect",
        "--task",
        "reach",
        "--distractors",
        "davis:/no/such/davis",
        "--out",
        "/tmp/x.h5",
    ]);
    assert!(err.contains("/no/such/davis"), "{err}");
    let err = run(&[
        "collect",
        "--task",
        "reach",
        "--img-size",
        "2048",
        "--out",
        "/tmp/x.h5",
    ]);
    assert!(
        err.contains("offscreen buffer") && err.contains("--img-size"),
        "{err}"
    );
    let err = run(&[
        "collect",
        "--task",
        "reach",
        "--distractors",
        "tv",
        "--out",
        "/tmp/x.h5",
    ]);
    assert!(err.contains("davis:PATH"), "{err}");
}

/// Frame 0 of an episode is a function of that episode alone: an env that
/// ran another episode before renders it exactly as a fresh one does (for
/// every task; with distractors, so the twin, the mask and compositing are
/// all covered).
#[test]
fn frame_zero_does_not_depend_on_the_previous_episode() {
    use promptlam_env::Task;
    use promptlam_env::distractors::DistractorSpec;
    use promptlam_env::observed::ObservedEnv;
    use promptlam_env::render::RenderConfig;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    let render = RenderConfig {
        width: 64,
        height: 64,
        ..RenderConfig::default()
    };
    let spec = DistractorSpec::Procedural;
    let draws = |seed: u64| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        move || rng.random::<f64>()
    };
    let mut differing = Vec::new();
    for task in Task::ALL {
        let mut fresh = ObservedEnv::new(task, &render, &spec, 0).unwrap();
        fresh.reset(draws(2), 7).unwrap();
        let expected = fresh.frames().unwrap();

        let mut used = ObservedEnv::new(task, &render, &spec, 0).unwrap();
        used.reset(draws(1), 3).unwrap();
        used.frames().unwrap();
        for _ in 0..3 {
            used.step(&[0.5, -0.5, 0.5, 1.0]).unwrap();
            used.frames().unwrap();
        }
        used.reset(draws(2), 7).unwrap();
        let got = used.frames().unwrap();
        if got != expected {
            let px =
                |a: &[u8], b: &[u8]| a.chunks(3).zip(b.chunks(3)).filter(|(x, y)| x != y).count();
            differing.push(format!(
                "{}: {} distracted, {} clean pixels differ",
                task.name(),
                px(&got.distracted, &expected.distracted),
                px(&got.clean, &expected.clean)
            ));
        }
    }
    assert!(differing.is_empty(), "{differing:?}");
}

/// `collect` gives the same pixels whichever worker recorded an episode and
/// what that worker recorded before: one worker, two workers, and a resumed
/// run (its parts folder already holding some episodes) agree byte for byte.
#[test]
fn collected_frames_do_not_depend_on_workers_or_resume() {
    let dir = scratch("workers");
    let args = |out: &Path, workers: &str| -> Vec<String> {
        [
            "collect",
            "--task",
            "push",
            "--episodes",
            "4",
            "--labeled",
            "1",
            "--img-size",
            "48",
            "--episode-steps",
            "4",
            "--distractors",
            "procedural",
            "--seed",
            "3",
            "--workers",
            workers,
            "--out",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([out.display().to_string()])
        .collect()
    };
    let collect = |args: &[String]| {
        let out = Command::new(bin()).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let two = dir.join("two.h5");
    collect(&args(&two, "2"));
    let one = dir.join("one.h5");
    collect(&args(&one, "1"));

    // A resumed run: the parts folder of an interrupted collection, holding
    // episodes 1 and 3 and the labelled one, as `collect` writes them.
    let resumed = dir.join("resumed.h5");
    let parts = dir.join("resumed.h5.parts");
    std::fs::create_dir_all(&parts).unwrap();
    let reference = read_all(&two);
    for (index, split, name) in [
        (1, Split::Unlabeled, "unlabeled_00001"),
        (3, Split::Unlabeled, "unlabeled_00003"),
        (4, Split::Labeled, "labeled_00000"),
    ] {
        let file = hdf5::File::create(parts.join(format!("{name}.h5"))).unwrap();
        assert_eq!(split == Split::Labeled, index == 4);
        dataset::write_episode(&file, "episode", &reference[index]).unwrap();
    }
    let mut resume_args = args(&resumed, "1");
    resume_args.push("--resume".into());
    collect(&resume_args);

    for (name, path) in [("--workers 1", &one), ("resumed", &resumed)] {
        let episodes = read_all(path);
        assert_eq!(episodes.len(), reference.len());
        for (i, (a, b)) in episodes.iter().zip(&reference).enumerate() {
            let frames = |obs: &[u8]| {
                obs.chunks(48 * 48 * 3)
                    .map(<[u8]>::to_vec)
                    .collect::<Vec<_>>()
            };
            let differing: Vec<usize> = frames(&a.obs)
                .iter()
                .zip(frames(&b.obs))
                .zip(frames(&a.obs_clean).iter().zip(frames(&b.obs_clean)))
                .enumerate()
                .filter(|(_, ((x, y), (cx, cy)))| *x != y || *cx != cy)
                .map(|(t, _)| t)
                .collect();
            assert!(
                differing.is_empty(),
                "{name}: trajectory {i} differs from --workers 2 in frames {differing:?}"
            );
            assert!(a == b, "{name}: trajectory {i} differs from --workers 2");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
