//! `trainer sweep [plan|run|collect|compare|models]` and `trainer
//! latent-size`: their options and how each step reports.

use std::path::PathBuf;

use clap::Subcommand;

use promptlam_trainer::config::{FdmTarget, Preset};
use promptlam_trainer::prompts::PromptSpec;
use promptlam_trainer::report::stats::Bootstrap;
use promptlam_trainer::{DeviceChoice, sweep};

use crate::args::{EncodeArgs, bar};

/// `trainer sweep [plan|run|collect]`.
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub(crate) struct SweepCommand {
    #[command(subcommand)]
    step: Option<SweepStep>,
    /// The one-command sweep's options (absent with a step).
    #[command(flatten)]
    all: Option<SweepArgs>,
    /// Kept beside `all` (not inside it): clap fills an optional
    /// flattened struct only from its own arguments.
    #[command(flatten)]
    settings: Option<SweepSettings>,
}

#[derive(Subcommand)]
enum SweepStep {
    /// Write every run of the sweep as one line of JSON (OUT/plan.jsonl:
    /// what to encode, what to train, where) and the table's layout
    /// (OUT/plan.json). Asks the server for its model; trains nothing.
    Plan(Box<PlanArgs>),
    /// Do the planned runs at --index: finished ones are skipped, partial
    /// ones resumed; any number of processes may run at once.
    Run {
        /// The sweep's folder (holding plan.jsonl).
        #[arg(long)]
        out: PathBuf,
        /// N, A..B (B excluded) or a comma-separated list, e.g. 0,2,4 or
        /// 0..100; a Slurm array passes $SLURM_ARRAY_TASK_ID.
        #[arg(long, allow_hyphen_values = true)]
        index: String,
        /// Encode on these embed-server URLs instead of the plan's.
        #[arg(long = "server", value_name = "URL")]
        servers: Vec<String>,
        /// cpu, cuda, cuda:N or auto.
        #[arg(long, default_value = "auto")]
        device: DeviceChoice,
    },
    /// Build the ranked table (sweep.csv, sweep.md) and plots from the
    /// planned runs that have finished (the others are empty cells).
    Collect {
        /// The sweep's folder (holding plan.jsonl).
        #[arg(long)]
        out: PathBuf,
    },
    /// Compare sweeps of several models (one folder each, made anywhere):
    /// each model's probe distribution and best combination per task
    /// ranked, pairwise and by kind, every combination ranked
    /// (compare.md, CSVs, PNGs in --out). Unfinished runs are empty cells.
    Compare {
        /// The sweep folders, one per model.
        #[arg(long, num_args = 1.., required = true)]
        sweeps: Vec<PathBuf>,
        /// Folder for the tables and figures.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        compare: CompareSettings,
    },
    /// Sweep a list of models in turn on this machine (starting
    /// embed-server on each and stopping it after, or on servers already
    /// running) into OUT/<model>/, then compare them into OUT. Finished
    /// models are skipped, partial ones resumed.
    Models(Box<ModelsArgs>),
}

/// `trainer sweep`'s and `trainer sweep plan`'s options.
#[derive(clap::Args)]
struct SweepArgs {
    /// An embed-server URL; repeat to spread the encoding over replicas.
    #[arg(long = "server", value_name = "URL", required = true)]
    servers: Vec<String>,
    /// Folder for runs/<task>/<key>/ and the table and plots.
    #[arg(long)]
    out: PathBuf,
    /// The served model is an embedding VLM (VLM2Vec, E5-V, UniME; the
    /// server cannot tell): `sweep compare` groups it with them.
    #[arg(long)]
    embedding_vlm: bool,
    /// The model's name in `sweep compare`'s tables and figures (default:
    /// the last component of its name).
    #[arg(long)]
    label: Option<String>,
}

/// `trainer sweep plan`'s options: the model's and the sweep's.
#[derive(clap::Args)]
struct PlanArgs {
    #[command(flatten)]
    args: SweepArgs,
    #[command(flatten)]
    settings: SweepSettings,
}

/// What every model's sweep is made of: tasks, grid, training.
#[derive(clap::Args)]
struct SweepSettings {
    /// A task's dataset with distractors (repeat, one per task).
    #[arg(long = "dataset", required = true)]
    datasets: Vec<PathBuf>,
    /// The same task collected without distractors, for the LAPO
    /// without-distractors reference (repeat; matched by task).
    #[arg(long = "clean-dataset")]
    clean_datasets: Vec<PathBuf>,
    /// `all` (the paper's eight templates) or template numbers/names, e.g. 1,3,best.
    #[arg(long, default_value = "all")]
    prompts: String,
    #[arg(long, default_value = "-1,-2", allow_hyphen_values = true)]
    layers: String,
    #[arg(long, default_value = "prompt,generated")]
    sources: String,
    #[arg(long, default_value = "mean,last")]
    reduces: String,
    /// Trajectories per task (the paper's benchmark uses 64).
    #[arg(long, default_value_t = 64)]
    limit_trajectories: usize,
    /// Config of the LAPO+VLM runs (default preset lapo-vlm); the LAPO
    /// references take the lapo-resnet preset with the same --set keys.
    #[arg(long, default_value = "lapo-vlm")]
    preset: Preset,
    /// Override one key in every run, e.g. --set lam.num_epochs=10 (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "auto")]
    device: DeviceChoice,
    /// Steps between checkpoints of each run.
    #[arg(long, default_value_t = 500)]
    checkpoint_every: usize,
    /// Frames per encode request.
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Encode requests in flight at once, over all servers.
    #[arg(long, default_value_t = 4)]
    concurrency: usize,
    /// The served model has random weights (a test model): the output then
    /// says its numbers mean nothing.
    #[arg(long)]
    random_weights: bool,
    /// Add the UniVLA baseline, trained on these per-frame features stored
    /// in every dataset (`trainer encode` with DINOv2); needs
    /// --univla-instruction.
    #[arg(long, requires = "univla_instruction")]
    univla_features: Option<String>,
    /// The UniVLA baseline's task-instruction key (`trainer encode
    /// --instruction` with a text encoder).
    #[arg(long, requires = "univla_features")]
    univla_instruction: Option<String>,
    /// The models behind the UniVLA keys have random weights.
    #[arg(long)]
    univla_random_weights: bool,
    /// Add the OTTER baseline: the served CLIP's text-aware features
    /// (`--source otter`, weighted by each task's instruction) as the
    /// target of a run of --preset.
    #[arg(long)]
    otter: bool,
    /// What OTTER weighs the patches by instead of the instruction (`[task]`),
    /// e.g. a shorter text for a text tower with few positions.
    #[arg(long, requires = "otter")]
    otter_prompt: Option<PromptSpec>,
}

/// `trainer sweep compare`'s and `trainer sweep models`' bootstrap.
#[derive(clap::Args)]
struct CompareSettings {
    /// Compare on the tasks every sweep has, instead of refusing sweeps
    /// whose tasks differ (the output names the tasks left out).
    #[arg(long)]
    common_tasks: bool,
    /// Bootstrap replicates of the confidence intervals.
    #[arg(long, default_value_t = 50_000)]
    bootstrap_reps: usize,
}

impl CompareSettings {
    fn bootstrap(&self) -> Bootstrap {
        Bootstrap {
            reps: self.bootstrap_reps,
            ..Bootstrap::default()
        }
    }
}

/// `trainer sweep models`' options.
#[derive(clap::Args)]
struct ModelsArgs {
    /// A model to start `embed-server --model` on (a folder or hub id);
    /// repeat, one per model.
    #[arg(long = "model", value_name = "PATH")]
    models: Vec<String>,
    /// An embedding VLM (VLM2Vec, E5-V, UniME) to start embed-server on.
    #[arg(long = "embedding-vlm", value_name = "PATH")]
    embedding_vlms: Vec<String>,
    /// An embed-server already running, one model per URL.
    #[arg(long = "server", value_name = "URL")]
    servers: Vec<String>,
    /// An embed-server already running an embedding VLM.
    #[arg(long = "embedding-vlm-server", value_name = "URL")]
    embedding_vlm_servers: Vec<String>,
    /// The embed-server binary (default: the one beside this trainer).
    #[arg(long)]
    embed_server: Option<PathBuf>,
    /// One more argument for every embed-server started, e.g.
    /// --server-arg=--device --server-arg=cuda (repeatable).
    #[arg(long = "server-arg", value_name = "ARG", allow_hyphen_values = true)]
    server_args: Vec<String>,
    /// Seconds a started embed-server may take to load its model.
    #[arg(long, default_value_t = 1800)]
    ready_timeout_secs: u64,
    /// Folder for one sweep folder per model (OUT/<model>/) and the
    /// comparison.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    compare: CompareSettings,
    #[command(flatten)]
    settings: SweepSettings,
}

impl ModelsArgs {
    fn options(&self) -> anyhow::Result<sweep::ModelsOptions> {
        let start = |embedding_vlm| {
            move |model: &String| sweep::ModelSource::Start {
                model: model.clone(),
                embedding_vlm,
            }
        };
        let running = |embedding_vlm| {
            move |url: &String| sweep::ModelSource::Running {
                url: url.clone(),
                embedding_vlm,
            }
        };
        let models = self
            .models
            .iter()
            .map(start(false))
            .chain(self.embedding_vlms.iter().map(start(true)))
            .chain(self.servers.iter().map(running(false)))
            .chain(self.embedding_vlm_servers.iter().map(running(true)))
            .collect();
        let embed_server = match &self.embed_server {
            Some(path) => path.clone(),
            None => std::env::current_exe()?.with_file_name("embed-server"),
        };
        Ok(sweep::ModelsOptions {
            models,
            embed_server,
            server_args: self.server_args.clone(),
            ready_timeout: std::time::Duration::from_secs(self.ready_timeout_secs),
            sweep: self.settings.options(Vec::new(), self.out.clone())?,
            device: self.settings.device.resolve()?,
            common_tasks: self.compare.common_tasks,
            bootstrap: self.compare.bootstrap(),
        })
    }
}

/// `trainer latent-size`'s options.
#[derive(clap::Args)]
pub(crate) struct LatentSizeArgs {
    /// A task's dataset with distractors (repeat, one per task).
    #[arg(long = "dataset", required = true)]
    datasets: Vec<PathBuf>,
    /// The same task collected without distractors, for LAPO without
    /// distractors (repeat; matched by task).
    #[arg(long = "clean-dataset")]
    clean_datasets: Vec<PathBuf>,
    /// Folder for runs/<method>/<task>/dim<D>/seed<S>/, the table and plot.
    #[arg(long)]
    out: PathBuf,
    /// The lam.latent_action_dim values (the paper's by default).
    #[arg(long, value_delimiter = ',', default_values_t = sweep::latent_size::PAPER_LATENT_ACTION_DIMS)]
    latent_action_dim: Vec<i64>,
    /// general.seed of the runs (the paper uses three).
    #[arg(long, value_delimiter = ',', default_values_t = [0, 1, 2])]
    seeds: Vec<u64>,
    /// LAPO+VLM's lam.target: embedding:KEY (stored by `trainer encode`)
    /// or embedding:auto (the encode options' key; needs --server); without
    /// it LAPO+VLM is left out.
    #[arg(long)]
    vlm_target: Option<FdmTarget>,
    #[command(flatten)]
    encode: EncodeArgs,
    /// Override one key in every run, e.g. --set lam.num_epochs=10 (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "auto")]
    device: DeviceChoice,
    #[arg(long, default_value_t = 500)]
    checkpoint_every: usize,
    /// Use only the first N trajectories of each unlabelled split.
    #[arg(long)]
    limit_trajectories: Option<usize>,
}

impl LatentSizeArgs {
    pub(crate) fn options(&self) -> anyhow::Result<sweep::latent_size::LatentSizeOptions> {
        Ok(sweep::latent_size::LatentSizeOptions {
            datasets: self.datasets.clone(),
            clean_datasets: self.clean_datasets.clone(),
            out: self.out.clone(),
            latent_action_dims: self.latent_action_dim.clone(),
            seeds: self.seeds.clone(),
            vlm_target: self.vlm_target.clone(),
            encode: self.encode.setup(),
            overrides: self.overrides.clone(),
            device: self.device.resolve()?,
            checkpoint_every: self.checkpoint_every,
            limit_trajectories: self.limit_trajectories,
            progress: bar,
        })
    }
}

impl SweepArgs {
    fn options(&self, settings: &SweepSettings) -> anyhow::Result<sweep::PlanOptions> {
        let mut options = settings.options(self.servers.clone(), self.out.clone())?;
        options.embedding_vlm = self.embedding_vlm;
        options.label = self.label.clone();
        Ok(options)
    }
}

impl SweepSettings {
    fn options(&self, servers: Vec<String>, out: PathBuf) -> anyhow::Result<sweep::PlanOptions> {
        Ok(sweep::PlanOptions {
            datasets: self.datasets.clone(),
            clean_datasets: self.clean_datasets.clone(),
            servers,
            out,
            grid: sweep::GridSpec {
                prompts: sweep::parse_prompts(&self.prompts)?,
                layers: sweep::parse_list("layers", &self.layers)?,
                sources: sweep::parse_list("sources", &self.sources)?,
                reduces: sweep::parse_list("reduces", &self.reduces)?,
            },
            limit_trajectories: self.limit_trajectories,
            preset: self.preset,
            overrides: self.overrides.clone(),
            checkpoint_every: self.checkpoint_every,
            batch_size: self.batch_size,
            concurrency: self.concurrency,
            random_weights: self.random_weights,
            embedding_vlm: false,
            label: None,
            univla: self
                .univla_features
                .clone()
                .zip(self.univla_instruction.clone())
                .map(|(features, instruction)| sweep::UnivlaKeys {
                    features,
                    instruction,
                    random_weights: self.univla_random_weights,
                }),
            otter: self.otter.then(|| {
                self.otter_prompt
                    .clone()
                    .unwrap_or_else(PromptSpec::instruction)
            }),
        })
    }
}

fn print_plan(plan: &sweep::SweepPlan) {
    for note in &plan.header.notes {
        println!("{}", note.replace("**", ""));
    }
    tracing::info!(
        model = %plan.header.model,
        tasks = plan.header.tasks.len(),
        runs = plan.runs.len(),
        "sweep"
    );
}

fn print_tally(tally: &sweep::RunTally) {
    print!(
        "{} runs: {} trained, {} skipped (finished before), {} encode passes",
        tally.runs, tally.trained, tally.skipped, tally.encode_passes
    );
}

fn print_compared(compared: &sweep::Compared, out: &std::path::Path) {
    for note in &compared.notes {
        println!("{}", note.replace("**", ""));
    }
    println!(
        "{} models ranked by their best combination per task ({}); {} of {} runs finished; \
         tables and figures in {}",
        compared.models.len(),
        compared.models.join(" < "),
        compared.finished,
        compared.runs,
        out.join("compare.md").display()
    );
}

pub(crate) fn run_sweep(command: &SweepCommand) -> anyhow::Result<()> {
    match &command.step {
        None => {
            let (Some(args), Some(settings)) = (&command.all, &command.settings) else {
                anyhow::bail!(
                    "give the sweep's options, or a step: plan, run, collect, compare or models"
                );
            };
            let options = args.options(settings)?;
            let device = settings.device.resolve()?;
            let plan = sweep::plan(&options)?;
            print_plan(&plan);
            let indices: Vec<usize> = (0..plan.runs.len()).collect();
            let tally = sweep::run(&options.out, &indices, None, device)?;
            sweep::collect(&options.out)?;
            print_tally(&tally);
            println!("; table in {}", options.out.join("sweep.md").display());
            if settings.random_weights {
                println!("numbers come from random weights and mean nothing");
            }
        }
        Some(SweepStep::Plan(plan_args)) => {
            let (args, settings) = (&plan_args.args, &plan_args.settings);
            let plan = sweep::plan(&args.options(settings)?)?;
            print_plan(&plan);
            println!(
                "{} runs planned in {}; do them with `trainer sweep run --out {} --index 0..{}`",
                plan.runs.len(),
                args.out.join(sweep::plan::RUNS_FILE).display(),
                args.out.display(),
                plan.runs.len()
            );
        }
        Some(SweepStep::Run {
            out,
            index,
            servers,
            device,
        }) => {
            let indices = sweep::run::parse_indices(index)?;
            let servers = (!servers.is_empty()).then_some(servers.as_slice());
            let tally = sweep::run(out, &indices, servers, device.resolve()?)?;
            print_tally(&tally);
            println!();
        }
        Some(SweepStep::Compare {
            sweeps,
            out,
            compare,
        }) => {
            let compared = sweep::compare(&sweep::CompareOptions {
                sweeps: sweeps.clone(),
                out: out.clone(),
                common_tasks: compare.common_tasks,
                bootstrap: compare.bootstrap(),
            })?;
            print_compared(&compared, out);
        }
        Some(SweepStep::Models(args)) => {
            let options = args.options()?;
            let done = sweep::run_models(&options)?;
            for model in &done.models {
                match &model.tally {
                    Some(tally) => {
                        print!("{}: ", model.slug);
                        print_tally(tally);
                        println!();
                    }
                    None => println!("{}: every run finished before; skipped", model.slug),
                }
            }
            print_compared(&done.compared, &args.out);
        }
        Some(SweepStep::Collect { out }) => {
            let found = sweep::collect(out)?;
            println!(
                "{} of {} runs finished ({} diverged, {} missing); table in {}",
                found.finished,
                found.runs,
                found.diverged,
                found.missing,
                out.join("sweep.md").display()
            );
        }
    }
    Ok(())
}
