//! `trainer`: the promptlam training command line.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};
use promptlam_env::dataset::Split;
use promptlam_trainer::config::{Config, FdmTarget, Preset};
use promptlam_trainer::data::Trajectories;
use promptlam_trainer::progress::Bar;
use promptlam_trainer::stages::{RunDir, lam};
use promptlam_trainer::{DeviceChoice, doctor};

#[derive(Parser)]
#[command(
    version,
    about = "LAPO, LAPO+VLM, latent BC and action decoding on libtorch"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// What every training stage takes.
#[derive(clap::Args)]
struct RunArgs {
    /// Dataset written by `promptlam-env collect`.
    #[arg(long)]
    dataset: PathBuf,
    /// Folder for the resolved config, metrics, checkpoints and results.
    #[arg(long)]
    run_dir: PathBuf,
    /// lapo-resnet, lapo-trans or lapo-vlm (the paper's tables).
    #[arg(long, default_value = "lapo-resnet")]
    preset: Preset,
    /// A TOML config (keys as in the paper); replaces the preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one key, e.g. --set lam.learning_rate=3e-4 (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "auto")]
    device: DeviceChoice,
    /// Continue the run in --run-dir from its latest checkpoint.
    #[arg(long)]
    resume: bool,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 500)]
    checkpoint_every: usize,
    /// Stop after this many steps in total (checkpointed; --resume continues).
    #[arg(long)]
    max_steps: Option<usize>,
    /// Use only the first N trajectories of the split.
    #[arg(long)]
    limit_trajectories: Option<usize>,
}

impl RunArgs {
    fn resolve_config(&self) -> anyhow::Result<Config> {
        let mut config = match &self.config {
            Some(path) => Config::load(path)?,
            None => Config::preset(self.preset),
        };
        for assignment in &self.overrides {
            config.set(assignment)?;
        }
        Ok(config)
    }
}

#[derive(Subcommand)]
enum Command {
    /// Stage 1: train the latent action model (IDM + FDM) and its action probe.
    TrainLam {
        #[command(flatten)]
        run: RunArgs,
    },
    /// Print a preset's configuration as TOML (a starting point for --config).
    ShowConfig {
        #[arg(long, default_value = "lapo-resnet")]
        preset: Preset,
    },
    /// Check the libtorch stack: devices seen, and Adam steps of a small conv
    /// net whose loss must fall. Prints a JSON report.
    Doctor {
        /// cpu, cuda, cuda:N or auto.
        #[arg(long, default_value = "auto")]
        device: DeviceChoice,
        #[arg(long, default_value_t = 20)]
        steps: usize,
        #[arg(long, default_value_t = 0)]
        seed: i64,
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
        Command::TrainLam { run } => {
            let config = run.resolve_config()?;
            let device = run.device.resolve()?;
            let embedding_key = match &config.lam.target {
                FdmTarget::Embedding(key) => Some(key.as_str()),
                _ => None,
            };
            let data = Trajectories::load(
                &run.dataset,
                Split::Unlabeled,
                run.limit_trajectories,
                embedding_key,
            )?;
            tracing::info!(
                trajectories = data.episodes.len(),
                transitions = data.num_transitions(),
                img_size = data.img_size,
                ?device,
                "loaded dataset"
            );
            let run_dir = RunDir::open(
                &run.run_dir,
                &config,
                run.resume,
                run.checkpoint_every,
                run.max_steps,
            )?;
            let summary = lam::train(&config, Arc::new(data), &run_dir, device, &Bar::new())
                .with_context(|| format!("training the LAM in {}", run.run_dir.display()))?;
            println!("{}", serde_json::to_string_pretty(&summary)?);
        }
        Command::ShowConfig { preset } => print!("{}", Config::preset(preset).to_toml()?),
        Command::Doctor {
            device,
            steps,
            seed,
        } => {
            let report = doctor::run(device.resolve()?, steps, seed)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
        }
    }
    Ok(())
}
