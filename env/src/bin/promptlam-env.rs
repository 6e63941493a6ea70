//! `promptlam-env`: the Distracting MetaWorld command line.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use mujoco_rs::prelude::MjData;
use promptlam_env::{FrameRenderer, RenderConfig, Task};

#[derive(Parser)]
#[command(version, about = "Distracting MetaWorld (MT10) on MuJoCo 3.17")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render one frame of a task's initial scene to a PNG.
    Render {
        #[arg(long, default_value = "reach")]
        task: Task,
        #[arg(long, default_value_t = 128)]
        img_size: u32,
        /// Physics steps to run before rendering.
        #[arg(long, default_value_t = 0)]
        steps: usize,
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Render {
            task,
            img_size,
            steps,
            out,
        } => {
            let mut model = task.load_model()?;
            let config = RenderConfig {
                width: img_size,
                height: img_size,
                ..RenderConfig::default()
            };
            let mut renderer = FrameRenderer::new(&mut model, &config)?;
            let mut data = MjData::new(&model);
            // Kinematics must be computed before the first frame.
            data.forward();
            for _ in 0..steps {
                data.step();
            }
            let frame = renderer.render(&mut data)?;
            frame
                .save_png(&out)
                .with_context(|| format!("rendering {task}"))?;
            tracing::info!(task = %task, path = %out.display(), "wrote frame");
        }
    }
    Ok(())
}
