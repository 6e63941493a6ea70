//! A picture of the benchmark: every MT10 task, clean | distracted, side by
//! side, after a few expert steps from a seeded reset.

use std::sync::atomic::AtomicU64;

use crate::collect::{Recorder, episode_seed};
use crate::dataset::Split;
use crate::distractors::DistractorSpec;
use crate::render::{RenderConfig, RgbFrame};
use crate::{EnvError, Task};

/// Tasks per row of the grid.
const COLUMNS: usize = 5;

/// Renders the grid: `COLUMNS` task pairs per row, each pair clean | distracted.
pub fn render_task_grid(
    render: &RenderConfig,
    distractors: &DistractorSpec,
    steps: usize,
    seed: u64,
) -> Result<RgbFrame, EnvError> {
    let s = render.width as usize;
    let rows = Task::ALL.len().div_ceil(COLUMNS);
    let (width, height) = (COLUMNS * 2 * s, rows * s);
    let mut pixels = vec![0u8; width * height * 3];
    for (i, task) in Task::ALL.into_iter().enumerate() {
        let mut recorder = Recorder::new(task, render, distractors, seed)?;
        let ep = recorder.record(
            episode_seed(seed, Split::Unlabeled, i),
            steps,
            0.0,
            &AtomicU64::new(0),
        )?;
        let frame_len = s * s * 3;
        let last = ep.len() * frame_len;
        let (row, col) = (i / COLUMNS, i % COLUMNS);
        for (k, frames) in [&ep.obs_clean, &ep.obs].into_iter().enumerate() {
            let frame = &frames[last..last + frame_len];
            let x0 = (2 * col + k) * s;
            for y in 0..s {
                let dst = ((row * s + y) * width + x0) * 3;
                pixels[dst..dst + s * 3].copy_from_slice(&frame[y * s * 3..(y + 1) * s * 3]);
            }
        }
    }
    Ok(RgbFrame {
        width: width as u32,
        height: height as u32,
        pixels,
    })
}
