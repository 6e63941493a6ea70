//! The results report: collects finished run folders and writes
//! `report.md`, `report.json` and PNG plots, aggregated as in the paper
//! (rliable's IQM and mean with 95% stratified-bootstrap intervals over
//! tasks × seeds; see [`stats`]).
//!
//! A run folder is any folder with a `config.toml` (the resolved config a
//! stage saved). It holds `lam_summary.json` and `metrics.jsonl` once the
//! LAM is trained, and `eval.json` once the policy is evaluated; a run needs
//! one of `lam_summary.json` and `eval.json`.
//!
//! - method: from `lam.architecture` and `lam.target` (see [`method_name`]);
//! - seed: `general.seed`;
//! - task: a `task` key in `lam_summary.json`, else the deepest component
//!   of the folder's path that names an MT10 task (longest name first, so
//!   `runs/door-open/s0` gives `door-open`), else the folder's name;
//! - `metrics.jsonl`: one JSON object per line with `stage`, `step` and
//!   numeric metrics; when a `(stage, step)` appears again (folders
//!   resumed before `--resume` dropped the lines past the checkpoint repeat
//!   those steps) the last line wins, and `null` (a non-finite value) is no
//!   point;
//! - `eval.json`: a list of (or one) `{"method", "task", "seed",
//!   "num_labeled_trajectories", "success_rate"}`; a missing `method`,
//!   `task` or `seed` is the run's.

pub mod plots;
pub mod stats;

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use promptlam_env::tasks::Task;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::TrainerError;
use crate::config::{FdmTarget, LamArchitecture};
use crate::io::write_atomic;
use stats::{Aggregate, Bootstrap, Estimate};

/// What went wrong, naming the file at fault.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("could not read {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path} is missing: {why}")]
    Missing { path: PathBuf, why: &'static str },

    #[error("{path}: {source}")]
    Toml {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },

    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    #[error("{path}:{line}: {source}")]
    JsonLine {
        path: PathBuf,
        line: usize,
        #[source]
        source: serde_json::Error,
    },

    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },

    #[error("{key} appears twice, in {first} and in {second}")]
    Duplicate {
        key: String,
        first: PathBuf,
        second: PathBuf,
    },

    #[error("no run folders (folders with a config.toml) under {}", list_paths(.roots))]
    NoRuns { roots: Vec<PathBuf> },

    #[error("could not draw {path}: {message}")]
    Plot { path: PathBuf, message: String },

    #[error(transparent)]
    Write(#[from] TrainerError),
}

/// `path` as seen from `base` (`../../runs/x` for `docs/report` and
/// `runs/x`), both taken from the current folder; unchanged when they share
/// no root (another drive) or cannot be made absolute.
fn relative_to(path: &Path, base: &Path) -> PathBuf {
    use std::path::Component;
    let (Ok(path_abs), Ok(base_abs)) = (std::path::absolute(path), std::path::absolute(base))
    else {
        return path.to_path_buf();
    };
    // `absolute` keeps `..`; fold it so the common prefix is found.
    fn fold(p: &Path) -> Vec<Component<'_>> {
        let mut out: Vec<Component<'_>> = Vec::new();
        for c in p.components() {
            match c {
                Component::CurDir => {}
                Component::ParentDir if matches!(out.last(), Some(Component::Normal(_))) => {
                    out.pop();
                }
                other => out.push(other),
            }
        }
        out
    }
    let (p, b) = (fold(&path_abs), fold(&base_abs));
    if p.first() != b.first() {
        return path.to_path_buf();
    }
    let common = p.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut rel = PathBuf::new();
    for _ in common..b.len() {
        rel.push("..");
    }
    for c in &p[common..] {
        rel.push(c.as_os_str());
    }
    if rel.as_os_str().is_empty() {
        rel.push(".");
    }
    rel
}

fn list_paths(paths: &[PathBuf]) -> String {
    let names: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
    names.join(", ")
}

/// One policy evaluation: success rate over episodes of one task.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalResult {
    pub method: String,
    pub task: String,
    pub seed: u64,
    pub num_labeled_trajectories: usize,
    pub success_rate: f64,
}

/// stage -> metric -> `(step, value)`, one value per step, by step.
pub type Curves = BTreeMap<String, BTreeMap<String, Vec<(u64, f64)>>>;

/// What `train-lam` left in a run folder.
#[derive(Debug, Clone, PartialEq)]
pub struct LamResult {
    /// Training steps, from `lam_summary.json`.
    pub steps: Option<u64>,
    /// `None` when it was not finite (`null`).
    pub final_probe_mse: Option<f64>,
    pub final_fdm_loss: Option<f64>,
    /// stage -> metric -> `(step, value)`, one value per step, by step.
    pub curves: Curves,
}

/// One run folder's results.
#[derive(Debug, Clone, PartialEq)]
pub struct RunResult {
    pub dir: PathBuf,
    pub method: String,
    pub task: String,
    pub seed: u64,
    /// From `lam_summary.json` and `metrics.jsonl`, when there.
    pub lam: Option<LamResult>,
    pub evals: Vec<EvalResult>,
}

impl RunResult {
    /// The logged values of `metric` in `stage`, by step (empty if none).
    pub fn curve(&self, stage: &str, metric: &str) -> &[(u64, f64)] {
        self.lam
            .as_ref()
            .and_then(|l| l.curves.get(stage))
            .and_then(|m| m.get(metric))
            .map_or(&[], Vec::as_slice)
    }

    fn final_probe_mse(&self) -> Option<f64> {
        self.lam.as_ref().and_then(|l| l.final_probe_mse)
    }

    fn final_fdm_loss(&self) -> Option<f64> {
        self.lam.as_ref().and_then(|l| l.final_fdm_loss)
    }
}

/// The paper's name for a LAM configuration: LAPO (ResNet IDM/FDM
/// predicting the next frame), `-Trans` for the ViT backbones, `-Twin` for
/// the clean-twin target, `+VLM(KEY)` for an embedding target.
pub fn method_name(architecture: LamArchitecture, target: &FdmTarget) -> String {
    let base = match architecture {
        LamArchitecture::Resnet => "LAPO",
        LamArchitecture::Trans => "LAPO-Trans",
    };
    match target {
        FdmTarget::Next => base.to_string(),
        FdmTarget::Twin => format!("{base}-Twin"),
        FdmTarget::Embedding(key) => format!("{base}+VLM({key})"),
    }
}

/// Finds every run folder in or under `roots` (a root may be a run folder
/// itself) and reads its results, ordered by folder.
pub fn collect_runs(roots: &[PathBuf]) -> Result<Vec<RunResult>, ReportError> {
    let mut dirs = Vec::new();
    for root in roots {
        find_run_dirs(root, 0, &mut dirs)?;
    }
    // The same folder reached through two roots counts once.
    let mut seen = BTreeSet::new();
    dirs.retain(|d| seen.insert(std::fs::canonicalize(d).unwrap_or_else(|_| d.clone())));
    if dirs.is_empty() {
        return Err(ReportError::NoRuns {
            roots: roots.to_vec(),
        });
    }
    let runs = dirs
        .iter()
        .map(|d| read_run(d))
        .collect::<Result<Vec<_>, _>>()?;
    check_unique(&runs)?;
    Ok(runs)
}

/// How deep below a root run folders are looked for.
const MAX_DEPTH: usize = 8;

fn find_run_dirs(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<(), ReportError> {
    if dir.join("config.toml").is_file() {
        out.push(dir.to_path_buf());
        return Ok(());
    }
    let read_err = |source| ReportError::Read {
        path: dir.to_path_buf(),
        source,
    };
    let mut children = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(read_err)? {
        let path = entry.map_err(read_err)?.path();
        let hidden = path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with('.'));
        if path.is_dir() && !hidden && !path.ends_with("checkpoints") {
            children.push(path);
        }
    }
    children.sort();
    if depth < MAX_DEPTH {
        for child in children {
            find_run_dirs(&child, depth + 1, out)?;
        }
    }
    Ok(())
}

fn read_text(path: &Path) -> Result<String, ReportError> {
    std::fs::read_to_string(path).map_err(|source| ReportError::Read {
        path: path.to_path_buf(),
        source,
    })
}

fn invalid(path: &Path, message: impl Into<String>) -> ReportError {
    ReportError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn read_run(dir: &Path) -> Result<RunResult, ReportError> {
    let (mut method, seed) = read_config(&dir.join("config.toml"))?;
    let summary_path = dir.join("lam_summary.json");
    let eval_path = dir.join("eval.json");
    let mut task = None;
    let lam = if summary_path.is_file() {
        let summary = read_summary(&summary_path)?;
        task = summary.task;
        if summary.distractors_enabled == Some(false) {
            // Trained on a dataset without distractors: its own row.
            method.push_str(" (no distractors)");
        }
        let metrics_path = dir.join("metrics.jsonl");
        if !metrics_path.is_file() {
            return Err(ReportError::Missing {
                path: metrics_path,
                why: "lam_summary.json is there, so training must have logged metrics",
            });
        }
        Some(LamResult {
            steps: summary.steps,
            final_probe_mse: summary.final_probe_mse,
            final_fdm_loss: summary.final_fdm_loss,
            curves: read_metrics(&metrics_path)?,
        })
    } else if eval_path.is_file() {
        None
    } else {
        return Err(ReportError::Missing {
            path: summary_path,
            why: "a run folder needs lam_summary.json or eval.json (has the run finished?)",
        });
    };
    let mut run = RunResult {
        dir: dir.to_path_buf(),
        method,
        task: task.unwrap_or_else(|| task_from_path(dir)),
        seed,
        lam,
        evals: Vec::new(),
    };
    if eval_path.is_file() {
        run.evals = read_evals(&eval_path, &run)?;
    }
    Ok(run)
}

/// The method (from `[lam]`) and seed (from `[general]`) of a saved config;
/// absent keys take the config's defaults (ResNet, next frame, seed 0).
fn read_config(path: &Path) -> Result<(String, u64), ReportError> {
    let table: toml::Table = read_text(path)?
        .parse()
        .map_err(|source| ReportError::Toml {
            path: path.to_path_buf(),
            source,
        })?;
    let lam = table.get("lam");
    let architecture = match lam.and_then(|l| l.get("architecture")) {
        None => LamArchitecture::Resnet,
        Some(v) => v.clone().try_into().map_err(|e: toml::de::Error| {
            invalid(path, format!("lam.architecture: {}", e.message()))
        })?,
    };
    let target = match lam.and_then(|l| l.get("target")) {
        None => FdmTarget::Next,
        Some(toml::Value::String(s)) => s
            .parse()
            .map_err(|e: TrainerError| invalid(path, e.to_string()))?,
        Some(other) => {
            return Err(invalid(
                path,
                format!("lam.target must be a string, not {other}"),
            ));
        }
    };
    let seed = match table.get("general").and_then(|g| g.get("seed")) {
        None => 0,
        Some(toml::Value::Integer(s)) => u64::try_from(*s)
            .map_err(|_| invalid(path, format!("general.seed must not be negative, not {s}")))?,
        Some(other) => {
            return Err(invalid(
                path,
                format!("general.seed must be an integer, not {other}"),
            ));
        }
    };
    Ok((method_name(architecture, &target), seed))
}

/// What the report reads from `lam_summary.json`.
struct SummaryFile {
    task: Option<String>,
    /// Whether the training data had distractors (absent: unknown).
    distractors_enabled: Option<bool>,
    steps: Option<u64>,
    final_probe_mse: Option<f64>,
    final_fdm_loss: Option<f64>,
}

/// `key` of `object`: `None` when `null` (a non-finite number) or, unless
/// `required`, absent.
fn number(
    object: &serde_json::Map<String, Value>,
    key: &str,
    required: bool,
    path: &Path,
) -> Result<Option<f64>, ReportError> {
    match object.get(key) {
        None if required => Err(invalid(path, format!("no `{key}`"))),
        None | Some(Value::Null) => Ok(None),
        Some(v) => v
            .as_f64()
            .map(Some)
            .ok_or_else(|| invalid(path, format!("`{key}` must be a number, not {v}"))),
    }
}

fn read_summary(path: &Path) -> Result<SummaryFile, ReportError> {
    let value: Value =
        serde_json::from_str(&read_text(path)?).map_err(|source| ReportError::Json {
            path: path.to_path_buf(),
            source,
        })?;
    let object = value
        .as_object()
        .ok_or_else(|| invalid(path, "expected a JSON object"))?;
    let task = match object.get("task") {
        None | Some(Value::Null) => None,
        Some(Value::String(t)) if !t.is_empty() => Some(t.clone()),
        Some(other) => {
            return Err(invalid(
                path,
                format!("`task` must be a non-empty string, not {other}"),
            ));
        }
    };
    let steps = match object.get("steps") {
        None => None,
        Some(v) => Some(
            v.as_u64()
                .ok_or_else(|| invalid(path, format!("`steps` must be a count, not {v}")))?,
        ),
    };
    Ok(SummaryFile {
        task,
        distractors_enabled: object.get("distractors_enabled").and_then(Value::as_bool),
        steps,
        final_probe_mse: number(object, "final_probe_mse", true, path)?,
        final_fdm_loss: number(object, "final_fdm_loss", false, path)?,
    })
}

/// A metric's name and value (`None` for `null`).
type Metric = (String, Option<f64>);

fn read_metrics(path: &Path) -> Result<Curves, ReportError> {
    let text = read_text(path)?;
    // (stage, step) -> that line's metrics; a later line replaces it.
    let mut lines: BTreeMap<(String, u64), Vec<Metric>> = BTreeMap::new();
    let count = text.lines().count();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let value: Value = match serde_json::from_str(line) {
            Ok(v) => v,
            // A run killed mid-write leaves a cut last line: not a result.
            Err(_) if i + 1 == count && !text.ends_with('\n') => {
                tracing::warn!(file = %path.display(), line = i + 1, "skipping a cut-off last line");
                continue;
            }
            Err(source) => {
                return Err(ReportError::JsonLine {
                    path: path.to_path_buf(),
                    line: i + 1,
                    source,
                });
            }
        };
        let at = |message: String| invalid(path, format!("line {}: {message}", i + 1));
        let object = value
            .as_object()
            .ok_or_else(|| at("expected a JSON object".into()))?;
        let stage = object
            .get("stage")
            .and_then(Value::as_str)
            .ok_or_else(|| at("no string `stage`".into()))?;
        let step = object
            .get("step")
            .and_then(Value::as_u64)
            .ok_or_else(|| at("no count `step`".into()))?;
        let metrics = object
            .iter()
            .filter(|(k, _)| *k != "stage" && *k != "step")
            .filter(|(_, v)| v.is_number() || v.is_null())
            .map(|(k, v)| (k.clone(), v.as_f64()))
            .collect();
        lines.insert((stage.to_string(), step), metrics);
    }
    let mut curves = Curves::new();
    for ((stage, step), metrics) in lines {
        for (metric, value) in metrics {
            if let Some(v) = value.filter(|v| v.is_finite()) {
                curves
                    .entry(stage.clone())
                    .or_default()
                    .entry(metric)
                    .or_default()
                    .push((step, v));
            }
        }
    }
    Ok(curves)
}

/// The deepest path component naming an MT10 task, else the folder name.
fn task_from_path(dir: &Path) -> String {
    let mut names: Vec<&str> = Task::ALL.iter().map(|t| t.name()).collect();
    names.sort_by_key(|n| std::cmp::Reverse(n.len()));
    for component in dir.components().rev() {
        let component = component.as_os_str().to_string_lossy();
        if let Some(task) = names.iter().find(|n| component.contains(**n)) {
            return (*task).to_string();
        }
    }
    dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

#[derive(Deserialize)]
struct EvalEntry {
    method: Option<String>,
    task: Option<String>,
    seed: Option<u64>,
    num_labeled_trajectories: usize,
    success_rate: Option<f64>,
}

fn read_evals(path: &Path, run: &RunResult) -> Result<Vec<EvalResult>, ReportError> {
    let json_err = |source| ReportError::Json {
        path: path.to_path_buf(),
        source,
    };
    let value: Value = serde_json::from_str(&read_text(path)?).map_err(json_err)?;
    let entries: Vec<EvalEntry> = if value.is_array() {
        serde_json::from_value(value).map_err(json_err)?
    } else {
        vec![serde_json::from_value(value).map_err(json_err)?]
    };
    entries
        .into_iter()
        .enumerate()
        .map(|(i, e)| {
            let rate = e
                .success_rate
                .filter(|r| (0.0..=1.0).contains(r))
                .ok_or_else(|| {
                    invalid(
                        path,
                        format!("entry {i}: success_rate must be a number in [0, 1]"),
                    )
                })?;
            Ok(EvalResult {
                method: e.method.unwrap_or_else(|| run.method.clone()),
                task: e.task.unwrap_or_else(|| run.task.clone()),
                seed: e.seed.unwrap_or(run.seed),
                num_labeled_trajectories: e.num_labeled_trajectories,
                success_rate: rate,
            })
        })
        .collect()
}

/// One (method, task, seed) per LAM run, and one evaluation per
/// (method, task, seed, labelled count): a repeat would count twice.
fn check_unique(runs: &[RunResult]) -> Result<(), ReportError> {
    let mut lam: BTreeMap<(String, String, u64), &Path> = BTreeMap::new();
    let mut evals: BTreeMap<(String, String, u64, usize), &Path> = BTreeMap::new();
    for run in runs {
        if run.lam.is_some() {
            let key = (run.method.clone(), run.task.clone(), run.seed);
            if let Some(first) = lam.insert(key, &run.dir) {
                return Err(ReportError::Duplicate {
                    key: format!("method {} task {} seed {}", run.method, run.task, run.seed),
                    first: first.to_path_buf(),
                    second: run.dir.clone(),
                });
            }
        }
        for e in &run.evals {
            let key = (
                e.method.clone(),
                e.task.clone(),
                e.seed,
                e.num_labeled_trajectories,
            );
            if let Some(first) = evals.insert(key, &run.dir) {
                return Err(ReportError::Duplicate {
                    key: format!(
                        "the evaluation of method {} task {} seed {} with {} labelled trajectories",
                        e.method, e.task, e.seed, e.num_labeled_trajectories
                    ),
                    first: first.join("eval.json"),
                    second: run.dir.join("eval.json"),
                });
            }
        }
    }
    Ok(())
}

/// One row of a table: a method (and labelled count) aggregated over its
/// runs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    pub method: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub num_labeled_trajectories: Option<usize>,
    /// Runs with a finite score.
    pub runs: usize,
    pub tasks: usize,
    /// Runs without a finite score (diverged), left out.
    pub missing: usize,
    pub iqm: Option<Estimate>,
    pub mean: Option<Estimate>,
}

/// The rows of one metric.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Table {
    pub metric: String,
    pub lower_is_better: bool,
    pub rows: Vec<Row>,
}

/// One run, as listed in the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunRow {
    /// The run folder, relative to the report's folder, so a committed
    /// report names no path of the machine it was made on.
    pub dir: PathBuf,
    pub method: String,
    pub task: String,
    pub seed: u64,
    pub steps: Option<u64>,
    pub final_probe_mse: Option<f64>,
    pub final_fdm_loss: Option<f64>,
}

/// What [`write_report`] wrote; also `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub bootstrap: Bootstrap,
    pub tables: Vec<Table>,
    /// File names of the plots, in the output folder.
    pub plots: Vec<String>,
    /// Whether the plots carry text (a font was found).
    pub plots_have_text: bool,
    /// The colour of each method in the plots.
    pub colours: BTreeMap<String, String>,
    pub runs: Vec<RunRow>,
    pub evals: Vec<EvalResult>,
}

/// Writes `report.md`, `report.json` and the plots into `out_dir`, with
/// rliable's 50 000 bootstrap replicates and seed 0.
pub fn write_report(runs: &[RunResult], out_dir: &Path) -> Result<Summary, ReportError> {
    write_report_with(runs, out_dir, &Bootstrap::default())
}

/// [`write_report`] with the given bootstrap.
pub fn write_report_with(
    runs: &[RunResult],
    out_dir: &Path,
    bootstrap: &Bootstrap,
) -> Result<Summary, ReportError> {
    std::fs::create_dir_all(out_dir).map_err(|source| TrainerError::Io {
        path: out_dir.to_path_buf(),
        source,
    })?;
    let methods: BTreeSet<&str> = runs
        .iter()
        .map(|r| r.method.as_str())
        .chain(
            runs.iter()
                .flat_map(|r| r.evals.iter().map(|e| e.method.as_str())),
        )
        .collect();
    let colour_of: BTreeMap<&str, usize> =
        methods.iter().enumerate().map(|(i, m)| (*m, i)).collect();
    let text = plots::Text::from_system();

    let lam_runs: Vec<&RunResult> = runs.iter().filter(|r| r.lam.is_some()).collect();
    let per_run = |name: &str, lower_is_better, score: fn(&RunResult) -> Option<f64>| Table {
        metric: name.to_string(),
        lower_is_better,
        rows: group(
            lam_runs.iter().map(|r| Score {
                method: r.method.clone(),
                num_labeled_trajectories: None,
                task: r.task.clone(),
                value: score(r),
            }),
            bootstrap,
        ),
    };
    let evals: Vec<EvalResult> = runs.iter().flat_map(|r| r.evals.iter().cloned()).collect();
    let success = Table {
        metric: "success_rate".into(),
        lower_is_better: false,
        rows: group(
            evals.iter().map(|e| Score {
                method: e.method.clone(),
                num_labeled_trajectories: Some(e.num_labeled_trajectories),
                task: e.task.clone(),
                value: Some(e.success_rate),
            }),
            bootstrap,
        ),
    };
    let probe = per_run("final_probe_mse", true, RunResult::final_probe_mse);
    let fdm = per_run("final_fdm_loss", true, RunResult::final_fdm_loss);

    let mut plot_files = Vec::new();
    let curves = probe_curves(&lam_runs, &colour_of);
    if !curves.is_empty() {
        let name = "probe_mse_curve.png";
        plots::curves(
            &out_dir.join(name),
            text,
            "Action probe MSE during LAM training (mean ± 1 sd over runs)",
            "probe MSE",
            &curves,
        )?;
        plot_files.push(name.to_string());
    }
    let points: Vec<plots::Point> = probe
        .rows
        .iter()
        .filter_map(|row| {
            Some(plots::Point {
                label: row.method.clone(),
                colour: colour_of.get(row.method.as_str()).copied().unwrap_or(0),
                estimate: row.iqm?,
            })
        })
        .collect();
    if !points.is_empty() {
        let name = "final_probe_mse.png";
        plots::estimates(
            &out_dir.join(name),
            text,
            "Final action probe MSE: IQM with 95% CI",
            "probe MSE",
            &points,
        )?;
        plot_files.push(name.to_string());
    }
    let mut series: BTreeMap<&str, plots::Series> = BTreeMap::new();
    for row in &success.rows {
        if let (Some(n), Some(iqm)) = (row.num_labeled_trajectories, row.iqm) {
            series
                .entry(row.method.as_str())
                .or_insert_with(|| plots::Series {
                    label: row.method.clone(),
                    colour: colour_of.get(row.method.as_str()).copied().unwrap_or(0),
                    points: Vec::new(),
                })
                .points
                .push((n, iqm));
        }
    }
    if !series.is_empty() {
        let name = "success_rate.png";
        let series: Vec<plots::Series> = series.into_values().collect();
        plots::by_count(
            &out_dir.join(name),
            text,
            "Success rate: IQM with 95% CI",
            "success rate",
            &series,
        )?;
        plot_files.push(name.to_string());
    }

    let summary = Summary {
        bootstrap: *bootstrap,
        tables: vec![probe, fdm, success],
        plots: plot_files,
        plots_have_text: text.is_on(),
        colours: colour_of
            .iter()
            .map(|(m, i)| ((*m).to_string(), plots::colour_name(*i)))
            .collect(),
        runs: runs
            .iter()
            .map(|r| RunRow {
                dir: relative_to(&r.dir, out_dir),
                method: r.method.clone(),
                task: r.task.clone(),
                seed: r.seed,
                steps: r.lam.as_ref().and_then(|l| l.steps),
                final_probe_mse: r.final_probe_mse(),
                final_fdm_loss: r.final_fdm_loss(),
            })
            .collect(),
        evals,
    };
    let json = serde_json::to_vec_pretty(&summary).map_err(|source| ReportError::Json {
        path: out_dir.join("report.json"),
        source,
    })?;
    write_atomic(&out_dir.join("report.json"), &json)?;
    write_atomic(&out_dir.join("report.md"), markdown(&summary).as_bytes())?;
    Ok(summary)
}

/// One run's score on one metric.
struct Score {
    method: String,
    num_labeled_trajectories: Option<usize>,
    task: String,
    value: Option<f64>,
}

/// A group's finite scores by task, and how many were not finite.
#[derive(Default)]
struct Strata {
    by_task: BTreeMap<String, Vec<f64>>,
    missing: usize,
}

/// One row per (method, labelled count), its scores stratified by task.
fn group(scores: impl Iterator<Item = Score>, bootstrap: &Bootstrap) -> Vec<Row> {
    let mut groups: BTreeMap<(String, Option<usize>), Strata> = BTreeMap::new();
    for score in scores {
        let group = groups
            .entry((score.method, score.num_labeled_trajectories))
            .or_default();
        match score.value.filter(|s| s.is_finite()) {
            Some(v) => group.by_task.entry(score.task).or_default().push(v),
            None => group.missing += 1,
        }
    }
    groups
        .into_iter()
        .map(|((method, n), group)| {
            let strata: Vec<Vec<f64>> = group.by_task.into_values().collect();
            Row {
                method,
                num_labeled_trajectories: n,
                runs: strata.iter().map(Vec::len).sum(),
                tasks: strata.len(),
                missing: group.missing,
                iqm: bootstrap.estimate(Aggregate::Iqm, &strata),
                mean: bootstrap.estimate(Aggregate::Mean, &strata),
            }
        })
        .collect()
}

/// Bins per training curve.
const CURVE_BINS: u64 = 200;

/// The LAM stage's probe MSE per method: each run averaged within step
/// bins, then mean ± 1 standard deviation over the runs in each bin.
fn probe_curves(runs: &[&RunResult], colour_of: &BTreeMap<&str, usize>) -> Vec<plots::Curve> {
    let curve = |r: &RunResult| r.curve("lam", "probe_mse").to_vec();
    let last = runs
        .iter()
        .filter_map(|r| curve(r).last().map(|p| p.0))
        .max()
        .unwrap_or(0);
    let width = last.div_ceil(CURVE_BINS).max(1);
    let mut by_method: BTreeMap<&str, BTreeMap<u64, Vec<f64>>> = BTreeMap::new();
    for run in runs {
        let mut bins: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
        for (step, v) in curve(run) {
            bins.entry(step / width).or_default().push(v);
        }
        let method = by_method.entry(run.method.as_str()).or_default();
        for (bin, values) in bins {
            method.entry(bin).or_default().extend(stats::mean(&values));
        }
    }
    by_method
        .into_iter()
        .filter(|(_, bins)| !bins.is_empty())
        .map(|(method, bins)| plots::Curve {
            label: method.to_string(),
            colour: colour_of.get(method).copied().unwrap_or(0),
            points: bins
                .into_iter()
                .filter_map(|(bin, values)| {
                    let m = stats::mean(&values)?;
                    let sd = if values.len() > 1 {
                        (values.iter().map(|v| (v - m).powi(2)).sum::<f64>()
                            / (values.len() - 1) as f64)
                            .sqrt()
                    } else {
                        0.0
                    };
                    let x = (bin * width) as f64 + (width as f64 - 1.0) / 2.0;
                    Some((x, m, m - sd, m + sd))
                })
                .collect(),
        })
        .collect()
}

/// A number to four significant digits.
pub(crate) fn num(x: f64) -> String {
    let a = x.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{x:.3e}")
    } else {
        let decimals = (3 - a.log10().floor() as i32).max(0) as usize;
        format!("{x:.decimals$}")
    }
}

pub(crate) fn cell(text: &str) -> String {
    text.replace('|', "\\|")
}

fn estimate_cells(e: Option<Estimate>) -> String {
    match e {
        Some(e) => format!("{} | [{}, {}]", num(e.point), num(e.lower), num(e.upper)),
        None => "— | —".into(),
    }
}

fn markdown(summary: &Summary) -> String {
    let b = &summary.bootstrap;
    let tasks: BTreeSet<&str> = summary.runs.iter().map(|r| r.task.as_str()).collect();
    let mut md = String::new();
    let _ = writeln!(md, "# Results\n");
    let _ = writeln!(
        md,
        "{} runs, {} methods, {} tasks. IQM: the mean of the middle 50% of all runs' scores \
         pooled over tasks (25% trimmed from each end, as scipy's `trim_mean`); mean: the mean \
         over tasks of each task's mean. Intervals: {:.0}% percentile intervals of a bootstrap \
         that redraws each task's runs with replacement within that task ({} replicates, \
         ChaCha8 seed {}), as rliable (Agarwal et al. 2021).\n",
        summary.runs.len(),
        summary.colours.len(),
        tasks.len(),
        100.0 * b.confidence,
        b.reps,
        b.seed
    );
    for table in &summary.tables {
        if table.rows.is_empty() {
            continue;
        }
        let better = if table.lower_is_better {
            "lower is better"
        } else {
            "higher is better"
        };
        let _ = writeln!(md, "## {} ({better})\n", table.metric);
        let counts = table
            .rows
            .iter()
            .any(|r| r.num_labeled_trajectories.is_some());
        let ci = format!("{:.0}% CI", 100.0 * b.confidence);
        if counts {
            let _ = writeln!(
                md,
                "| method | labelled trajectories | runs | tasks | IQM | {ci} | mean | {ci} |"
            );
            let _ = writeln!(md, "|---|---:|---:|---:|---:|---|---:|---|");
        } else {
            let _ = writeln!(md, "| method | runs | tasks | IQM | {ci} | mean | {ci} |");
            let _ = writeln!(md, "|---|---:|---:|---:|---|---:|---|");
        }
        for row in &table.rows {
            let n = row
                .num_labeled_trajectories
                .map(|n| format!("{n} | "))
                .unwrap_or_default();
            let _ = writeln!(
                md,
                "| {} | {n}{} | {} | {} | {} |",
                cell(&row.method),
                row.runs,
                row.tasks,
                estimate_cells(row.iqm),
                estimate_cells(row.mean)
            );
        }
        let missing: Vec<String> = table
            .rows
            .iter()
            .filter(|r| r.missing > 0)
            .map(|r| format!("{} ({})", r.method, r.missing))
            .collect();
        if !missing.is_empty() {
            let _ = writeln!(
                md,
                "\nRuns left out for a non-finite value: {}.",
                missing.join(", ")
            );
        }
        let _ = writeln!(md);
    }
    if !summary.plots.is_empty() {
        let _ = writeln!(md, "## Plots\n");
        for plot in &summary.plots {
            let _ = writeln!(md, "![{plot}]({plot})\n");
        }
        let colours: Vec<String> = summary
            .colours
            .iter()
            .map(|(m, c)| format!("{m} `{c}`"))
            .collect();
        let _ = writeln!(md, "Colours: {}.", colours.join(", "));
        if !summary.plots_have_text {
            let _ = writeln!(
                md,
                "\nThe plots carry no text: no font was found (install Debian's `fonts-dejavu-core` \
                 or set `{}`). x: training step, method or labelled trajectories; y: the metric.",
                plots::FONT_ENV
            );
        }
        let _ = writeln!(md);
    }
    let _ = writeln!(md, "## Runs\n");
    let _ = writeln!(
        md,
        "| run | method | task | seed | steps | final probe MSE | final FDM loss |"
    );
    let _ = writeln!(md, "|---|---|---|---:|---:|---:|---:|");
    let opt = |x: Option<f64>| x.map_or_else(|| "—".into(), num);
    for r in &summary.runs {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} |",
            cell(&r.dir.display().to_string()),
            cell(&r.method),
            cell(&r.task),
            r.seed,
            r.steps.map_or_else(|| "—".into(), |s| s.to_string()),
            opt(r.final_probe_mse),
            opt(r.final_fdm_loss)
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_folders_are_named_from_the_report_folder() {
        let cwd = std::env::current_dir().unwrap();
        assert_eq!(
            relative_to(&cwd.join("runs/science/a"), Path::new("docs/science")),
            PathBuf::from("../../runs/science/a")
        );
        assert_eq!(
            relative_to(Path::new("runs/x/y"), Path::new("runs/report")),
            PathBuf::from("../x/y")
        );
        assert_eq!(
            relative_to(Path::new("out/../runs/r"), Path::new("./runs")),
            PathBuf::from("r")
        );
        assert_eq!(
            relative_to(Path::new("runs"), Path::new("runs")),
            PathBuf::from(".")
        );
    }

    struct TempDir(PathBuf);

    impl TempDir {
        fn new(name: &str) -> Self {
            let dir = std::env::temp_dir().join(format!("report-{name}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).unwrap();
            Self(dir)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn write(path: &Path, text: &str) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }

    /// A run folder as `train-lam` leaves it.
    fn fake_run(dir: &Path, lam: &str, seed: u64, summary: &str, metrics: &str) {
        write(
            &dir.join("config.toml"),
            &format!("[general]\nseed = {seed}\nframe_stack = 4\n\n[lam]\n{lam}\n"),
        );
        write(&dir.join("lam_summary.json"), summary);
        write(&dir.join("metrics.jsonl"), metrics);
    }

    fn metrics(steps: impl Iterator<Item = u64>, mse: impl Fn(u64) -> f64) -> String {
        steps
            .map(|s| format!("{{\"stage\":\"lam\",\"step\":{s},\"fdm_loss\":1.0,\"probe_mse\":{},\"lr\":0.0001}}\n", mse(s)))
            .collect()
    }

    #[test]
    fn method_names_follow_the_config() {
        use FdmTarget::*;
        use LamArchitecture::*;
        assert_eq!(method_name(Resnet, &Next), "LAPO");
        assert_eq!(method_name(Resnet, &Twin), "LAPO-Twin");
        assert_eq!(
            method_name(Resnet, &Embedding("siglip".into())),
            "LAPO+VLM(siglip)"
        );
        assert_eq!(method_name(Trans, &Next), "LAPO-Trans");
        assert_eq!(method_name(Trans, &Twin), "LAPO-Trans-Twin");
        assert_eq!(
            method_name(Trans, &Embedding("clip".into())),
            "LAPO-Trans+VLM(clip)"
        );

        let tmp = TempDir::new("config");
        let path = tmp.0.join("config.toml");
        write(
            &path,
            "[general]\nseed = 3\n[lam]\narchitecture = \"trans\"\ntarget = \"embedding:clip\"\n",
        );
        assert_eq!(
            read_config(&path).unwrap(),
            ("LAPO-Trans+VLM(clip)".into(), 3)
        );
        // The saved config of a real preset parses, with its defaults.
        let preset = crate::config::Config::preset(crate::config::Preset::LapoVlm);
        write(&path, &preset.to_toml().unwrap());
        assert_eq!(read_config(&path).unwrap(), ("LAPO+VLM(vlm)".into(), 0));
        for (bad, names) in [
            ("[lam]\ntarget = \"pixels\"\n", "embedding:KEY"),
            ("[lam]\narchitecture = \"mlp\"\n", "lam.architecture"),
            ("[general]\nseed = -1\n", "general.seed"),
            ("[general\n", "config.toml"),
        ] {
            write(&path, bad);
            let err = read_config(&path).unwrap_err().to_string();
            assert!(err.contains("config.toml") && err.contains(names), "{err}");
        }
    }

    #[test]
    fn metrics_keep_the_last_line_of_a_repeated_step() {
        let tmp = TempDir::new("metrics");
        let path = tmp.0.join("metrics.jsonl");
        write(
            &path,
            "{\"stage\":\"lam\",\"step\":1,\"probe_mse\":3.0,\"fdm_loss\":9.0}\n\
             {\"stage\":\"lam\",\"step\":2,\"probe_mse\":2.0,\"fdm_loss\":8.0}\n\
             \n\
             {\"stage\":\"lam\",\"step\":2,\"probe_mse\":1.5,\"fdm_loss\":null,\"note\":\"x\"}\n\
             {\"stage\":\"bc\",\"step\":1,\"loss\":0.5}\n\
             {\"stage\":\"lam\",\"step\":3,\"probe_mse\":1.",
        );
        let curves = read_metrics(&path).unwrap();
        assert_eq!(curves["lam"]["probe_mse"], vec![(1, 3.0), (2, 1.5)]);
        // The repeated step's null replaced its earlier value.
        assert_eq!(curves["lam"]["fdm_loss"], vec![(1, 9.0)]);
        assert!(!curves["lam"].contains_key("note"));
        assert_eq!(curves["bc"]["loss"], vec![(1, 0.5)]);

        write(
            &path,
            "{\"stage\":\"lam\",\"step\":1,\"probe_mse\":1}\n{\"stage\":\"lam\",\"st\n{\"stage\":\"lam\",\"step\":3}\n",
        );
        let err = read_metrics(&path).unwrap_err().to_string();
        assert!(err.contains("metrics.jsonl:2"), "{err}");
        write(&path, "{\"stage\":\"lam\",\"probe_mse\":1}\n");
        let err = read_metrics(&path).unwrap_err().to_string();
        assert!(
            err.contains("metrics.jsonl") && err.contains("line 1") && err.contains("step"),
            "{err}"
        );
    }

    #[test]
    fn tasks_come_from_the_summary_or_the_path() {
        assert_eq!(
            task_from_path(Path::new("runs/lapo/door-open/seed0")),
            "door-open"
        );
        assert_eq!(
            task_from_path(Path::new("runs/window-close-s1")),
            "window-close"
        );
        assert_eq!(
            task_from_path(Path::new("runs/button-press-topdown_s2")),
            "button-press-topdown"
        );
        assert_eq!(task_from_path(Path::new("runs/pick-place/x")), "pick-place");
        assert_eq!(
            task_from_path(Path::new("runs/custom-env-s0")),
            "custom-env-s0"
        );

        let tmp = TempDir::new("task");
        let dir = tmp.0.join("reach-s0");
        fake_run(
            &dir,
            "",
            0,
            r#"{"task": "push", "steps": 2, "final_fdm_loss": 1.0, "final_probe_mse": 0.5}"#,
            &metrics(1..=2, |_| 1.0),
        );
        assert_eq!(read_run(&dir).unwrap().task, "push");
        write(
            &dir.join("lam_summary.json"),
            r#"{"steps": 2, "final_fdm_loss": 1.0, "final_probe_mse": 0.5}"#,
        );
        assert_eq!(read_run(&dir).unwrap().task, "reach");
    }

    #[test]
    fn broken_or_missing_files_are_named() {
        let tmp = TempDir::new("broken");
        let dir = tmp.0.join("push-s0");
        fake_run(
            &dir,
            "",
            0,
            r#"{"steps": 2, "final_fdm_loss": 1.0, "final_probe_mse": 0.5}"#,
            &metrics(1..=2, |_| 1.0),
        );
        assert!(read_run(&dir).is_ok());

        let cases = [
            ("lam_summary.json", "{\"steps\": 2,", "lam_summary.json"),
            (
                "lam_summary.json",
                "{\"steps\": 2, \"final_fdm_loss\": 1.0}",
                "final_probe_mse",
            ),
            (
                "lam_summary.json",
                "{\"final_probe_mse\": \"low\"}",
                "final_probe_mse",
            ),
            (
                "eval.json",
                "[{\"num_labeled_trajectories\": 2, \"success_rate\": 1.5}]",
                "eval.json",
            ),
            ("eval.json", "[{\"success_rate\": 0.5}]", "eval.json"),
        ];
        for (file, text, named) in cases {
            let path = dir.join(file);
            let before = std::fs::read_to_string(&path).ok();
            write(&path, text);
            let err = read_run(&dir).unwrap_err().to_string();
            assert!(err.contains(file) && err.contains(named), "{file}: {err}");
            match before {
                Some(b) => write(&path, &b),
                None => std::fs::remove_file(&path).unwrap(),
            }
        }
        std::fs::remove_file(dir.join("metrics.jsonl")).unwrap();
        let err = read_run(&dir).unwrap_err().to_string();
        assert!(
            err.contains("metrics.jsonl") && err.contains("missing"),
            "{err}"
        );
        std::fs::remove_file(dir.join("lam_summary.json")).unwrap();
        let err = collect_runs(std::slice::from_ref(&tmp.0))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("lam_summary.json") && err.contains("missing"),
            "{err}"
        );

        let empty = TempDir::new("empty");
        let err = collect_runs(std::slice::from_ref(&empty.0))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("no run folders") && err.contains("report-empty"),
            "{err}"
        );
        let gone = empty.0.join("gone");
        let err = collect_runs(&[gone]).unwrap_err().to_string();
        assert!(
            err.contains("could not read") && err.contains("gone"),
            "{err}"
        );
    }

    #[test]
    fn a_run_with_only_an_evaluation_takes_its_defaults_from_the_run() {
        let tmp = TempDir::new("eval-only");
        let dir = tmp.0.join("drawer-open-s4");
        write(
            &dir.join("config.toml"),
            "[general]\nseed = 4\n[lam]\ntarget = \"twin\"\n",
        );
        write(
            &dir.join("eval.json"),
            r#"{"num_labeled_trajectories": 8, "success_rate": 0.5}"#,
        );
        let runs = collect_runs(std::slice::from_ref(&tmp.0)).unwrap();
        assert_eq!(runs.len(), 1);
        assert_eq!(runs[0].lam, None);
        let expected = EvalResult {
            method: "LAPO-Twin".into(),
            task: "drawer-open".into(),
            seed: 4,
            num_labeled_trajectories: 8,
            success_rate: 0.5,
        };
        assert_eq!(runs[0].evals, vec![expected]);
        // Two entries for one (method, task, seed, count) would count twice.
        write(
            &dir.join("eval.json"),
            r#"[{"num_labeled_trajectories": 8, "success_rate": 0.5}, {"num_labeled_trajectories": 8, "success_rate": 0.25}]"#,
        );
        let err = collect_runs(std::slice::from_ref(&tmp.0))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("8 labelled") && err.contains("eval.json"),
            "{err}"
        );
    }

    #[test]
    fn the_same_method_task_and_seed_twice_is_an_error() {
        let tmp = TempDir::new("dup");
        let summary = r#"{"steps": 2, "final_fdm_loss": 1.0, "final_probe_mse": 0.5}"#;
        fake_run(
            &tmp.0.join("a/reach"),
            "",
            1,
            summary,
            &metrics(1..=2, |_| 1.0),
        );
        fake_run(
            &tmp.0.join("b/reach"),
            "",
            1,
            summary,
            &metrics(1..=2, |_| 1.0),
        );
        let err = collect_runs(std::slice::from_ref(&tmp.0))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("seed 1") && err.contains("a/reach") && err.contains("b/reach"),
            "{err}"
        );
        // One folder given twice is one run.
        let root = tmp.0.join("a");
        assert_eq!(
            collect_runs(&[root.clone(), root.join("reach")])
                .unwrap()
                .len(),
            1
        );
    }

    #[test]
    fn collects_two_runs_and_writes_the_report() {
        let tmp = TempDir::new("collect");
        let runs_dir = tmp.0.join("runs");
        // LAPO on reach, seed 0: resumed at step 50, so 51..=60 appear twice.
        let mut log = metrics(1..=60, |s| 2.0 / s as f64);
        log.push_str(&metrics(51..=100, |s| 1.0 / s as f64));
        fake_run(
            &runs_dir.join("lapo/reach/s0"),
            "architecture = \"resnet\"\ntarget = \"next\"",
            0,
            r#"{"steps": 100, "final_fdm_loss": 0.25, "final_probe_mse": 0.125}"#,
            &log,
        );
        // LAPO+VLM on push (from the summary), seed 7, with evaluations in
        // both the stages' format and the full one.
        let vlm = runs_dir.join("vlm-s7");
        fake_run(
            &vlm,
            "target = \"embedding:siglip\"",
            7,
            r#"{"task": "push", "steps": 80, "final_fdm_loss": 0.5, "final_probe_mse": 0.0625}"#,
            &metrics(1..=80, |s| 0.5 / s as f64),
        );
        write(
            &vlm.join("eval.json"),
            r#"[{"task": "push", "num_labeled_trajectories": 2, "episodes": 50, "successes": 10, "success_rate": 0.2, "distractors": "none"},
                {"method": "LAPO+VLM(siglip)", "task": "push", "seed": 7, "num_labeled_trajectories": 16, "success_rate": 0.75}]"#,
        );
        write(&runs_dir.join("notes/readme.txt"), "not a run");

        let runs = collect_runs(std::slice::from_ref(&runs_dir)).unwrap();
        assert_eq!(runs.len(), 2);
        let (lapo, vlm) = (&runs[0], &runs[1]);
        assert_eq!(
            (lapo.method.as_str(), lapo.task.as_str(), lapo.seed),
            ("LAPO", "reach", 0)
        );
        assert_eq!(
            (vlm.method.as_str(), vlm.task.as_str(), vlm.seed),
            ("LAPO+VLM(siglip)", "push", 7)
        );
        let curve = lapo.curve("lam", "probe_mse");
        assert_eq!(curve.len(), 100);
        assert_eq!(curve[54], (55, 1.0 / 55.0), "the resumed line wins");
        assert_eq!(curve[9], (10, 0.2));
        assert_eq!(vlm.evals.len(), 2);
        assert_eq!(vlm.evals[0].method, "LAPO+VLM(siglip)");
        assert_eq!(
            (vlm.evals[0].seed, vlm.evals[0].num_labeled_trajectories),
            (7, 2)
        );

        let out = tmp.0.join("report");
        let boot = Bootstrap {
            reps: 200,
            confidence: 0.95,
            seed: 1,
        };
        let summary = write_report_with(&runs, &out, &boot).unwrap();
        let probe = &summary.tables[0];
        assert_eq!(probe.metric, "final_probe_mse");
        let rows: Vec<(&str, usize, f64, f64, f64)> = probe
            .rows
            .iter()
            .map(|r| {
                let e = r.iqm.unwrap();
                (r.method.as_str(), r.runs, e.point, e.lower, e.upper)
            })
            .collect();
        assert_eq!(
            rows,
            vec![
                ("LAPO", 1, 0.125, 0.125, 0.125),
                ("LAPO+VLM(siglip)", 1, 0.0625, 0.0625, 0.0625)
            ]
        );
        let success = &summary.tables[2];
        let counts: Vec<(Option<usize>, f64)> = success
            .rows
            .iter()
            .map(|r| (r.num_labeled_trajectories, r.iqm.unwrap().point))
            .collect();
        assert_eq!(counts, vec![(Some(2), 0.2), (Some(16), 0.75)]);
        assert_eq!(
            summary.plots,
            vec![
                "probe_mse_curve.png",
                "final_probe_mse.png",
                "success_rate.png"
            ]
        );

        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        assert!(
            md.contains("| LAPO | 1 | 1 | 0.1250 | [0.1250, 0.1250] |"),
            "{md}"
        );
        assert!(
            md.contains("| LAPO+VLM(siglip) | 16 | 1 | 1 | 0.7500 |"),
            "{md}"
        );
        assert!(md.contains("## success_rate (higher is better)"), "{md}");
        let json: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap())
                .unwrap();
        assert_eq!(json["tables"][0]["rows"][1]["iqm"]["point"], 0.0625);
        assert_eq!(json["runs"][1]["task"], "push");
        assert_eq!(json["bootstrap"]["reps"], 200);
        for plot in &summary.plots {
            let img = image::open(out.join(plot)).unwrap();
            assert_eq!((img.width(), img.height()), (plots::WIDTH, plots::HEIGHT));
        }
        let leftovers: Vec<_> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains("tmp"))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
    }

    #[test]
    fn tables_stratify_by_task_and_leave_out_non_finite_runs() {
        let run = |method: &str, task: &str, seed, mse| RunResult {
            dir: PathBuf::from(format!("{method}-{task}-{seed}")),
            method: method.into(),
            task: task.into(),
            seed,
            lam: Some(LamResult {
                steps: Some(10),
                final_probe_mse: mse,
                final_fdm_loss: Some(1.0),
                curves: BTreeMap::new(),
            }),
            evals: Vec::new(),
        };
        let runs = vec![
            run("LAPO", "reach", 0, Some(0.0)),
            run("LAPO", "reach", 1, Some(0.0)),
            run("LAPO", "push", 0, Some(1.0)),
            run("LAPO", "push", 1, Some(1.0)),
            run("LAPO", "push", 2, None),
        ];
        let tmp = TempDir::new("strata");
        let summary = write_report_with(
            &runs,
            &tmp.0,
            &Bootstrap {
                reps: 300,
                confidence: 0.95,
                seed: 0,
            },
        )
        .unwrap();
        let row = &summary.tables[0].rows[0];
        assert_eq!((row.runs, row.tasks, row.missing), (4, 2, 1));
        // Two 0s and two 1s in every replicate: the mean of task means is
        // 0.5 with no spread.
        assert_eq!(
            row.mean,
            Some(Estimate {
                point: 0.5,
                lower: 0.5,
                upper: 0.5
            })
        );
        let md = std::fs::read_to_string(tmp.0.join("report.md")).unwrap();
        assert!(md.contains("non-finite value: LAPO (1)"), "{md}");
        // No curves, no evaluations: only the final-MSE plot.
        assert_eq!(summary.plots, vec!["final_probe_mse.png"]);
    }

    #[test]
    fn numbers_keep_four_significant_digits() {
        assert_eq!(num(0.125), "0.1250");
        assert_eq!(num(12.3456), "12.35");
        assert_eq!(num(0.0), "0");
        assert_eq!(num(1.5e-5), "1.500e-5");
        assert_eq!(num(2500.0), "2500");
    }
}
