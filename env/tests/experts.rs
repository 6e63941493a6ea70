//! The scripted experts solve their tasks from seeded random resets, as the
//! Python experts do (100% there). An episode counts as a success if the
//! task reports success at any step within the 500-step horizon, the way
//! MetaWorld's evaluation counts it.

use promptlam_env::Task;
use promptlam_env::experts::expert_for;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const EPISODES: u64 = 20;

/// (successes, median first-success step) over `EPISODES` seeded episodes.
fn success_rate(task: Task) -> (u64, usize) {
    let mut env = task.make_env().unwrap();
    let mut expert = expert_for(task).unwrap();
    let mut firsts = Vec::new();
    for seed in 0..EPISODES {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut obs = env.reset(|| rng.random::<f64>()).unwrap();
        for t in 0..promptlam_env::sawyer::MAX_PATH_LENGTH {
            let step = env.step(&expert.act(&obs)).unwrap();
            obs = step.obs;
            if step.success {
                firsts.push(t + 1);
                break;
            }
        }
    }
    firsts.sort_unstable();
    let median = firsts.get(firsts.len() / 2).copied().unwrap_or(0);
    (firsts.len() as u64, median)
}

fn check(task: Task) {
    let (ok, median) = success_rate(task);
    eprintln!("| {task} | {ok}/{EPISODES} | median first success at step {median} |");
    assert!(
        ok * 100 >= 95 * EPISODES,
        "{task}: expert succeeded in {ok}/{EPISODES}"
    );
}

#[test]
fn reach_expert_succeeds() {
    check(Task::Reach);
}

#[test]
fn push_expert_succeeds() {
    check(Task::Push);
}

#[test]
fn pick_place_expert_succeeds() {
    check(Task::PickPlace);
}

#[test]
fn door_open_expert_succeeds() {
    check(Task::DoorOpen);
}

#[test]
fn drawer_open_expert_succeeds() {
    check(Task::DrawerOpen);
}

#[test]
fn drawer_close_expert_succeeds() {
    check(Task::DrawerClose);
}

#[test]
fn button_press_topdown_expert_succeeds() {
    check(Task::ButtonPressTopdown);
}

#[test]
fn peg_insert_side_expert_succeeds() {
    check(Task::PegInsertSide);
}

#[test]
fn window_open_expert_succeeds() {
    check(Task::WindowOpen);
}

#[test]
fn window_close_expert_succeeds() {
    check(Task::WindowClose);
}
