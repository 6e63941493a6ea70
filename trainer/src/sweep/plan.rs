//! `trainer sweep plan`: every run of a sweep written down before any runs,
//! so that runs can be done in any order, by any number of processes or
//! cluster jobs. `OUT/plan.jsonl` holds one [`PlannedRun`] per line (line N
//! is index N); `OUT/plan.json` holds what the table needs besides the runs
//! (the model, the notes, the tasks and rows, in order).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::model::ModelRecord;
use super::{Combination, GridSpec, RowKind, SweepError, expand};
use crate::config::{Config, FdmTarget, Preset};
use crate::encode::{
    self, Client, EncodeOptions, Reduce, Representation, RetryPolicy, ServedModel, Source,
};
use crate::io::write_atomic;
use crate::prompts::PromptSpec;

/// The runs, one JSON object a line.
pub const RUNS_FILE: &str = "plan.jsonl";
/// The rest of the plan.
pub const PLAN_FILE: &str = "plan.json";

/// `trainer sweep plan`'s options.
#[derive(Debug, Clone)]
pub struct PlanOptions {
    /// A task's dataset with distractors, one per task.
    pub datasets: Vec<PathBuf>,
    /// The same tasks collected without distractors (matched by task).
    pub clean_datasets: Vec<PathBuf>,
    pub servers: Vec<String>,
    /// Folder for the plan, `runs/<task>/<name>/`, the table and plots.
    pub out: PathBuf,
    pub grid: GridSpec,
    pub limit_trajectories: usize,
    /// Config of the LAPO+VLM runs; the LAPO references take lapo-resnet
    /// with the same overrides.
    pub preset: Preset,
    pub overrides: Vec<String>,
    pub checkpoint_every: usize,
    /// Frames per encode request and requests in flight.
    pub batch_size: usize,
    pub concurrency: usize,
    /// The served model has random weights: the table says so.
    pub random_weights: bool,
    /// The served model is an embedding VLM (the server cannot tell).
    pub embedding_vlm: bool,
    /// The model's name in cross-model tables (default: the last
    /// component of its name).
    pub label: Option<String>,
    /// The UniVLA baseline's stored keys; `None` leaves it out.
    pub univla: Option<UnivlaKeys>,
    /// Add the OTTER baseline: LAPO+VLM (`preset`) trained on OTTER's
    /// text-aware features of the served CLIP, weighted by this prompt
    /// (each task's instruction, [`PromptSpec::instruction`], as OTTER
    /// does); `None` leaves it out.
    pub otter: Option<PromptSpec>,
}

/// What a UniVLA run trains on, stored in every dataset beforehand by
/// `trainer encode` (with an image encoder, DINOv2 in the paper) and
/// `trainer encode --instruction` (with a text encoder, T5 in the paper).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnivlaKeys {
    /// Per-frame features: `lam.target = embedding:KEY`.
    pub features: String,
    /// The task instruction: `lam.instruction`.
    pub instruction: String,
    /// The models that made them have random weights: the table says so.
    pub random_weights: bool,
}

/// Embeddings a run needs, and the one pass that stores them: every
/// representation of the run's prompt and source (all layers and reduces),
/// so the other runs of that pass find theirs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedEncode {
    /// The key the run trains on.
    pub key: String,
    pub prompt: Option<PromptSpec>,
    pub representations: Vec<Representation>,
    pub batch_size: usize,
    pub concurrency: usize,
}

impl PlannedEncode {
    pub fn options(&self, limit_trajectories: usize) -> EncodeOptions {
        EncodeOptions {
            prompt: self.prompt.clone(),
            representations: self.representations.clone(),
            batch_size: self.batch_size,
            concurrency: self.concurrency,
            limit_trajectories: Some(limit_trajectories),
        }
    }
}

/// One run of a sweep: what to encode, what to train, where.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedRun {
    pub index: usize,
    pub task: String,
    pub dataset: PathBuf,
    /// Its row in [`SweepPlan::rows`].
    pub row: usize,
    /// The run folder, relative to the sweep's folder.
    pub run_dir: PathBuf,
    /// `None` for the LAPO references.
    pub encode: Option<PlannedEncode>,
    /// The LAM's config, target included.
    pub config: Config,
    pub limit_trajectories: usize,
    pub checkpoint_every: usize,
}

/// `plan.json`: all of a plan but its runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanHeader {
    pub model: String,
    /// The served model's identity and kind, for `sweep compare`; absent
    /// from plans written before it was recorded (they read as unknown).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub served: Option<ModelRecord>,
    /// Paragraphs above the table.
    pub notes: Vec<String>,
    /// The table's task columns, in order.
    pub tasks: Vec<String>,
    pub rows: Vec<RowKind>,
    /// Where `sweep run` encodes (unless given others).
    pub servers: Vec<String>,
    pub random_weights: bool,
    pub runs: usize,
}

/// A whole plan.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepPlan {
    pub header: PlanHeader,
    pub runs: Vec<PlannedRun>,
}

pub(crate) fn preset_with(preset: Preset, overrides: &[String]) -> Result<Config, SweepError> {
    let mut config = Config::preset(preset);
    for assignment in overrides {
        config.set(assignment)?;
    }
    Ok(config)
}

/// (task, dataset, clean dataset) from the datasets' attributes.
pub(crate) type TaskData = (String, PathBuf, Option<PathBuf>);

/// Pairs each `--clean-dataset` with the `--dataset` of its task.
pub(crate) fn match_tasks(
    datasets: &[PathBuf],
    clean_datasets: &[PathBuf],
) -> Result<Vec<TaskData>, SweepError> {
    let mut tasks: Vec<TaskData> = Vec::new();
    for path in datasets {
        let task = encode::dataset_task(path)?.to_string();
        if tasks.iter().any(|t| t.0 == task) {
            return Err(SweepError::Options(format!(
                "two --dataset files hold task {task}"
            )));
        }
        tasks.push((task, path.clone(), None));
    }
    for path in clean_datasets {
        let task = encode::dataset_task(path)?.to_string();
        let Some(entry) = tasks.iter_mut().find(|t| t.0 == task) else {
            return Err(SweepError::Options(format!(
                "--clean-dataset {} is task {task}, which no --dataset has",
                path.display()
            )));
        };
        if entry.2.is_some() {
            return Err(SweepError::Options(format!(
                "two --clean-dataset files hold task {task}"
            )));
        }
        entry.2 = Some(path.clone());
    }
    Ok(tasks)
}

/// Expands the grid for the served model and writes the plan into
/// `options.out` (replacing an earlier plan; run folders are kept, so
/// finished runs stay finished).
pub fn plan(options: &PlanOptions) -> Result<SweepPlan, SweepError> {
    let vlm_config = preset_with(options.preset, &options.overrides)?;
    let mut lapo_config = preset_with(Preset::LapoResnet, &options.overrides)?;
    lapo_config.lam.target = FdmTarget::Next;
    let client = Client::new(&options.servers, RetryPolicy::default())
        .map_err(crate::encode::EncodeError::from)?;
    let model = client.model().map_err(crate::encode::EncodeError::from)?;
    let mut notes = vec![format!(
        "Model `{}` (revision {}, {}), {} trajectories per task.",
        model.name,
        model.revision.as_deref().unwrap_or("none"),
        model.model_type,
        options.limit_trajectories
    )];
    if options.random_weights {
        notes.push(format!(
            "**The model `{}` has random weights: these numbers come from random weights and mean nothing.**",
            model.name
        ));
    }
    let grid = expand(&options.grid, model.promptable, model.can_generate);
    notes.extend(grid.notes.iter().cloned());
    let tasks = match_tasks(&options.datasets, &options.clean_datasets)?;
    if options.clean_datasets.is_empty() {
        notes.push(
            "No --clean-dataset given: the LAPO reference without distractors is left out.".into(),
        );
    }

    let mut rows: Vec<RowKind> = grid
        .combinations
        .iter()
        .map(|c| RowKind::Combination {
            model: model.name.clone(),
            combination: c.clone(),
        })
        .collect();
    let lapo_row = rows.len();
    rows.push(RowKind::Reference { distractors: true });
    let clean_row = (!options.clean_datasets.is_empty()).then(|| {
        rows.push(RowKind::Reference { distractors: false });
        rows.len() - 1
    });
    let univla = match &options.univla {
        Some(keys) => {
            let mut config = preset_with(Preset::Univla, &options.overrides)?;
            config.lam.target = FdmTarget::Embedding(keys.features.clone());
            config.lam.instruction = Some(keys.instruction.clone());
            config.validate()?;
            notes.push(format!(
                "UniVLA: features `{}`, instruction `{}`{}.",
                keys.features,
                keys.instruction,
                if keys.random_weights {
                    " (**from random-weight models: its numbers mean nothing**)"
                } else {
                    ""
                }
            ));
            rows.push(RowKind::Baseline {
                name: "UniVLA".into(),
            });
            Some((rows.len() - 1, config))
        }
        None => None,
    };
    let otter_row = if let Some(prompt) = &options.otter {
        notes.push(otter_note(&model, prompt)?);
        rows.push(RowKind::Baseline {
            name: "OTTER".into(),
        });
        Some(rows.len() - 1)
    } else {
        None
    };

    let mut runs = Vec::new();
    let mut add = |task: &str, dataset: &Path, row, name: &str, encode, config: Config| {
        runs.push(PlannedRun {
            index: runs.len(),
            task: task.to_string(),
            dataset: dataset.to_path_buf(),
            row,
            run_dir: Path::new("runs").join(task).join(name),
            encode,
            config,
            limit_trajectories: options.limit_trajectories,
            checkpoint_every: options.checkpoint_every,
        });
    };
    for (task, dataset, clean) in &tasks {
        let task_id = task.parse()?;
        // A LAPO+VLM run on one representation, encoded in a pass that
        // stores `pass` (all that share its prompt and source).
        let vlm_run = |prompt: &Option<PromptSpec>, representation, pass| {
            let single = EncodeOptions {
                prompt: prompt.clone(),
                representations: vec![representation],
                batch_size: options.batch_size,
                concurrency: options.concurrency,
                limit_trajectories: Some(options.limit_trajectories),
            };
            let key = encode::plan(&client, &single, task_id)?.key().to_string();
            let mut config = vlm_config.clone();
            config.lam.target = FdmTarget::Embedding(key.clone());
            let encode = PlannedEncode {
                key,
                prompt: prompt.clone(),
                representations: pass,
                batch_size: options.batch_size,
                concurrency: options.concurrency,
            };
            Ok::<_, SweepError>((encode, config))
        };
        for (row, c) in grid.combinations.iter().enumerate() {
            let (encode, config) = vlm_run(
                &c.prompt,
                c.representation(),
                shared_pass(&grid.combinations, c),
            )?;
            let name = encode.key.clone();
            add(task, dataset, row, &name, Some(encode), config);
        }
        if let (Some(row), Some(prompt)) = (otter_row, &options.otter) {
            let features = Representation {
                layer: -1,
                source: Source::Otter,
                reduce: Reduce::Mean,
            };
            let (encode, config) = vlm_run(&Some(prompt.clone()), features, vec![features])?;
            add(task, dataset, row, "otter", Some(encode), config);
        }
        add(task, dataset, lapo_row, "lapo", None, lapo_config.clone());
        if let (Some(clean), Some(row)) = (clean, clean_row) {
            add(task, clean, row, "lapo-clean", None, lapo_config.clone());
        }
        if let Some((row, config)) = &univla {
            add(task, dataset, *row, "univla", None, config.clone());
        }
    }
    let plan = SweepPlan {
        header: PlanHeader {
            model: model.name.clone(),
            served: Some(ModelRecord::new(
                &model,
                options.embedding_vlm,
                options.label.as_deref(),
            )),
            notes,
            tasks: tasks.into_iter().map(|t| t.0).collect(),
            rows,
            servers: options.servers.clone(),
            random_weights: options.random_weights,
            runs: runs.len(),
        },
        runs,
    };
    write(&options.out, &plan)?;
    Ok(plan)
}

/// The table's note on the OTTER row, or why the served model has no OTTER
/// features.
fn otter_note(model: &ServedModel, prompt: &PromptSpec) -> Result<String, SweepError> {
    if model.otter.is_none() {
        return Err(SweepError::Options(format!(
            "--otter needs a server with OTTER features (a CLIP checkpoint with both towers); it serves `{}` ({})",
            model.name, model.model_type
        )));
    }
    Ok(format!(
        "OTTER: `{}`'s text-aware patch features (`source: otter`), weighted by `{}` filled for each task, as the LAPO+VLM target.",
        model.name, prompt.template
    ))
}

/// The representations one encode pass stores for `c`: those of every
/// combination with its prompt and source.
fn shared_pass(combinations: &[Combination], c: &Combination) -> Vec<Representation> {
    combinations
        .iter()
        .filter(|o| o.prompt == c.prompt && o.source == c.source)
        .map(Combination::representation)
        .collect()
}

fn json_err(path: &Path, line: usize) -> impl Fn(serde_json::Error) -> SweepError + '_ {
    move |source| SweepError::Json {
        path: path.to_path_buf(),
        line,
        source,
    }
}

/// Writes `plan` into `out`, each file atomically.
pub fn write(out: &Path, plan: &SweepPlan) -> Result<(), SweepError> {
    let mut lines = String::new();
    for run in &plan.runs {
        lines.push_str(&serde_json::to_string(run).map_err(json_err(out, run.index + 1))?);
        lines.push('\n');
    }
    write_atomic(&out.join(RUNS_FILE), lines.as_bytes())?;
    let header = serde_json::to_vec_pretty(&plan.header).map_err(json_err(out, 0))?;
    write_atomic(&out.join(PLAN_FILE), &header)?;
    Ok(())
}

/// Reads the plan in `out`.
pub fn read(out: &Path) -> Result<SweepPlan, SweepError> {
    let read = |name: &str| {
        let path = out.join(name);
        std::fs::read_to_string(&path).map_err(|source| SweepError::Io { path, source })
    };
    let header_path = out.join(PLAN_FILE);
    let header: PlanHeader =
        serde_json::from_str(&read(PLAN_FILE)?).map_err(json_err(&header_path, 1))?;
    let runs_path = out.join(RUNS_FILE);
    let runs = read(RUNS_FILE)?
        .lines()
        .enumerate()
        .map(|(i, line)| {
            let run: PlannedRun =
                serde_json::from_str(line).map_err(json_err(&runs_path, i + 1))?;
            if run.index != i || run.row >= header.rows.len() {
                return Err(SweepError::Options(format!(
                    "{}:{}: run {} of row {} does not belong at this line of a plan with {} rows",
                    runs_path.display(),
                    i + 1,
                    run.index,
                    run.row,
                    header.rows.len()
                )));
            }
            Ok(run)
        })
        .collect::<Result<Vec<_>, _>>()?;
    if runs.len() != header.runs {
        return Err(SweepError::Options(format!(
            "{} has {} runs but {} says {}: was the plan cut off?",
            runs_path.display(),
            runs.len(),
            header_path.display(),
            header.runs
        )));
    }
    Ok(SweepPlan { header, runs })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::encode::{Reduce, Source};

    /// A plan of two rows (one combination, LAPO) on two tasks, as
    /// `plan` would write it for `out`.
    pub(crate) fn two_task_plan() -> SweepPlan {
        let combination = Combination {
            prompt: None,
            layer: -2,
            source: Source::Prompt,
            reduce: Reduce::Mean,
        };
        let mut runs = Vec::new();
        for task in ["reach", "push"] {
            for (row, name) in [(0, "key"), (1, "lapo")] {
                runs.push(PlannedRun {
                    index: runs.len(),
                    task: task.into(),
                    dataset: PathBuf::from(format!("{task}.h5")),
                    row,
                    run_dir: Path::new("runs").join(task).join(name),
                    encode: (row == 0).then(|| PlannedEncode {
                        key: "key".into(),
                        prompt: None,
                        representations: vec![combination.representation()],
                        batch_size: 8,
                        concurrency: 2,
                    }),
                    config: Config::preset(Preset::LapoResnet),
                    limit_trajectories: 2,
                    checkpoint_every: 500,
                });
            }
        }
        SweepPlan {
            header: PlanHeader {
                model: "m".into(),
                served: None,
                notes: vec!["a note".into()],
                tasks: vec!["reach".into(), "push".into()],
                rows: vec![
                    RowKind::Combination {
                        model: "m".into(),
                        combination,
                    },
                    RowKind::Reference { distractors: true },
                ],
                servers: vec!["http://127.0.0.1:1".into()],
                random_weights: false,
                runs: runs.len(),
            },
            runs,
        }
    }

    /// Plans record their model for `sweep compare`; plans written before
    /// the record read back without it.
    #[test]
    fn the_model_record_is_written_and_old_plans_still_read() {
        let out = std::env::temp_dir().join(format!("sweep-plan-record-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let mut plan = two_task_plan();
        plan.header.served = Some(ModelRecord {
            name: "org/m".into(),
            revision: Some("abc".into()),
            model_type: "molmo".into(),
            hidden_size: 8,
            kind: crate::sweep::ModelKind::Generative,
            label: "m".into(),
        });
        write(&out, &plan).unwrap();
        let header: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join(PLAN_FILE)).unwrap()).unwrap();
        assert_eq!(header["served"]["kind"], "generative");
        assert_eq!(header["served"]["revision"], "abc");
        assert_eq!(read(&out).unwrap(), plan);
        let mut old = header.clone();
        old.as_object_mut().unwrap().remove("served");
        std::fs::write(out.join(PLAN_FILE), old.to_string()).unwrap();
        assert_eq!(read(&out).unwrap().header.served, None);
        std::fs::remove_dir_all(&out).unwrap();
    }

    #[test]
    fn a_plan_reads_back_as_written_and_a_cut_plan_is_refused() {
        let out = std::env::temp_dir().join(format!("sweep-plan-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let plan = two_task_plan();
        write(&out, &plan).unwrap();
        assert_eq!(read(&out).unwrap(), plan);
        let text = std::fs::read_to_string(out.join(RUNS_FILE)).unwrap();
        assert_eq!(text.lines().count(), 4);
        let first: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
        assert_eq!(first["run_dir"], "runs/reach/key");
        assert_eq!(first["encode"]["representations"][0]["source"], "prompt");
        let cut: String = text.lines().take(3).map(|l| format!("{l}\n")).collect();
        std::fs::write(out.join(RUNS_FILE), cut).unwrap();
        let err = read(&out).unwrap_err().to_string();
        assert!(err.contains("3 runs") && err.contains("says 4"), "{err}");
        std::fs::remove_dir_all(&out).unwrap();
    }
}
