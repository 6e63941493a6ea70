//! The options several `trainer` commands share: the config, a run, and
//! how to reach embed-server.

use std::path::PathBuf;

use promptlam_trainer::DeviceChoice;
use promptlam_trainer::config::{Config, Preset};
use promptlam_trainer::encode::{EncodeOptions, Reduce, Representation, RetryPolicy, Source};
use promptlam_trainer::pipeline::{EncodeSetup, RunOptions, Stages};
use promptlam_trainer::progress::Bar;
use promptlam_trainer::prompts::PromptSpec;
use promptlam_trainer::stages::StageProgress;

/// Where the configuration comes from.
#[derive(clap::Args)]
pub(crate) struct ConfigArgs {
    /// lapo-resnet, lapo-trans or lapo-vlm (the paper's tables), or univla
    /// (the UniVLA baseline on the lapo-trans table).
    #[arg(long, default_value = "lapo-resnet")]
    pub(crate) preset: Preset,
    /// A TOML config (keys as in the paper); replaces the preset.
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// Override one key, e.g. --set lam.learning_rate=3e-4 (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub(crate) overrides: Vec<String>,
}

impl ConfigArgs {
    pub(crate) fn resolve(&self) -> anyhow::Result<Config> {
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

/// What every training stage takes.
#[derive(clap::Args)]
pub(crate) struct RunArgs {
    /// Dataset written by `promptlam-env collect`.
    #[arg(long)]
    pub(crate) dataset: PathBuf,
    /// Folder for the resolved config, metrics, checkpoints and results.
    #[arg(long)]
    pub(crate) run_dir: PathBuf,
    #[command(flatten)]
    pub(crate) config: ConfigArgs,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "auto")]
    pub(crate) device: DeviceChoice,
    /// Continue the run in --run-dir from its latest checkpoint.
    #[arg(long)]
    pub(crate) resume: bool,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 500)]
    pub(crate) checkpoint_every: usize,
    /// Stop after this many steps in total (checkpointed; --resume continues).
    #[arg(long)]
    pub(crate) max_steps: Option<usize>,
    /// Use only the first N trajectories of the split.
    #[arg(long)]
    pub(crate) limit_trajectories: Option<usize>,
}

/// Where and how to compute embeddings with embed-server.
#[derive(clap::Args)]
pub(crate) struct EncodeArgs {
    /// An embed-server URL; repeat to spread the work over replicas.
    #[arg(long = "server", value_name = "URL")]
    pub(crate) servers: Vec<String>,
    /// A template of the paper's table by number (1-8) or name (`best`, see
    /// `trainer prompts`), or a text with [task], [task-obj], [doing task].
    /// Leave out for image encoders (CLIP, DINOv2).
    #[arg(long)]
    pub(crate) prompt: Option<PromptSpec>,
    /// Index into the model's hidden states (-1 last, -2 next-to-last);
    /// several (`-1,-2` or repeated) store one key each, from one pass.
    #[arg(long, default_values_t = [-2], value_delimiter = ',', allow_hyphen_values = true)]
    pub(crate) layer: Vec<i64>,
    /// prompt or generated; several store one key each.
    #[arg(long, default_value = "prompt", value_delimiter = ',')]
    pub(crate) source: Vec<Source>,
    /// mean or last; several store one key each.
    #[arg(long, default_value = "mean", value_delimiter = ',')]
    pub(crate) reduce: Vec<Reduce>,
    /// Frames per request.
    #[arg(long, default_value_t = 32)]
    pub(crate) batch_size: usize,
    /// Requests in flight at once, over all servers.
    #[arg(long, default_value_t = 4)]
    pub(crate) concurrency: usize,
    /// Tries per request before giving up (429, 5xx and lost connections
    /// are retried with exponential backoff).
    #[arg(long, default_value_t = RetryPolicy::default().max_attempts)]
    pub(crate) max_attempts: u32,
}

impl EncodeArgs {
    pub(crate) fn setup(&self) -> EncodeSetup {
        EncodeSetup {
            servers: self.servers.clone(),
            options: EncodeOptions {
                prompt: self.prompt.clone(),
                representations: Representation::grid(&self.layer, &self.source, &self.reduce),
                batch_size: self.batch_size,
                concurrency: self.concurrency,
                limit_trajectories: None,
            },
            retry: RetryPolicy {
                max_attempts: self.max_attempts,
                ..RetryPolicy::default()
            },
        }
    }
}

impl RunArgs {
    pub(crate) fn options(&self) -> anyhow::Result<RunOptions> {
        Ok(RunOptions {
            dataset: self.dataset.clone(),
            run_dir: self.run_dir.clone(),
            device: self.device.resolve()?,
            resume: self.resume,
            checkpoint_every: self.checkpoint_every,
            max_steps: self.max_steps,
            limit_trajectories: self.limit_trajectories,
        })
    }

    /// The run's stages with the config of its flags.
    pub(crate) fn stages(&self) -> anyhow::Result<Stages> {
        Ok(Stages::open(self.options()?, self.config.resolve()?, bar)?)
    }
}

/// A progress bar per stage, on stderr.
pub(crate) fn bar() -> Box<dyn StageProgress> {
    Box::new(Bar::new())
}
