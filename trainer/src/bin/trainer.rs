//! `trainer`: the promptlam training command line.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use promptlam_trainer::config::{Config, FdmTarget, Preset};
use promptlam_trainer::encode::{self, EncodeOptions, Reduce, Representation, RetryPolicy, Source};
use promptlam_trainer::pipeline::{EncodeSetup, RunOptions, Stages};
use promptlam_trainer::progress::Bar;
use promptlam_trainer::prompts::{self, PromptSpec};
use promptlam_trainer::stages::StageProgress;
use promptlam_trainer::{DeviceChoice, bench, doctor, sweep};

#[derive(Parser)]
#[command(
    version,
    about = "LAPO, LAPO+VLM, latent BC and action decoding on libtorch"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Where the configuration comes from.
#[derive(clap::Args)]
struct ConfigArgs {
    /// lapo-resnet, lapo-trans or lapo-vlm (the paper's tables), or univla
    /// (the UniVLA baseline on the lapo-trans table).
    #[arg(long, default_value = "lapo-resnet")]
    preset: Preset,
    /// A TOML config (keys as in the paper); replaces the preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one key, e.g. --set lam.learning_rate=3e-4 (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
}

impl ConfigArgs {
    fn resolve(&self) -> anyhow::Result<Config> {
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
struct RunArgs {
    /// Dataset written by `promptlam-env collect`.
    #[arg(long)]
    dataset: PathBuf,
    /// Folder for the resolved config, metrics, checkpoints and results.
    #[arg(long)]
    run_dir: PathBuf,
    #[command(flatten)]
    config: ConfigArgs,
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

/// Where and how to compute embeddings with embed-server.
#[derive(clap::Args)]
struct EncodeArgs {
    /// An embed-server URL; repeat to spread the work over replicas.
    #[arg(long = "server", value_name = "URL")]
    servers: Vec<String>,
    /// A template of the paper's table by number (1-8) or name (`best`, see
    /// `trainer prompts`), or a text with [task], [task-obj], [doing task].
    /// Leave out for image encoders (CLIP, DINOv2).
    #[arg(long)]
    prompt: Option<PromptSpec>,
    /// Index into the model's hidden states (-1 last, -2 next-to-last);
    /// several (`-1,-2` or repeated) store one key each, from one pass.
    #[arg(long, default_values_t = [-2], value_delimiter = ',', allow_hyphen_values = true)]
    layer: Vec<i64>,
    /// prompt or generated; several store one key each.
    #[arg(long, default_value = "prompt", value_delimiter = ',')]
    source: Vec<Source>,
    /// mean or last; several store one key each.
    #[arg(long, default_value = "mean", value_delimiter = ',')]
    reduce: Vec<Reduce>,
    /// Frames per request.
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Requests in flight at once, over all servers.
    #[arg(long, default_value_t = 4)]
    concurrency: usize,
    /// Tries per request before giving up (429, 5xx and lost connections
    /// are retried with exponential backoff).
    #[arg(long, default_value_t = RetryPolicy::default().max_attempts)]
    max_attempts: u32,
}

impl EncodeArgs {
    fn setup(&self) -> EncodeSetup {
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
    fn options(&self) -> anyhow::Result<RunOptions> {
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
    fn stages(&self) -> anyhow::Result<Stages> {
        Ok(Stages::open(self.options()?, self.config.resolve()?, bar)?)
    }
}

/// A progress bar per stage, on stderr.
fn bar() -> Box<dyn StageProgress> {
    Box::new(Bar::new())
}

fn print_json<T: serde::Serialize>(value: &T) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    Ok(())
}

#[derive(Subcommand)]
enum Command {
    /// Embed every frame of a dataset with embed-server and store the
    /// vectors in it (`traj_N/embeddings/KEY`), the LAPO+VLM target.
    /// Resumable: trajectories that have KEY are skipped.
    Encode {
        /// Dataset written by `promptlam-env collect` (changed in place).
        #[arg(long, alias = "data")]
        dataset: PathBuf,
        /// Embed the dataset's task instruction instead (`--prompt`, by
        /// default `[task]`: "open the drawer") with the served model's
        /// text tower, as `/instructions/KEY`: UniVLA's lam.instruction.
        /// Give one --layer (-1: the last hidden state) and --reduce.
        #[arg(long)]
        instruction: bool,
        #[command(flatten)]
        encode: EncodeArgs,
    },
    /// The paper's prompt templates, filled for a task.
    Prompts {
        /// An MT10 task (default: the --dataset's).
        #[arg(long)]
        task: Option<promptlam_env::Task>,
        #[arg(long)]
        dataset: Option<PathBuf>,
    },
    /// Stage 1: train the latent action model (IDM + FDM) and its action probe.
    TrainLam {
        #[command(flatten)]
        run: RunArgs,
    },
    /// Stage 2: latent behaviour cloning on the frozen IDM's latent actions.
    TrainBc {
        #[command(flatten)]
        run: RunArgs,
    },
    /// Stage 3: decoders from latent to true actions, one per
    /// decoder.num_labeled_trajectories entry.
    TrainDecoder {
        #[command(flatten)]
        run: RunArgs,
    },
    /// Success rates of actor + each decoder in the env.
    Eval {
        #[command(flatten)]
        run: RunArgs,
    },
    /// All stages in order (each resumes or skips what is done): encoding
    /// (for an embedding target whose vectors are missing, with --server),
    /// LAM, BC, decoders, evaluation, and a report of the run.
    Pipeline {
        #[command(flatten)]
        run: RunArgs,
        /// lam.target: next, twin, embedding:KEY, or embedding:auto (the key
        /// of the encode options; needs --server).
        #[arg(long)]
        target: Option<FdmTarget>,
        #[command(flatten)]
        encode: EncodeArgs,
    },
    /// The paper's VLM benchmark on small subsets: for the served model,
    /// every prompt x layer x source x reduce combination is encoded and a
    /// LAPO+VLM LAM trained per task, plus LAPO references with and without
    /// distractors; writes a ranked table (sweep.csv, sweep.md) and plots
    /// (probe_by_model.png, ranking.png). Finished runs are skipped on
    /// restart, partial ones resumed. The same as `sweep plan`, `sweep run`
    /// over every index, and `sweep collect`; those spread a sweep over
    /// processes or a cluster (deploy/).
    Sweep(Box<SweepCommand>),
    /// The paper's latent action dimension experiment (Fig. 12): LAPO,
    /// LAPO without distractors (--clean-dataset) and LAPO+VLM
    /// (--vlm-target) at each lam.latent_action_dim, through the whole
    /// pipeline per task and seed; writes latent_size.csv, latent_size.md
    /// and success_rate_by_latent_dim.png (IQM with 95% CIs). Finished runs
    /// are skipped on restart, partial ones resumed.
    LatentSize(Box<LatentSizeArgs>),
    /// IQM and 95% stratified-bootstrap CIs over tasks x seeds, as tables
    /// (report.md, report.json) and PNG plots.
    Report {
        /// Run folders, or folders holding run folders.
        #[arg(long = "runs", required = true, num_args = 1..)]
        runs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Time LAM training steps (the train-lam step) on synthetic frames;
    /// `benches/lam_step_bench.py` compares them with PyTorch.
    BenchLam {
        #[command(flatten)]
        config: ConfigArgs,
        /// cpu, cuda, cuda:N or auto.
        #[arg(long, default_value = "auto")]
        device: DeviceChoice,
        /// Side of the square frames, in pixels.
        #[arg(long, default_value_t = 128)]
        img_size: usize,
        /// Untimed steps first.
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// Timed steps.
        #[arg(long, default_value_t = 5)]
        steps: usize,
        /// Also write the JSON result here (atomically).
        #[arg(long)]
        out: Option<PathBuf>,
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

/// `trainer sweep [plan|run|collect]`.
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct SweepCommand {
    #[command(subcommand)]
    step: Option<SweepStep>,
    /// The one-command sweep's options (absent with a step).
    #[command(flatten)]
    all: Option<SweepArgs>,
}

#[derive(Subcommand)]
enum SweepStep {
    /// Write every run of the sweep as one line of JSON (OUT/plan.jsonl:
    /// what to encode, what to train, where) and the table's layout
    /// (OUT/plan.json). Asks the server for its model; trains nothing.
    Plan(Box<SweepArgs>),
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
}

/// `trainer sweep`'s and `trainer sweep plan`'s options.
#[derive(clap::Args)]
struct SweepArgs {
    /// A task's dataset with distractors (repeat, one per task).
    #[arg(long = "dataset", required = true)]
    datasets: Vec<PathBuf>,
    /// The same task collected without distractors, for the LAPO
    /// without-distractors reference (repeat; matched by task).
    #[arg(long = "clean-dataset")]
    clean_datasets: Vec<PathBuf>,
    /// An embed-server URL; repeat to spread the encoding over replicas.
    #[arg(long = "server", value_name = "URL", required = true)]
    servers: Vec<String>,
    /// Folder for runs/<task>/<key>/ and the table and plots.
    #[arg(long)]
    out: PathBuf,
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

/// `trainer latent-size`'s options.
#[derive(clap::Args)]
struct LatentSizeArgs {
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
    fn options(&self) -> anyhow::Result<sweep::latent_size::LatentSizeOptions> {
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
    fn options(&self) -> anyhow::Result<sweep::PlanOptions> {
        Ok(sweep::PlanOptions {
            datasets: self.datasets.clone(),
            clean_datasets: self.clean_datasets.clone(),
            servers: self.servers.clone(),
            out: self.out.clone(),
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

fn run_sweep(command: &SweepCommand) -> anyhow::Result<()> {
    match &command.step {
        None => {
            let Some(args) = &command.all else {
                anyhow::bail!("give the sweep's options, or a step: plan, run or collect");
            };
            let options = args.options()?;
            let device = args.device.resolve()?;
            let plan = sweep::plan(&options)?;
            print_plan(&plan);
            let indices: Vec<usize> = (0..plan.runs.len()).collect();
            let tally = sweep::run(&options.out, &indices, None, device)?;
            sweep::collect(&options.out)?;
            print_tally(&tally);
            println!("; table in {}", options.out.join("sweep.md").display());
            if args.random_weights {
                println!("numbers come from random weights and mean nothing");
            }
        }
        Some(SweepStep::Plan(args)) => {
            let plan = sweep::plan(&args.options()?)?;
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

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::TrainLam { run } => print_json(&run.stages()?.lam()?)?,
        Command::TrainBc { run } => print_json(&run.stages()?.bc()?)?,
        Command::TrainDecoder { run } => {
            for summary in run.stages()?.decoders()? {
                print_json(&summary)?;
            }
        }
        Command::Eval { run } => print_json(&run.stages()?.eval()?)?,
        Command::Encode {
            dataset,
            instruction: true,
            encode,
        } => {
            let ([layer], [reduce]) = (&encode.layer[..], &encode.reduce[..]) else {
                anyhow::bail!("--instruction stores one embedding: give one --layer and --reduce");
            };
            let client = encode::Client::new(&encode.servers, encode.setup().retry)?;
            let options = encode::InstructionOptions::new(encode.prompt.clone(), *layer, *reduce);
            let summary = encode::encode_instruction(&dataset, &client, &options)?;
            print_json(&summary)?;
            eprintln!(
                "instruction embedding stored as `{key}`; train UniVLA on it with --set lam.instruction={key}",
                key = summary.key
            );
        }
        Command::Encode {
            dataset,
            instruction: false,
            encode,
        } => {
            let setup = encode.setup();
            let (client, plan) = setup.plan(&dataset)?;
            let summary = setup.encode(&dataset, &client, &plan)?;
            print_json(&summary)?;
            eprintln!(
                "embeddings stored as `{key}`; train on them with --set lam.target=embedding:{key}",
                key = summary.key
            );
        }
        Command::Prompts { task, dataset } => {
            let task = match (task, dataset) {
                (Some(task), _) => task,
                (None, Some(dataset)) => encode::dataset_task(&dataset)?,
                (None, None) => anyhow::bail!("give --task TASK or --dataset FILE"),
            };
            for (i, t) in prompts::TEMPLATES.iter().enumerate() {
                println!("{} {:<13} {}", i + 1, t.name, prompts::fill(t.text, task));
            }
        }
        Command::Pipeline {
            run,
            target,
            encode,
        } => {
            let mut config = run.config.resolve()?;
            if let Some(target) = target {
                config.lam.target = target;
            }
            encode.setup().resolve_target(&run.dataset, &mut config)?;
            let stages = Stages::open(run.options()?, config, bar)?;
            let out = stages.all(&mut |summary| {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&summary).unwrap_or_default()
                )
            })?;
            tracing::info!(out = %out.display(), "report written");
        }
        Command::Sweep(command) => run_sweep(&command)?,
        Command::LatentSize(args) => {
            let options = args.options()?;
            let tally = sweep::latent_size::latent_size(&options)?;
            println!(
                "{} runs: {} trained, {} skipped (finished before); table in {}",
                tally.runs,
                tally.trained,
                tally.skipped,
                options
                    .out
                    .join(sweep::latent_size::MARKDOWN_FILE)
                    .display()
            );
        }
        Command::Report { runs, out } => {
            let results = promptlam_trainer::report::collect_runs(&runs)?;
            let summary = promptlam_trainer::report::write_report(&results, &out)?;
            tracing::info!(runs = results.len(), out = %out.display(), "report written");
            println!("{}", serde_json::to_string_pretty(&summary)?);
        }
        Command::BenchLam {
            config,
            device,
            img_size,
            warmup,
            steps,
            out,
        } => {
            let options = bench::BenchOptions {
                img_size,
                warmup,
                steps,
            };
            let result =
                bench::bench_lam(&config.resolve()?, device.resolve()?, options, &Bar::new())?;
            let json = serde_json::to_string_pretty(&result)?;
            if let Some(path) = out {
                promptlam_trainer::io::write_atomic(&path, json.as_bytes())?;
            }
            println!("{json}");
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
