//! `trainer`: the promptlam training command line.

use clap::{Parser, Subcommand};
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

#[derive(Subcommand)]
enum Command {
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
