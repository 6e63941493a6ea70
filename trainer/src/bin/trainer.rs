//! `trainer`: the promptlam training command line.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};
use promptlam_env::dataset::Split;
use promptlam_env::distractors::DistractorSpec;
use promptlam_trainer::config::{Config, FdmTarget, Preset};
use promptlam_trainer::data::Trajectories;
use promptlam_trainer::encode::{
    self, Client, EncodeOptions, Reduce, Representation, RetryPolicy, Source,
};
use promptlam_trainer::progress::Bar;
use promptlam_trainer::prompts::{self, PromptSpec};
use promptlam_trainer::stages::{Quiet, RunDir, bc, decoder, eval, lam};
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
    /// lapo-resnet, lapo-trans or lapo-vlm (the paper's tables).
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
    fn options(&self) -> EncodeOptions {
        EncodeOptions {
            prompt: self.prompt.clone(),
            representations: Representation::grid(&self.layer, &self.source, &self.reduce),
            batch_size: self.batch_size,
            concurrency: self.concurrency,
            limit_trajectories: None,
        }
    }

    /// The client and the key these options give on `dataset`.
    fn plan(&self, dataset: &std::path::Path) -> anyhow::Result<(Client, encode::Plan)> {
        let policy = RetryPolicy {
            max_attempts: self.max_attempts,
            ..RetryPolicy::default()
        };
        let client = Client::new(&self.servers, policy)?;
        let task = encode::dataset_task(dataset)?;
        let plan = encode::plan(&client, &self.options(), task)?;
        Ok((client, plan))
    }

    /// Encodes what `dataset` lacks under `plan`'s key.
    fn encode(
        &self,
        dataset: &std::path::Path,
        client: &Client,
        plan: &encode::Plan,
    ) -> anyhow::Result<encode::EncodeSummary> {
        let summary = encode::encode(dataset, client, plan, &self.options())
            .with_context(|| format!("encoding {}", dataset.display()))?;
        tracing::info!(
            keys = ?summary.keys,
            encoded = summary.trajectories_encoded,
            skipped = summary.trajectories_skipped,
            frames_per_second = format!("{:.1}", summary.frames_per_second),
            "encoded"
        );
        Ok(summary)
    }

    /// The stored key a pipeline trains on for `lam.target=embedding:KEY`:
    /// `auto` stands for these options' key; vectors still missing are
    /// encoded first when a server is given (else loading says they are
    /// missing).
    fn prepare(&self, dataset: &std::path::Path, key: &str) -> anyhow::Result<String> {
        let auto = key == AUTO_KEY;
        if self.servers.is_empty() {
            anyhow::ensure!(
                !auto,
                "lam.target=embedding:{AUTO_KEY} needs --server to derive the key"
            );
            return Ok(key.to_string());
        }
        if !auto && encode::missing(dataset, key)?.is_empty() {
            return Ok(key.to_string());
        }
        let (client, plan) = self.plan(dataset)?;
        anyhow::ensure!(
            plan.keys.len() == 1,
            "a pipeline trains on one embedding: give one --layer, --source and --reduce"
        );
        anyhow::ensure!(
            auto || plan.key() == key,
            "{} lacks embeddings `{key}` and these encode options make `{}`; pass \
             --target embedding:{AUTO_KEY}, or the options that made `{key}`",
            dataset.display(),
            plan.key()
        );
        self.encode(dataset, &client, &plan)?;
        Ok(plan.key().to_string())
    }
}

/// `lam.target=embedding:auto`: the key of the pipeline's encode options.
const AUTO_KEY: &str = "auto";

#[derive(Subcommand)]
enum Command {
    /// Embed every frame of a dataset with embed-server and store the
    /// vectors in it (`traj_N/embeddings/KEY`), the LAPO+VLM target.
    /// Resumable: trajectories that have KEY are skipped.
    Encode {
        /// Dataset written by `promptlam-env collect` (changed in place).
        #[arg(long, alias = "data")]
        dataset: PathBuf,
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
    /// restart, partial ones resumed.
    Sweep(Box<SweepArgs>),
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

/// `trainer sweep`'s options.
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
}

/// One LAM run of a sweep.
struct SweepRun {
    task: String,
    dataset: PathBuf,
    row: usize,
    target: SweepTarget,
}

enum SweepTarget {
    Combination(sweep::Combination),
    /// LAPO, predicting the next frame.
    Lapo,
}

fn preset_with(preset: Preset, overrides: &[String]) -> anyhow::Result<Config> {
    let mut config = Config::preset(preset);
    for assignment in overrides {
        config.set(assignment)?;
    }
    Ok(config)
}

/// `trainer sweep`.
fn run_sweep(args: &SweepArgs) -> anyhow::Result<()> {
    let spec = sweep::GridSpec {
        prompts: sweep::parse_prompts(&args.prompts)?,
        layers: sweep::parse_list("layers", &args.layers)?,
        sources: sweep::parse_list("sources", &args.sources)?,
        reduces: sweep::parse_list("reduces", &args.reduces)?,
    };
    let vlm_config = preset_with(args.preset, &args.overrides)?;
    let mut lapo_config = preset_with(Preset::LapoResnet, &args.overrides)?;
    lapo_config.lam.target = FdmTarget::Next;
    let device = args.device.resolve()?;
    let client = Client::new(&args.servers, RetryPolicy::default())?;
    let model = client.model()?;
    let mut notes = vec![format!(
        "Model `{}` (revision {}, {}), {} trajectories per task.",
        model.name,
        model.revision.as_deref().unwrap_or("none"),
        model.model_type,
        args.limit_trajectories
    )];
    if args.random_weights {
        notes.push(format!(
            "**The model `{}` has random weights: these numbers come from random weights and mean nothing.**",
            model.name
        ));
    }
    let grid = sweep::expand(&spec, model.promptable, model.can_generate);
    notes.extend(grid.notes.iter().cloned());

    // Tasks from the datasets' attributes; clean datasets matched to them.
    let mut tasks: Vec<(String, PathBuf, Option<PathBuf>)> = Vec::new();
    for path in &args.datasets {
        let task = encode::dataset_task(path)?.to_string();
        anyhow::ensure!(
            tasks.iter().all(|t| t.0 != task),
            "two --dataset files hold task {task}"
        );
        tasks.push((task, path.clone(), None));
    }
    for path in &args.clean_datasets {
        let task = encode::dataset_task(path)?.to_string();
        let Some(entry) = tasks.iter_mut().find(|t| t.0 == task) else {
            anyhow::bail!(
                "--clean-dataset {} is task {task}, which no --dataset has",
                path.display()
            );
        };
        anyhow::ensure!(
            entry.2.is_none(),
            "two --clean-dataset files hold task {task}"
        );
        entry.2 = Some(path.clone());
    }
    if args.clean_datasets.is_empty() {
        notes.push(
            "No --clean-dataset given: the LAPO reference without distractors is left out.".into(),
        );
    }

    let mut rows: Vec<sweep::Row> = grid
        .combinations
        .iter()
        .map(|c| sweep::Row {
            kind: sweep::RowKind::Combination {
                model: model.name.clone(),
                combination: c.clone(),
            },
            probe: Default::default(),
        })
        .collect();
    let lapo_row = rows.len();
    rows.push(sweep::Row {
        kind: sweep::RowKind::Reference { distractors: true },
        probe: Default::default(),
    });
    let clean_row = (!args.clean_datasets.is_empty()).then(|| {
        rows.push(sweep::Row {
            kind: sweep::RowKind::Reference { distractors: false },
            probe: Default::default(),
        });
        rows.len() - 1
    });
    let mut runs = Vec::new();
    for (task, dataset, clean) in &tasks {
        for (row, c) in grid.combinations.iter().enumerate() {
            runs.push(SweepRun {
                task: task.clone(),
                dataset: dataset.clone(),
                row,
                target: SweepTarget::Combination(c.clone()),
            });
        }
        runs.push(SweepRun {
            task: task.clone(),
            dataset: dataset.clone(),
            row: lapo_row,
            target: SweepTarget::Lapo,
        });
        if let (Some(clean), Some(row)) = (clean, clean_row) {
            runs.push(SweepRun {
                task: task.clone(),
                dataset: clean.clone(),
                row,
                target: SweepTarget::Lapo,
            });
        }
    }
    for note in &notes {
        println!("{}", note.replace("**", ""));
    }
    tracing::info!(
        model = %model.name,
        combinations = grid.combinations.len(),
        tasks = tasks.len(),
        runs = runs.len(),
        "sweep"
    );

    let bar = indicatif::ProgressBar::new(runs.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "sweep [{bar:30}] {pos}/{len} runs eta {eta} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let (mut trained, mut skipped, mut encode_passes) = (0usize, 0usize, 0usize);
    for run in &runs {
        let row = &rows[run.row];
        bar.set_message(format!("{} {}", run.task, row.label()));
        let (name, config, key) = match &run.target {
            SweepTarget::Combination(c) => {
                let task = run.task.parse()?;
                let single = encode_options(c.prompt.clone(), vec![c.representation()], args);
                let plan = encode::plan(&client, &single, task)?;
                let key = plan.key().to_string();
                let dir = args.out.join("runs").join(&run.task).join(&key);
                if !dir.join("lam_summary.json").exists() {
                    // One pass stores every representation of this prompt and
                    // source (all layers and reduces); later runs find theirs.
                    let shared = encode_options(
                        c.prompt.clone(),
                        grid.combinations
                            .iter()
                            .filter(|o| o.prompt == c.prompt && o.source == c.source)
                            .map(sweep::Combination::representation)
                            .collect(),
                        args,
                    );
                    let plan = encode::plan(&client, &shared, task)?;
                    let summary = encode::encode(&run.dataset, &client, &plan, &shared)
                        .with_context(|| format!("encoding {}", run.dataset.display()))?;
                    if summary.trajectories_encoded > 0 {
                        encode_passes += 1;
                    }
                    tracing::info!(keys = ?summary.keys, encoded = summary.trajectories_encoded, skipped = summary.trajectories_skipped, seconds = summary.seconds, "encoded");
                }
                let mut config = vlm_config.clone();
                config.lam.target = FdmTarget::Embedding(key.clone());
                (key.clone(), config, Some(key))
            }
            SweepTarget::Lapo => {
                let name = if Some(run.row) == clean_row {
                    "lapo-clean"
                } else {
                    "lapo"
                };
                (name.to_string(), lapo_config.clone(), None)
            }
        };
        let dir = args.out.join("runs").join(&run.task).join(&name);
        let summary_path = dir.join("lam_summary.json");
        let summary: lam::LamSummary = if summary_path.exists() {
            skipped += 1;
            serde_json::from_str(&std::fs::read_to_string(&summary_path)?)
                .with_context(|| format!("reading {}", summary_path.display()))?
        } else {
            let run_dir = RunDir::open(&dir, &config, true, args.checkpoint_every, None)?;
            let data = Trajectories::load(
                &run.dataset,
                Split::Unlabeled,
                Some(args.limit_trajectories),
                key.as_deref(),
            )?;
            let summary = lam::train(&config, Arc::new(data), &run_dir, device, &Quiet)
                .with_context(|| format!("train-lam in {}", dir.display()))?;
            trained += 1;
            summary
        };
        tracing::info!(task = %run.task, run = %name, probe_mse = summary.final_probe_mse, "run done");
        rows[run.row]
            .probe
            .insert(run.task.clone(), summary.final_probe_mse);
        bar.inc(1);
    }
    bar.finish_and_clear();

    sweep::rank(&mut rows);
    let task_names: Vec<String> = tasks.iter().map(|t| t.0.clone()).collect();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    sweep::write_outputs(&args.out, &rows, &task_names, &notes)?;
    println!(
        "{} runs: {trained} trained, {skipped} skipped (finished before), {encode_passes} encode passes; table in {}",
        runs.len(),
        args.out.join("sweep.md").display()
    );
    if args.random_weights {
        println!("numbers come from random weights and mean nothing");
    }
    Ok(())
}

/// The sweep's encode options for `representations` under one prompt.
fn encode_options(
    prompt: Option<promptlam_trainer::prompts::PromptSpec>,
    representations: Vec<Representation>,
    args: &SweepArgs,
) -> EncodeOptions {
    EncodeOptions {
        prompt,
        representations,
        batch_size: args.batch_size,
        concurrency: args.concurrency,
        limit_trajectories: Some(args.limit_trajectories),
    }
}

/// A run's resolved config, device and folder, shared by the stages.
struct Stages<'a> {
    args: &'a RunArgs,
    config: Config,
    device: tch::Device,
    run: RunDir,
}

impl<'a> Stages<'a> {
    fn open(args: &'a RunArgs) -> anyhow::Result<Self> {
        Self::with_config(args, args.config.resolve()?)
    }

    fn with_config(args: &'a RunArgs, config: Config) -> anyhow::Result<Self> {
        let device = args.device.resolve()?;
        let run = RunDir::open(
            &args.run_dir,
            &config,
            args.resume,
            args.checkpoint_every,
            args.max_steps,
        )?;
        Ok(Self {
            args,
            config,
            device,
            run,
        })
    }

    fn load(&self, split: Split, limit: Option<usize>) -> anyhow::Result<Arc<Trajectories>> {
        let embedding_key = match &self.config.lam.target {
            FdmTarget::Embedding(key) if split == Split::Unlabeled => Some(key.as_str()),
            _ => None,
        };
        let data = Trajectories::load(&self.args.dataset, split, limit, embedding_key)?;
        tracing::info!(
            split = split.name(),
            trajectories = data.episodes.len(),
            transitions = data.num_transitions(),
            img_size = data.img_size,
            device = ?self.device,
            "loaded dataset"
        );
        Ok(Arc::new(data))
    }

    fn context(&self, stage: &str) -> String {
        format!("{stage} in {}", self.args.run_dir.display())
    }

    fn lam(&self) -> anyhow::Result<()> {
        let data = self.load(Split::Unlabeled, self.args.limit_trajectories)?;
        let summary = lam::train(&self.config, data, &self.run, self.device, &Bar::new())
            .with_context(|| self.context("train-lam"))?;
        println!("{}", serde_json::to_string_pretty(&summary)?);
        Ok(())
    }

    fn bc(&self) -> anyhow::Result<()> {
        let data = self.load(Split::Unlabeled, self.args.limit_trajectories)?;
        let summary = bc::train(&self.config, data, &self.run, self.device, &Bar::new())
            .with_context(|| self.context("train-bc"))?;
        println!("{}", serde_json::to_string_pretty(&summary)?);
        Ok(())
    }

    fn decoders(&self) -> anyhow::Result<()> {
        let counts = &self.config.decoder.num_labeled_trajectories;
        let most = counts.iter().copied().max().unwrap_or(0);
        let labeled = self.load(Split::Labeled, Some(most))?;
        if labeled.episodes.len() < most {
            anyhow::bail!(
                "decoder.num_labeled_trajectories asks for {most} labelled trajectories but {} has {}; collect more with --labeled or lower the counts",
                self.args.dataset.display(),
                labeled.episodes.len()
            );
        }
        for &n in counts {
            let summary = decoder::train(
                &self.config,
                labeled.clone(),
                n,
                &self.run,
                self.device,
                &Bar::new(),
            )
            .with_context(|| self.context("train-decoder"))?;
            println!("{}", serde_json::to_string_pretty(&summary)?);
        }
        Ok(())
    }

    fn eval(&self) -> anyhow::Result<()> {
        let file = hdf5::File::open(&self.args.dataset)
            .with_context(|| format!("opening {}", self.args.dataset.display()))?;
        let info = promptlam_env::dataset::read_info(&self.args.dataset, &file)?;
        let task: promptlam_env::Task = info.task.parse()?;
        let distractors = if self.config.general.disable_distractors {
            DistractorSpec::None
        } else {
            info.distractors.parse()?
        };
        let setup = eval::EvalSetup {
            task,
            img_size: info.img_size,
            distractors,
            max_steps: self.config.general.eval_max_steps,
        };
        let mut results = Vec::new();
        for &n in &self.config.decoder.num_labeled_trajectories {
            let result =
                eval::evaluate(&self.config, &setup, n, &self.run, self.device, &Bar::new())
                    .with_context(|| self.context("eval"))?;
            tracing::info!(labeled = n, success_rate = result.success_rate, "evaluated");
            results.push(result);
        }
        self.run.write_json("eval.json", &results)?;
        println!("{}", serde_json::to_string_pretty(&results)?);
        Ok(())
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
        Command::TrainLam { run } => Stages::open(&run)?.lam()?,
        Command::TrainBc { run } => Stages::open(&run)?.bc()?,
        Command::TrainDecoder { run } => Stages::open(&run)?.decoders()?,
        Command::Eval { run } => Stages::open(&run)?.eval()?,
        Command::Encode { dataset, encode } => {
            let (client, plan) = encode.plan(&dataset)?;
            let summary = encode.encode(&dataset, &client, &plan)?;
            println!("{}", serde_json::to_string_pretty(&summary)?);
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
            if let FdmTarget::Embedding(key) = &config.lam.target {
                config.lam.target = FdmTarget::Embedding(encode.prepare(&run.dataset, key)?);
            }
            let stages = Stages::with_config(&run, config)?;
            stages.lam()?;
            stages.bc()?;
            stages.decoders()?;
            stages.eval()?;
            let results =
                promptlam_trainer::report::collect_runs(std::slice::from_ref(&run.run_dir))?;
            let out = run.run_dir.join("report");
            promptlam_trainer::report::write_report(&results, &out)?;
            tracing::info!(out = %out.display(), "report written");
        }
        Command::Sweep(args) => run_sweep(&args)?,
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
