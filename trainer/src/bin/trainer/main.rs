//! `trainer`: the promptlam training command line.

mod args;
mod sweep_command;

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use promptlam_trainer::config::{Config, FdmTarget, Preset};
use promptlam_trainer::pipeline::Stages;
use promptlam_trainer::progress::Bar;
use promptlam_trainer::stages::eval::Reference;
use promptlam_trainer::{DeviceChoice, bench, doctor, encode, prompts, sweep};

use args::{ConfigArgs, EncodeArgs, RunArgs, bar};
use sweep_command::{LatentSizeArgs, SweepCommand, run_sweep};

#[derive(Parser)]
#[command(
    version,
    about = "LAPO, LAPO+VLM, latent BC and action decoding on libtorch"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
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
    /// A reference of the success ladder on the same evaluation episodes of
    /// the dataset's task: the scripted expert on the state (the ceiling),
    /// or uniformly random actions (chance); writes eval.json under its
    /// name, which reports put beside the methods.
    EvalReference {
        #[command(flatten)]
        run: RunArgs,
        /// expert or random.
        #[arg(long)]
        policy: Reference,
    },
    /// The success ladder's ceiling from pixels: behaviour cloning on the
    /// true actions of every unlabelled trajectory (latent BC's net and bc.*
    /// keys; no LAM), then its evaluation; writes eval.json under "BC (true
    /// actions)", which reports put beside the methods.
    BcActions {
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
        /// Run folders, or folders holding run folders; unfinished ones (no
        /// lam_summary.json or eval.json yet) are listed and left out.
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
        Command::BcActions { run } => {
            let (summary, result) = run.stages()?.action_bc()?;
            print_json(&summary)?;
            print_json(&result)?;
        }
        Command::EvalReference { run, policy } => {
            print_json(&run.stages()?.eval_reference(policy)?)?
        }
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
            let collected = promptlam_trainer::report::collect_runs(&runs)?;
            let summary = promptlam_trainer::report::write_report(&collected, &out)?;
            if !collected.unfinished.is_empty() {
                eprintln!(
                    "left out {} unfinished run(s) (listed in {}):",
                    collected.unfinished.len(),
                    out.join("report.md").display()
                );
                for u in &collected.unfinished {
                    eprintln!("  {}: {}", u.dir.display(), u.why);
                }
            }
            tracing::info!(runs = collected.runs.len(), unfinished = collected.unfinished.len(), out = %out.display(), "report written");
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
