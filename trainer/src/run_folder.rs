//! The one reader of a run folder, with the types the stages write: the
//! report, the sweep and `--resume` all read `config.toml`,
//! `lam_summary.json`, `metrics.jsonl` and `eval.json` through it, so they
//! cannot disagree about what a file means.
//!
//! A value that was not finite is written as `null` (serde_json's NaN) and
//! read back as NaN: a diverged run is a result to show, not a broken file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::TrainerError;
use crate::config::{Config, Method};

/// The resolved config a stage saved; its presence makes a run folder.
pub const CONFIG: &str = "config.toml";
/// What `train-lam` reports when it finishes.
pub const LAM_SUMMARY: &str = "lam_summary.json";
/// One JSON object per logged step of any stage.
pub const METRICS: &str = "metrics.jsonl";
/// The policy's success rates, one entry per labelled-trajectory count.
pub const EVAL: &str = "eval.json";

/// What went wrong, naming the file at fault.
#[derive(Debug, thiserror::Error)]
pub enum FolderError {
    #[error("could not read {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path}: {source}{}", .key.as_ref().map(|k| format!(" (in `{k}`)")).unwrap_or_default())]
    Json {
        path: PathBuf,
        /// The key whose value was wrong, when the error is about one.
        key: Option<String>,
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

    #[error(transparent)]
    Config(#[from] TrainerError),
}

/// Serde for a float that a run may have made NaN: `null` both ways.
pub mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(value: &f64, s: S) -> Result<S::Ok, S::Error> {
        if value.is_finite() {
            s.serialize_f64(*value)
        } else {
            s.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

/// One line of `metrics.jsonl`: a stage's step and its numeric metrics
/// (`null` for a non-finite one; other values are carried but not numbers).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct MetricsLine {
    pub stage: String,
    pub step: u64,
    #[serde(flatten)]
    pub values: BTreeMap<String, serde_json::Value>,
}

/// A line of `metrics.jsonl` as read: its text and what it parsed to.
pub struct ParsedLine<'a> {
    /// 1-based.
    pub number: usize,
    pub text: &'a str,
    pub line: Result<MetricsLine, serde_json::Error>,
}

/// Every non-empty line of a `metrics.jsonl` text.
pub fn parse_metrics(text: &str) -> Vec<ParsedLine<'_>> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| ParsedLine {
            number: i + 1,
            text: l,
            line: serde_json::from_str(l),
        })
        .collect()
}

/// stage -> metric -> `(step, value)`, one finite value per step, by step.
pub type Curves = BTreeMap<String, BTreeMap<String, Vec<(u64, f64)>>>;

/// The curves of `metrics.jsonl` at `path`. When a `(stage, step)` appears
/// again (folders resumed before `--resume` dropped the lines past the
/// checkpoint repeat those steps) the last line wins; `null` is no point. A
/// cut-off last line (a run killed mid-write) is skipped; any other bad line
/// is an error.
pub fn read_curves(path: &Path) -> Result<Curves, FolderError> {
    let text = read_text(path)?;
    let count = text.lines().count();
    let mut lines: BTreeMap<(String, u64), BTreeMap<String, serde_json::Value>> = BTreeMap::new();
    for parsed in parse_metrics(&text) {
        match parsed.line {
            Ok(l) => {
                lines.insert((l.stage, l.step), l.values);
            }
            Err(_) if parsed.number == count && !text.ends_with('\n') => {
                tracing::warn!(file = %path.display(), line = parsed.number, "skipping a cut-off last line");
            }
            Err(source) => {
                return Err(FolderError::JsonLine {
                    path: path.to_path_buf(),
                    line: parsed.number,
                    source,
                });
            }
        }
    }
    let mut curves = Curves::new();
    for ((stage, step), values) in lines {
        for (metric, value) in values {
            if let Some(v) = value.as_f64().filter(|v| v.is_finite()) {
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

/// One entry of `eval.json`: the stages write `task`,
/// `num_labeled_trajectories` and `success_rate` (and episode counts);
/// `method` and `seed` may name another run's, else they are this run's.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct EvalEntry {
    pub method: Option<String>,
    pub task: Option<String>,
    pub seed: Option<u64>,
    pub num_labeled_trajectories: usize,
    /// In [0, 1].
    pub success_rate: f64,
}

/// What `train-lam` reports.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct LamSummary {
    /// What was trained (absent in summaries written before it was
    /// recorded; a report then reads it from the run's config).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<Method>,
    /// The dataset's task and whether its frames had distractors.
    pub task: Option<String>,
    pub distractors_enabled: Option<bool>,
    pub steps: usize,
    /// NaN (`null`) when training diverged.
    #[serde(with = "nan_as_null")]
    pub final_fdm_loss: f64,
    /// The action probe's MSE over the whole dataset after training.
    #[serde(with = "nan_as_null")]
    pub final_probe_mse: f64,
}

/// A run folder: its config, and readers of what its stages left.
#[derive(Debug, Clone)]
pub struct RunFolder {
    pub dir: PathBuf,
    pub config: Config,
}

impl RunFolder {
    /// Whether `dir` holds a run (a saved config).
    pub fn is_run(dir: &Path) -> bool {
        dir.join(CONFIG).is_file()
    }

    /// Reads `dir`'s saved config.
    pub fn open(dir: &Path) -> Result<Self, FolderError> {
        Ok(Self {
            dir: dir.to_path_buf(),
            config: Config::load(&dir.join(CONFIG))?,
        })
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// The LAM's summary, `None` until `train-lam` has finished.
    pub fn lam_summary(&self) -> Result<Option<LamSummary>, FolderError> {
        read_lam_summary(&self.path(LAM_SUMMARY))
    }

    /// The logged curves, `None` when nothing was logged.
    pub fn curves(&self) -> Result<Option<Curves>, FolderError> {
        let path = self.path(METRICS);
        if !path.is_file() {
            return Ok(None);
        }
        read_curves(&path).map(Some)
    }

    /// The evaluations, `None` until `eval` has run; one object is a list
    /// of one.
    pub fn evals(&self) -> Result<Option<Vec<EvalEntry>>, FolderError> {
        let path = self.path(EVAL);
        if !path.is_file() {
            return Ok(None);
        }
        let text = read_text(&path)?;
        let value: serde_json::Value = parse_json(&path, &text)?;
        let entries: Vec<EvalEntry> = if value.is_array() {
            parse_json(&path, &text)?
        } else {
            vec![parse_json(&path, &text)?]
        };
        for (i, e) in entries.iter().enumerate() {
            if !(0.0..=1.0).contains(&e.success_rate) {
                return Err(FolderError::Invalid {
                    path,
                    message: format!("entry {i}: success_rate must be a number in [0, 1]"),
                });
            }
        }
        Ok(Some(entries))
    }
}

/// `lam_summary.json` at `path`, `None` when it is not there.
pub fn read_lam_summary(path: &Path) -> Result<Option<LamSummary>, FolderError> {
    if !path.is_file() {
        return Ok(None);
    }
    let mut summary: LamSummary = parse_json(path, &read_text(path)?)?;
    summary.task = summary.task.filter(|t| !t.is_empty());
    Ok(Some(summary))
}

fn read_text(path: &Path) -> Result<String, FolderError> {
    std::fs::read_to_string(path).map_err(|source| FolderError::Read {
        path: path.to_path_buf(),
        source,
    })
}

/// Parses `text` of the file `path`, naming the key a wrong value stood at.
fn parse_json<T: serde::de::DeserializeOwned>(path: &Path, text: &str) -> Result<T, FolderError> {
    serde_json::from_str(text).map_err(|source| {
        let about_a_value = source.is_data() && !source.to_string().starts_with("missing field");
        FolderError::Json {
            path: path.to_path_buf(),
            key: about_a_value
                .then(|| key_before(text, source.line(), source.column()))
                .flatten(),
            source,
        }
    })
}

/// The last object key before (line, column) of a JSON text: where serde
/// stopped on a value of the wrong type.
fn key_before(text: &str, line: usize, column: usize) -> Option<String> {
    let offset: usize = text
        .split_inclusive('\n')
        .take(line.saturating_sub(1))
        .map(str::len)
        .sum::<usize>()
        + column;
    let head = text.get(..offset.min(text.len()))?;
    let before_colon = head[..head.rfind(':')?].trim_end().strip_suffix('"')?;
    let start = before_colon.rfind('"')?;
    Some(before_colon[start + 1..].to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_diverged_summary_reads_back_as_nan() {
        let diverged = LamSummary {
            method: None,
            task: Some("push".into()),
            distractors_enabled: Some(true),
            steps: 8,
            final_fdm_loss: f64::NAN,
            final_probe_mse: f64::INFINITY,
        };
        let text = serde_json::to_string(&diverged).unwrap();
        assert!(
            text.contains("\"final_fdm_loss\":null") && text.contains("\"final_probe_mse\":null"),
            "{text}"
        );
        let dir = std::env::temp_dir().join(format!("run-folder-nan-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(LAM_SUMMARY);
        std::fs::write(&path, &text).unwrap();
        let back = read_lam_summary(&path).unwrap().unwrap();
        assert!(back.final_fdm_loss.is_nan() && back.final_probe_mse.is_nan());
        assert_eq!((back.steps, back.task.as_deref()), (8, Some("push")));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_value_of_the_wrong_type_names_its_key() {
        let path = Path::new("x/lam_summary.json");
        let err = parse_json::<LamSummary>(path, "{\"steps\": 2,\n \"final_probe_mse\": \"low\"}")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("lam_summary.json") && err.contains("(in `final_probe_mse`)"),
            "{err}"
        );
        let err = parse_json::<LamSummary>(path, "{\"steps\": 2, \"final_fdm_loss\": 1.0}")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("missing field `final_probe_mse`") && !err.contains("(in"),
            "{err}"
        );
    }
}
