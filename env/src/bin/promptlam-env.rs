//! `promptlam-env`: the Distracting MetaWorld command line.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use promptlam_env::collect::{CollectConfig, Progress, Recorder, collect};
use promptlam_env::distractors::DistractorSpec;
use promptlam_env::grid::render_task_grid;
use promptlam_env::{FrameRenderer, RenderConfig, Task};
use rand::{Rng, SeedableRng};

#[derive(Parser)]
#[command(version, about = "Distracting MetaWorld (MT10) on MuJoCo 3.17")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Collect scripted-expert trajectories into an HDF5 dataset (LAOM layout).
    Collect {
        #[arg(long)]
        task: Task,
        /// Unlabelled (action-free) trajectories.
        #[arg(long, default_value_t = 64)]
        episodes: usize,
        /// Additional action-labelled trajectories (a separate split).
        #[arg(long, default_value_t = 16)]
        labeled: usize,
        #[command(flatten)]
        render: RenderArgs,
        /// none, procedural, or davis:PATH (a DAVIS 2017 folder).
        #[arg(long, default_value = "procedural")]
        distractors: DistractorSpec,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Continue an interrupted collection of the same --out.
        #[arg(long)]
        resume: bool,
        /// Worker threads, each with its own renderer (default: all cores).
        #[arg(long)]
        workers: Option<usize>,
        /// Steps per trajectory (at most the 500-step horizon).
        #[arg(long, default_value_t = 500)]
        episode_steps: usize,
        /// Std of Gaussian noise on the expert's actions.
        #[arg(long, default_value_t = 0.0)]
        action_noise: f64,
    },
    /// Render one frame of a task after a seeded reset to a PNG.
    Render {
        #[arg(long, default_value = "reach")]
        task: Task,
        #[command(flatten)]
        render: RenderArgs,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Benchmark against Python MetaWorld on the same task, in the same run.
    Bench {
        #[arg(long, default_value = "reach")]
        task: Task,
        #[arg(long, default_value_t = 5000)]
        steps: usize,
        #[arg(long, default_value_t = 300)]
        frames: usize,
        /// The project venv's interpreter (made by `make setup`).
        #[arg(long, default_value = ".venv/bin/python")]
        python: PathBuf,
        #[arg(long, default_value = "benches/metaworld_bench.py")]
        script: PathBuf,
    },
    /// A PNG grid of all ten tasks: clean | distracted, for a person to look at.
    Grid {
        #[command(flatten)]
        render: RenderArgs,
        #[arg(long, default_value = "procedural")]
        distractors: DistractorSpec,
        /// Expert steps before the snapshot.
        #[arg(long, default_value_t = 40)]
        steps: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
}

/// Image size and visual settings, shared by the rendering commands.
#[derive(clap::Args)]
struct RenderArgs {
    /// Square image size in pixels.
    #[arg(long, default_value_t = 128)]
    img_size: u32,
    /// Shadow maps (MetaWorld's own setting; ~10x slower on a CPU).
    #[arg(long)]
    shadows: bool,
    /// 4x multisampling (MetaWorld's own setting).
    #[arg(long)]
    multisample: bool,
    /// Draw the table's retaining walls (the paper removes them).
    #[arg(long)]
    table_borders: bool,
}

impl RenderArgs {
    fn config(&self) -> RenderConfig {
        RenderConfig {
            width: self.img_size,
            height: self.img_size,
            shadows: self.shadows,
            multisample: self.multisample,
            hide_table_borders: !self.table_borders,
            ..RenderConfig::default()
        }
    }
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Collect {
            task,
            episodes,
            labeled,
            render,
            distractors,
            seed,
            out,
            resume,
            workers,
            episode_steps,
            action_noise,
        } => {
            let workers = workers
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let config = CollectConfig {
                task,
                episodes,
                labeled,
                render: render.config(),
                distractors,
                seed,
                out,
                resume,
                workers,
                episode_steps,
                action_noise,
            };
            run_collect(&config)?;
        }
        Command::Render {
            task,
            render,
            seed,
            out,
        } => {
            let mut env = task.make_env()?;
            let mut renderer = FrameRenderer::new(env.model_mut(), &render.config())?;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            env.reset(|| rng.random::<f64>())?;
            let frame = renderer.render(env.data_mut())?;
            frame
                .save_png(&out)
                .with_context(|| format!("rendering {task}"))?;
            tracing::info!(task = %task, path = %out.display(), "wrote frame");
        }
        Command::Bench {
            task,
            steps,
            frames,
            python,
            script,
        } => {
            let rust = promptlam_env::bench::rust_rates(task, steps, frames)?;
            let py = promptlam_env::bench::python_rates(&python, &script, task, steps, frames)?;
            println!("| {task} | Rust | Python | Rust/Python |");
            println!("|---|---|---|---|");
            for (name, r, p) in [
                (
                    "env steps/s (physics only)",
                    rust.env_steps_per_s,
                    py.env_steps_per_s,
                ),
                (
                    "step+render/s at 64 px",
                    rust.render_64_fps,
                    py.render_64_fps,
                ),
                (
                    "step+render/s at 128 px",
                    rust.render_128_fps,
                    py.render_128_fps,
                ),
            ] {
                println!("| {name} | {r:.0} | {p:.0} | {:.2}x |", r / p);
            }
        }
        Command::Grid {
            render,
            distractors,
            steps,
            seed,
            out,
        } => {
            let grid = render_task_grid(&render.config(), &distractors, steps, seed)?;
            grid.save_png(&out)?;
            tracing::info!(path = %out.display(), "wrote the task grid (clean | distracted)");
        }
    }
    Ok(())
}

fn run_collect(config: &CollectConfig) -> anyhow::Result<()> {
    // Fail fast on bad input before any worker starts.
    Recorder::new(
        config.task,
        &config.render,
        &config.distractors,
        config.seed,
    )?;
    let total = (config.episodes + config.labeled) as u64;
    let progress = Arc::new(Progress::default());
    let cancel = Arc::new(AtomicBool::new(false));
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template("{spinner} {msg} [{bar:30}] {pos}/{len} episodes, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let started = Instant::now();
    let result = std::thread::scope(|scope| {
        let worker = scope.spawn(|| collect(config, &progress, &cancel));
        while !worker.is_finished() {
            let frames = progress.frames_done.load(Ordering::Relaxed);
            bar.set_position(progress.episodes_done.load(Ordering::Relaxed));
            bar.set_message(format!(
                "{} {:.0} frames/s",
                config.task,
                frames as f64 / started.elapsed().as_secs_f64().max(1e-3)
            ));
            std::thread::sleep(Duration::from_millis(200));
        }
        worker.join()
    });
    bar.finish_and_clear();
    let summary = match result {
        Ok(summary) => summary?,
        Err(_) => anyhow::bail!("a collection worker panicked"),
    };
    tracing::info!(
        path = %config.out.display(),
        episodes = summary.episodes,
        labeled = summary.labeled,
        solved = summary.solved,
        resumed = summary.resumed,
        seconds = started.elapsed().as_secs_f64(),
        "dataset written"
    );
    Ok(())
}
