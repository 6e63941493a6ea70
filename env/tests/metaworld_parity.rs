//! Differential test against Python MetaWorld 3.1.1 on MuJoCo 3.17.0.
//!
//! For each task, `tests/parity/metaworld_rollout.py` (run in the project
//! venv) resets the Python env, steps it with the expert plus noise, and
//! records everything; the Rust env is reset to the same object and goal
//! positions and replays the same actions. Tolerances: observations and
//! rewards within 1e-6 absolute, success flags identical.

use std::path::PathBuf;
use std::process::Command;

use promptlam_env::Task;

const STEPS: usize = 150;
const TOL: f64 = 1e-6;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python_rollout(task: Task, seed: u64) -> serde_json::Value {
    let out = std::env::temp_dir().join(format!(
        "mw-{}-{seed}-{}.json",
        task.name(),
        std::process::id()
    ));
    let python = root().join(".venv/bin/python");
    assert!(
        python.is_file(),
        "{} missing: run `make setup`",
        python.display()
    );
    let status = Command::new(python)
        .arg(root().join("tests/parity/metaworld_rollout.py"))
        .args([task.name(), &STEPS.to_string(), &seed.to_string()])
        .arg(&out)
        .env("PYTHONWARNINGS", "ignore")
        .env("MUJOCO_GL", "egl")
        .status()
        .expect("run python");
    assert!(status.success(), "python rollout failed for {task}");
    let text = std::fs::read_to_string(&out).unwrap();
    std::fs::remove_file(&out).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn assert_close(what: &str, rust: &[f64], python: &[f64]) {
    assert_eq!(rust.len(), python.len(), "{what}: length");
    for (i, (r, p)) in rust.iter().zip(python).enumerate() {
        assert!(
            (r - p).abs() <= TOL,
            "{what}[{i}]: rust {r} python {p} (diff {:e})",
            (r - p).abs()
        );
    }
}

fn check(task: Task) {
    let reference = python_rollout(task, 0);
    let mut env = task.make_env().unwrap();
    let obs0 = env.reset_to(&floats(&reference["rand_vec"])).unwrap();
    assert_close(&format!("{task} obs0"), &obs0, &floats(&reference["obs0"]));
    let actions = reference["actions"].as_array().unwrap();
    assert!(actions.len() >= 100, "{task}: only {} steps", actions.len());
    let mut successes = 0;
    for (t, action) in actions.iter().enumerate() {
        let step = env.step(&floats(action)).unwrap();
        assert_close(
            &format!("{task} obs[{t}]"),
            &step.obs,
            &floats(&reference["obs"][t]),
        );
        let py_reward = reference["rewards"][t].as_f64().unwrap();
        assert!(
            (step.reward - py_reward).abs() <= TOL,
            "{task} reward[{t}]: rust {} python {py_reward}",
            step.reward
        );
        assert_eq!(
            step.success,
            reference["success"][t].as_bool().unwrap(),
            "{task} success[{t}]"
        );
        successes += step.success as usize;
    }
    eprintln!(
        "{task}: {} steps match, {successes} successful",
        actions.len()
    );
}

#[test]
fn reach_matches_python_metaworld() {
    check(Task::Reach);
}

#[test]
fn push_matches_python_metaworld() {
    check(Task::Push);
}

#[test]
fn pick_place_matches_python_metaworld() {
    check(Task::PickPlace);
}

#[test]
fn door_open_matches_python_metaworld() {
    check(Task::DoorOpen);
}

#[test]
fn drawer_open_matches_python_metaworld() {
    check(Task::DrawerOpen);
}

#[test]
fn drawer_close_matches_python_metaworld() {
    check(Task::DrawerClose);
}

#[test]
fn button_press_topdown_matches_python_metaworld() {
    check(Task::ButtonPressTopdown);
}

#[test]
fn peg_insert_side_matches_python_metaworld() {
    check(Task::PegInsertSide);
}

#[test]
fn window_open_matches_python_metaworld() {
    check(Task::WindowOpen);
}

#[test]
fn window_close_matches_python_metaworld() {
    check(Task::WindowClose);
}
