//! The pipeline: the stages in the paper's order (LAM, latent BC, decoders,
//! evaluation) over one run folder, and the `embedding:auto` rule that
//! encodes a dataset first when an embedding target lacks its vectors.
//! Options are plain structs, so the CLI, the sweep and tests call the same
//! code. A new stage is a file in `stages/` and a method here.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use promptlam_env::dataset::Split;
use promptlam_env::distractors::DistractorSpec;

use crate::TrainerError;
use crate::config::{Config, FdmTarget, Method};
use crate::data::Trajectories;
use crate::encode::{self, Client, ClientError, EncodeError, EncodeOptions, RetryPolicy};
use crate::report::ReportError;
use crate::run_folder;
use crate::run_folder::LamSummary;
use crate::stages::{self, RunDir, StageProgress, bc, decoder, eval};

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{stage} in {}: {source}", .dir.display())]
    Stage {
        stage: &'static str,
        dir: PathBuf,
        #[source]
        source: TrainerError,
    },
    #[error("encoding {}: {source}", .path.display())]
    Encoding {
        path: PathBuf,
        #[source]
        source: EncodeError,
    },
    #[error("{0}")]
    Options(String),
    #[error(transparent)]
    Trainer(#[from] TrainerError),
    #[error(transparent)]
    Encode(#[from] EncodeError),
    #[error(transparent)]
    Client(#[from] ClientError),
    #[error(transparent)]
    Report(#[from] ReportError),
    #[error(transparent)]
    Env(#[from] promptlam_env::EnvError),
}

/// What every stage of one run takes.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Written by `promptlam-env collect`.
    pub dataset: PathBuf,
    pub run_dir: PathBuf,
    pub device: tch::Device,
    /// Continue from the latest checkpoints.
    pub resume: bool,
    pub checkpoint_every: usize,
    /// Stop (checkpointed) after this many steps of a stage in total.
    pub max_steps: Option<usize>,
    /// Use only the first N trajectories of the unlabelled split.
    pub limit_trajectories: Option<usize>,
}

/// A run's resolved config, device and folder, shared by the stages.
pub struct Stages {
    options: RunOptions,
    config: Config,
    run: RunDir,
    /// A fresh progress reporter per stage.
    progress: fn() -> Box<dyn StageProgress>,
}

impl Stages {
    pub fn open(
        options: RunOptions,
        config: Config,
        progress: fn() -> Box<dyn StageProgress>,
    ) -> Result<Self, PipelineError> {
        let run = RunDir::open(
            &options.run_dir,
            &config,
            options.resume,
            options.checkpoint_every,
            options.max_steps,
        )?;
        Ok(Self {
            options,
            config,
            run,
            progress,
        })
    }

    fn load(&self, split: Split, limit: Option<usize>) -> Result<Arc<Trajectories>, PipelineError> {
        let data = load_for(&self.config, &self.options.dataset, split, limit)?;
        tracing::info!(
            split = split.name(),
            trajectories = data.episodes.len(),
            transitions = data.num_transitions(),
            img_size = data.img_size,
            device = ?self.options.device,
            "loaded dataset"
        );
        Ok(Arc::new(data))
    }

    fn at(&self, stage: &'static str) -> impl Fn(TrainerError) -> PipelineError + '_ {
        move |source| PipelineError::Stage {
            stage,
            dir: self.options.run_dir.clone(),
            source,
        }
    }

    pub fn lam(&self) -> Result<LamSummary, PipelineError> {
        let data = self.load(Split::Unlabeled, self.options.limit_trajectories)?;
        stages::train_lam(
            &self.config,
            data,
            &self.run,
            self.options.device,
            &*(self.progress)(),
        )
        .map_err(self.at("train-lam"))
    }

    pub fn bc(&self) -> Result<bc::BcSummary, PipelineError> {
        let data = self.load(Split::Unlabeled, self.options.limit_trajectories)?;
        bc::train(
            &self.config,
            data,
            &self.run,
            self.options.device,
            &*(self.progress)(),
        )
        .map_err(self.at("train-bc"))
    }

    /// The success ladder's ceiling from pixels: BC on the true actions of
    /// the unlabelled split (every one of its trajectories labelled), then
    /// its evaluation on the same episodes as [`Self::eval`] (`eval.json`,
    /// under [`eval::ACTION_BC_NAME`]).
    pub fn action_bc(&self) -> Result<(bc::BcSummary, eval::EvalResult), PipelineError> {
        let data = self.load(Split::Unlabeled, self.options.limit_trajectories)?;
        let summary = bc::train_on_actions(
            &self.config,
            data,
            &self.run,
            self.options.device,
            &*(self.progress)(),
        )
        .map_err(self.at("bc-actions"))?;
        let setup = self.eval_setup()?;
        let result = eval::evaluate_action_bc(
            &self.config,
            &setup,
            &self.run,
            self.options.device,
            &*(self.progress)(),
        )
        .map_err(self.at("eval"))?;
        tracing::info!(
            policy = eval::ACTION_BC_NAME,
            success_rate = result.success_rate,
            "evaluated"
        );
        self.run.write_json(run_folder::EVAL, &[&result])?;
        Ok((summary, result))
    }

    /// One decoder per `decoder.num_labeled_trajectories` entry.
    pub fn decoders(&self) -> Result<Vec<decoder::DecoderSummary>, PipelineError> {
        let counts = &self.config.decoder.num_labeled_trajectories;
        let most = counts.iter().copied().max().unwrap_or(0);
        let labeled = self.load(Split::Labeled, Some(most))?;
        if labeled.episodes.len() < most {
            return Err(PipelineError::Options(format!(
                "decoder.num_labeled_trajectories asks for {most} labelled trajectories but {} has {}; collect more with --labeled or lower the counts",
                self.options.dataset.display(),
                labeled.episodes.len()
            )));
        }
        counts
            .iter()
            .map(|&n| {
                decoder::train(
                    &self.config,
                    labeled.clone(),
                    n,
                    &self.run,
                    self.options.device,
                    &*(self.progress)(),
                )
                .map_err(self.at("train-decoder"))
            })
            .collect()
    }

    /// The evaluation's task, frames and distractors: the dataset's (no
    /// distractors with `general.disable_distractors`).
    fn eval_setup(&self) -> Result<eval::EvalSetup, PipelineError> {
        let path = &self.options.dataset;
        let file = hdf5::File::open(path).map_err(|e| TrainerError::Data {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let info = promptlam_env::dataset::read_info(path, &file)?;
        let task: promptlam_env::Task = info.task.parse()?;
        let distractors = if self.config.general.disable_distractors {
            DistractorSpec::None
        } else {
            info.distractors.parse()?
        };
        Ok(eval::EvalSetup {
            task,
            img_size: info.img_size,
            distractors,
            max_steps: self.config.general.eval_max_steps,
        })
    }

    /// A reference policy's success rate on the same episodes as [`Self::eval`]
    /// (the scripted expert, or chance); also `eval.json`, under its name.
    pub fn eval_reference(
        &self,
        reference: eval::Reference,
    ) -> Result<eval::EvalResult, PipelineError> {
        let setup = self.eval_setup()?;
        let result = eval::evaluate_reference(&self.config, &setup, reference, &*(self.progress)())
            .map_err(self.at("eval-reference"))?;
        tracing::info!(
            policy = reference.name(),
            success_rate = result.success_rate,
            "evaluated"
        );
        self.run.write_json(run_folder::EVAL, &[&result])?;
        Ok(result)
    }

    /// Success rates of the actor with each decoder; also `eval.json`.
    pub fn eval(&self) -> Result<Vec<eval::EvalResult>, PipelineError> {
        let setup = self.eval_setup()?;
        let mut results = Vec::new();
        for &n in &self.config.decoder.num_labeled_trajectories {
            let result = eval::evaluate(
                &self.config,
                &setup,
                n,
                &self.run,
                self.options.device,
                &*(self.progress)(),
            )
            .map_err(self.at("eval"))?;
            tracing::info!(labeled = n, success_rate = result.success_rate, "evaluated");
            results.push(result);
        }
        self.run.write_json(run_folder::EVAL, &results)?;
        Ok(results)
    }

    /// Every stage in order (each resumes or skips what is done); `emit`
    /// gets each stage's summary. Returns the success rates.
    pub fn train_and_eval(
        &self,
        emit: &mut dyn FnMut(serde_json::Value),
    ) -> Result<Vec<eval::EvalResult>, PipelineError> {
        emit(to_json(&self.lam()?));
        emit(to_json(&self.bc()?));
        for summary in self.decoders()? {
            emit(to_json(&summary));
        }
        let results = self.eval()?;
        emit(to_json(&results));
        Ok(results)
    }

    /// [`Stages::train_and_eval`], then the run's report in `RUN_DIR/report`.
    pub fn all(&self, emit: &mut dyn FnMut(serde_json::Value)) -> Result<PathBuf, PipelineError> {
        self.train_and_eval(emit)?;
        let collected = crate::report::collect_runs(std::slice::from_ref(&self.options.run_dir))?;
        let out = self.options.run_dir.join("report");
        crate::report::write_report(&collected, &out)?;
        Ok(out)
    }
}

/// `split` of `dataset` with what `config`'s nets read besides frames: an
/// embedding target's vectors (in the unlabelled split, where the FDM
/// trains), UniVLA's features (in both, as its IDM reads them and labels
/// the decoders' transitions too) and task instruction.
pub fn load_for(
    config: &Config,
    dataset: &Path,
    split: Split,
    limit: Option<usize>,
) -> Result<Trajectories, TrainerError> {
    let method = config.method()?;
    let univla = matches!(method, Method::Univla { .. });
    let embedding_key = method
        .embedding_key()
        .filter(|_| split == Split::Unlabeled || univla);
    let mut data = Trajectories::load(dataset, split, limit, embedding_key)?;
    if let Method::Univla { instruction, .. } = &method {
        data.instruction = Some(crate::data::read_instruction(dataset, instruction)?);
    }
    Ok(data)
}

/// A summary as JSON (serialising plain fields cannot fail; NaN is `null`).
fn to_json<T: serde::Serialize>(value: &T) -> serde_json::Value {
    serde_json::to_value(value).unwrap_or(serde_json::Value::Null)
}

/// Where and how a dataset is encoded with embed-server.
#[derive(Debug, Clone)]
pub struct EncodeSetup {
    pub servers: Vec<String>,
    pub options: EncodeOptions,
    pub retry: RetryPolicy,
}

/// `lam.target=embedding:auto`: the key of the pipeline's encode options.
pub const AUTO_KEY: &str = "auto";

impl EncodeSetup {
    /// The client and the key these options give on `dataset`.
    pub fn plan(&self, dataset: &Path) -> Result<(Client, encode::Plan), PipelineError> {
        let client = Client::new(&self.servers, self.retry)?;
        let task = encode::dataset_task(dataset)?;
        let plan = encode::plan(&client, &self.options, task)?;
        Ok((client, plan))
    }

    /// Encodes what `dataset` lacks under `plan`'s keys.
    pub fn encode(
        &self,
        dataset: &Path,
        client: &Client,
        plan: &encode::Plan,
    ) -> Result<encode::EncodeSummary, PipelineError> {
        let summary = encode::encode(dataset, client, plan, &self.options).map_err(|source| {
            PipelineError::Encoding {
                path: dataset.to_path_buf(),
                source,
            }
        })?;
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
    pub fn prepare(&self, dataset: &Path, key: &str) -> Result<String, PipelineError> {
        let auto = key == AUTO_KEY;
        if self.servers.is_empty() {
            if auto {
                return Err(PipelineError::Options(format!(
                    "lam.target=embedding:{AUTO_KEY} needs --server to derive the key"
                )));
            }
            return Ok(key.to_string());
        }
        if !auto && encode::missing(dataset, key)?.is_empty() {
            return Ok(key.to_string());
        }
        let (client, plan) = self.plan(dataset)?;
        if plan.keys.len() != 1 {
            return Err(PipelineError::Options(
                "a pipeline trains on one embedding: give one --layer, --source and --reduce"
                    .into(),
            ));
        }
        if !auto && plan.key() != key {
            return Err(PipelineError::Options(format!(
                "{} lacks embeddings `{key}` and these encode options make `{}`; pass \
                 --target embedding:{AUTO_KEY}, or the options that made `{key}`",
                dataset.display(),
                plan.key()
            )));
        }
        self.encode(dataset, &client, &plan)?;
        Ok(plan.key().to_string())
    }

    /// `config`'s embedding target with `auto` resolved (and its vectors
    /// encoded when missing); other targets unchanged.
    pub fn resolve_target(&self, dataset: &Path, config: &mut Config) -> Result<(), PipelineError> {
        if let FdmTarget::Embedding(key) = &config.lam.target {
            config.lam.target = FdmTarget::Embedding(self.prepare(dataset, key)?);
        }
        Ok(())
    }
}
