//! `promptlam-env bench`: Rust against Python MetaWorld on the same task in
//! the same run, reported as ratios (never asserted: timings depend on the
//! machine and its load).
//!
//! Measured: env steps/s with uniform random actions (resetting at the
//! horizon), and steps+renders/s at 64 and 128 px with the same camera and
//! visual settings (no shadows, no multisampling) on both sides.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

use crate::render::{FrameRenderer, RenderConfig};
use crate::{EnvError, Task};

/// Rates of one side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rates {
    pub env_steps_per_s: f64,
    pub render_64_fps: f64,
    pub render_128_fps: f64,
}

/// Times the Rust env.
pub fn rust_rates(task: Task, steps: usize, frames: usize) -> Result<Rates, EnvError> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut env = task.make_env()?;
    env.reset(|| rng.random())?;
    let random_action = |rng: &mut ChaCha8Rng| [0; 4].map(|_: i32| rng.random_range(-1.0..1.0));
    let start = Instant::now();
    for _ in 0..steps {
        if env.step(&random_action(&mut rng))?.truncated {
            env.reset(|| rng.random())?;
        }
    }
    let env_steps_per_s = steps as f64 / start.elapsed().as_secs_f64();
    let mut fps = [0.0; 2];
    for (slot, size) in [64u32, 128].into_iter().enumerate() {
        let mut env = task.make_env()?;
        env.reset(|| rng.random())?;
        let config = RenderConfig {
            width: size,
            height: size,
            ..RenderConfig::default()
        };
        let mut renderer = FrameRenderer::new(env.model_mut(), &config)?;
        renderer.render(env.data_mut())?;
        let start = Instant::now();
        for _ in 0..frames {
            if env.step(&random_action(&mut rng))?.truncated {
                env.reset(|| rng.random())?;
            }
            renderer.render(env.data_mut())?;
        }
        fps[slot] = frames as f64 / start.elapsed().as_secs_f64();
    }
    Ok(Rates {
        env_steps_per_s,
        render_64_fps: fps[0],
        render_128_fps: fps[1],
    })
}

/// Times Python MetaWorld through `benches/metaworld_bench.py`.
pub fn python_rates(
    python: &Path,
    script: &Path,
    task: Task,
    steps: usize,
    frames: usize,
) -> Result<Rates, EnvError> {
    let fail = |message: String| EnvError::Bench { message };
    let out = Command::new(python)
        .arg(script)
        .args([
            task.name().to_string(),
            steps.to_string(),
            frames.to_string(),
        ])
        .env("MUJOCO_GL", "egl")
        .env("PYTHONWARNINGS", "ignore")
        .output()
        .map_err(|e| {
            fail(format!(
                "could not run {}: {e}; run `make setup` for the venv",
                python.display()
            ))
        })?;
    if !out.status.success() {
        return Err(fail(String::from_utf8_lossy(&out.stderr).into_owned()));
    }
    let json: Value =
        serde_json::from_slice(&out.stdout).map_err(|e| fail(format!("bad output: {e}")))?;
    let get = |k: &str| {
        json[k]
            .as_f64()
            .ok_or_else(|| fail(format!("missing {k} in {json}")))
    };
    Ok(Rates {
        env_steps_per_s: get("env_steps_per_s")?,
        render_64_fps: get("render_64_fps")?,
        render_128_fps: get("render_128_fps")?,
    })
}
