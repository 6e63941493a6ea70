//! `trainer sweep`: the paper's VLM benchmark protocol ("The Promise of
//! Promptable Representations", Setup) on small subsets: for one model,
//! every prompt × layer × source × reduce combination is encoded and a
//! LAPO+VLM LAM trained on it per task; combinations are ranked by the
//! final action-probe MSE (lower is better), next to LAPO with and without
//! distractors as references (the paper's Fig. 5 and Fig. 11).
//!
//! This module holds what needs no server or GPU: the grid, the table rows,
//! ranking, and the CSV/Markdown text. A sweep runs in three steps that a
//! cluster scheduler can spread: [`plan`] writes every run as one line of
//! JSON, [`run`] does runs by index (idempotently; any number of processes
//! at once), [`collect`] builds the table and plots from the run folders.
//! `trainer sweep` is the three in a row.

pub mod collect;
pub mod compare;
mod compare_text;
pub mod cross_model;
pub mod latent_size;
pub mod model;
pub mod models;
pub mod plan;
pub mod run;

pub use collect::{Collected, collect};
pub use compare::{CompareOptions, Compared, compare};
pub use model::{ModelKind, ModelRecord};
pub use models::{ModelSource, ModelsOptions, run_models};
pub use plan::{PlanOptions, PlannedRun, SweepPlan, UnivlaKeys, plan};
pub use run::{RunTally, run};

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use crate::encode::{Reduce, Source};
use crate::io::write_atomic;
use crate::prompts::{PromptError, PromptSpec, TEMPLATES};
use crate::report::plots::{self, Group, Ranked, Text};
use crate::report::stats;
use crate::report::{cell, num};

#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error(transparent)]
    Prompt(#[from] PromptError),
    #[error("{0}")]
    Options(String),
    #[error(transparent)]
    Report(#[from] crate::report::ReportError),
    #[error(transparent)]
    Write(#[from] crate::TrainerError),
    /// Boxed: the pipeline's errors hold every stage's.
    #[error(transparent)]
    Pipeline(Box<crate::pipeline::PipelineError>),
    #[error(transparent)]
    Encode(#[from] crate::encode::EncodeError),
    #[error(transparent)]
    Env(#[from] promptlam_env::EnvError),
    #[error(transparent)]
    Folder(#[from] crate::run_folder::FolderError),
    #[error("{}: {source}", .path.display())]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}:{line}: {source}", .path.display())]
    Json {
        path: std::path::PathBuf,
        line: usize,
        #[source]
        source: serde_json::Error,
    },
}

impl From<crate::pipeline::PipelineError> for SweepError {
    fn from(e: crate::pipeline::PipelineError) -> Self {
        Self::Pipeline(Box::new(e))
    }
}

/// The values to sweep, as given on the command line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GridSpec {
    pub prompts: Vec<PromptSpec>,
    pub layers: Vec<i64>,
    pub sources: Vec<Source>,
    pub reduces: Vec<Reduce>,
}

/// `--prompts`: `all` (the paper's eight templates) or a comma-separated
/// list of template numbers or names.
pub fn parse_prompts(list: &str) -> Result<Vec<PromptSpec>, SweepError> {
    if list.trim() == "all" {
        return Ok(TEMPLATES
            .iter()
            .map(|t| PromptSpec {
                name: t.name.to_string(),
                template: t.text.to_string(),
            })
            .collect());
    }
    let prompts = list
        .split(',')
        .map(|p| p.trim().parse::<PromptSpec>())
        .collect::<Result<Vec<_>, _>>()?;
    if prompts.is_empty() || prompts.iter().any(|p| p.name == "custom") {
        return Err(SweepError::Options(format!(
            "--prompts `{list}`: expected `all` or template numbers/names (see `trainer prompts`)"
        )));
    }
    Ok(prompts)
}

/// A comma-separated list of values (`--layers -1,-2`, `--sources ...`).
pub fn parse_list<T: std::str::FromStr>(flag: &str, list: &str) -> Result<Vec<T>, SweepError>
where
    T::Err: std::fmt::Display,
{
    let values = list
        .split(',')
        .map(|v| {
            v.trim()
                .parse::<T>()
                .map_err(|e| SweepError::Options(format!("--{flag} `{v}`: {e}")))
        })
        .collect::<Result<Vec<T>, _>>()?;
    if values.is_empty() {
        return Err(SweepError::Options(format!("--{flag} is empty")));
    }
    Ok(values)
}

/// One point of the grid: what the encode stage is asked for.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Combination {
    /// None for image encoders, which take no prompt.
    pub prompt: Option<PromptSpec>,
    pub layer: i64,
    pub source: Source,
    pub reduce: Reduce,
}

impl Combination {
    /// What the encode stage stores for it.
    pub fn representation(&self) -> crate::encode::Representation {
        crate::encode::Representation {
            layer: self.layer,
            source: self.source,
            reduce: self.reduce,
        }
    }

    /// The prompt's table name, `noprompt` without one (as in the key).
    pub fn prompt_name(&self) -> &str {
        self.prompt.as_ref().map_or("noprompt", |p| p.name.as_str())
    }
}

/// The grid a model gets, and what was left out of the asked one and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grid {
    pub combinations: Vec<Combination>,
    pub notes: Vec<String>,
}

/// Expands `spec` for a model: promptable generative models (Molmo) get
/// the whole product; promptable models that cannot generate lose the
/// `generated` source; image encoders (CLIP, DINOv2) have neither prompts
/// nor answers, so their grid collapses to layer × reduce with one
/// `noprompt` entry (prompting them would only repeat the same run).
pub fn expand(spec: &GridSpec, promptable: bool, can_generate: bool) -> Grid {
    let mut notes = Vec::new();
    let prompts: Vec<Option<PromptSpec>> = if promptable {
        spec.prompts.iter().cloned().map(Some).collect()
    } else {
        notes.push(
            "the model is an image encoder (not promptable): no prompts and no `generated` \
             source, so the grid is layer × reduce with one `noprompt` entry"
                .to_string(),
        );
        vec![None]
    };
    let sources: Vec<Source> = if !promptable {
        vec![Source::Prompt]
    } else if can_generate {
        spec.sources.clone()
    } else {
        if spec.sources.contains(&Source::Generated) {
            notes.push("the model cannot generate: the `generated` source is left out".into());
        }
        spec.sources
            .iter()
            .copied()
            .filter(|s| *s != Source::Generated)
            .collect()
    };
    let mut combinations = Vec::new();
    for prompt in &prompts {
        for &layer in &spec.layers {
            for &source in &sources {
                for &reduce in &spec.reduces {
                    combinations.push(Combination {
                        prompt: prompt.clone(),
                        layer,
                        source,
                        reduce,
                    });
                }
            }
        }
    }
    Grid {
        combinations,
        notes,
    }
}

/// What a row stands for: a grid combination of the model, or a reference.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum RowKind {
    Combination {
        model: String,
        combination: Combination,
    },
    /// LAPO (next-frame target) on the distracted datasets, or on the
    /// clean ones (the paper's "LAPO without distractors").
    Reference { distractors: bool },
    /// A baseline method on the distracted datasets (UniVLA), trained on
    /// embeddings stored beforehand.
    Baseline { name: String },
}

/// One row of the table: probe MSE per task.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub kind: RowKind,
    /// task -> final probe MSE (tasks without a finished run are absent;
    /// NaN for a run that diverged).
    pub probe: BTreeMap<String, f64>,
}

impl Row {
    /// References and baselines: the rows the combinations are ranked
    /// against.
    pub fn is_reference(&self) -> bool {
        matches!(
            self.kind,
            RowKind::Reference { .. } | RowKind::Baseline { .. }
        )
    }

    /// The group the row belongs to in the plots: the model, or the reference.
    pub fn group(&self) -> String {
        match &self.kind {
            RowKind::Combination { model, .. } => model.clone(),
            RowKind::Reference { distractors: true } => "LAPO".into(),
            RowKind::Reference { distractors: false } => "LAPO w/o distractors".into(),
            RowKind::Baseline { name } => name.clone(),
        }
    }

    /// `prompt/layer/reduce/source`, the paper's order in Fig. 11.
    pub fn label(&self) -> String {
        match &self.kind {
            RowKind::Combination { combination: c, .. } => format!(
                "{}/{}/{}/{}",
                c.prompt_name(),
                c.layer,
                c.reduce.as_str(),
                c.source.as_str()
            ),
            RowKind::Reference { .. } | RowKind::Baseline { .. } => self.group(),
        }
    }

    fn values(&self) -> Vec<f64> {
        self.probe.values().copied().collect()
    }

    /// Mean over tasks (the ranking key).
    pub fn mean(&self) -> Option<f64> {
        stats::mean(&self.values())
    }

    /// Interquartile mean over tasks.
    pub fn iqm(&self) -> Option<f64> {
        stats::iqm(&self.values())
    }
}

/// Sorts best first: by mean probe MSE over tasks, rows without any
/// finite value last, ties by label so the order is reproducible.
pub fn rank(rows: &mut [Row]) {
    let key = |r: &Row| r.mean().filter(|m| m.is_finite());
    rows.sort_by(|a, b| match (key(a), key(b)) {
        (Some(x), Some(y)) => x.total_cmp(&y).then_with(|| a.label().cmp(&b.label())),
        (Some(_), None) => std::cmp::Ordering::Less,
        (None, Some(_)) => std::cmp::Ordering::Greater,
        (None, None) => a.label().cmp(&b.label()),
    });
}

/// The identifying columns of a row: model, prompt, layer, source, reduce,
/// reference (empty where they do not apply).
fn columns(row: &Row) -> [String; 6] {
    match &row.kind {
        RowKind::Combination { model, combination } => [
            model.clone(),
            combination.prompt_name().to_string(),
            combination.layer.to_string(),
            combination.source.as_str().to_string(),
            combination.reduce.as_str().to_string(),
            String::new(),
        ],
        RowKind::Reference { distractors } => [
            "LAPO".into(),
            String::new(),
            String::new(),
            String::new(),
            String::new(),
            if *distractors {
                "with distractors"
            } else {
                "without distractors"
            }
            .into(),
        ],
        RowKind::Baseline { name } => [
            name.clone(),
            String::new(),
            String::new(),
            String::new(),
            String::new(),
            "baseline".into(),
        ],
    }
}

/// A CSV field, quoted when it has to be.
pub(crate) fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// The ranked table as CSV: full-precision numbers, empty for missing.
pub fn csv(rows: &[Row], tasks: &[String]) -> String {
    let mut out = String::from("rank,model,prompt,layer,source,reduce,reference");
    for task in tasks {
        let _ = write!(out, ",{}", csv_field(&format!("probe_mse_{task}")));
    }
    out.push_str(",mean,iqm\n");
    let opt = |v: Option<f64>| v.map(|v| v.to_string()).unwrap_or_default();
    for (i, row) in rows.iter().enumerate() {
        let _ = write!(out, "{}", i + 1);
        for c in columns(row) {
            let _ = write!(out, ",{}", csv_field(&c));
        }
        for task in tasks {
            let _ = write!(out, ",{}", opt(row.probe.get(task).copied()));
        }
        let _ = writeln!(out, ",{},{}", opt(row.mean()), opt(row.iqm()));
    }
    out
}

/// The ranked table as Markdown, under `notes` (one paragraph each);
/// references are in bold.
pub fn markdown(rows: &[Row], tasks: &[String], notes: &[String]) -> String {
    let mut out = String::from("# Sweep: action-probe MSE per combination\n\n");
    for note in notes {
        let _ = writeln!(out, "{note}\n");
    }
    out.push_str(&markdown_table(rows, tasks));
    out
}

/// The ranked table alone, under its one-line explanation (also a section
/// of `sweep compare`'s `compare.md`).
pub fn markdown_table(rows: &[Row], tasks: &[String]) -> String {
    let mut out = String::new();
    out.push_str(
        "Ranked by the mean over tasks of the final action-probe MSE (lower is better). \
         LAPO references and baselines in bold.\n\n",
    );
    out.push_str("| rank | model | prompt | layer | source | reduce | reference |");
    for task in tasks {
        let _ = write!(out, " {} |", cell(task));
    }
    out.push_str(" mean | IQM |\n|---:|---|---|---:|---|---|---|");
    out.push_str(&"---:|".repeat(tasks.len() + 2));
    out.push('\n');
    let opt = |v: Option<f64>| match v {
        None => "—".to_string(),
        Some(v) if v.is_finite() => num(v),
        Some(_) => "diverged".to_string(),
    };
    for (i, row) in rows.iter().enumerate() {
        let bold = |t: String| {
            if row.is_reference() && !t.is_empty() && t != "—" {
                format!("**{t}**")
            } else {
                t
            }
        };
        let _ = write!(out, "| {} |", i + 1);
        for c in columns(row) {
            let _ = write!(out, " {} |", bold(cell(&c)));
        }
        for task in tasks {
            let _ = write!(out, " {} |", bold(opt(row.probe.get(task).copied())));
        }
        let _ = writeln!(
            out,
            " {} | {} |",
            bold(opt(row.mean())),
            bold(opt(row.iqm()))
        );
    }
    out
}

/// Writes the ranked `rows` into `dir`: `sweep.csv`, `sweep.md`,
/// `probe_by_model.png` (every run's probe MSE per model and reference,
/// Fig. 5) and `ranking.png` (combinations by mean probe MSE with the
/// references as lines, Fig. 11). Every file is written atomically.
pub fn write_outputs(
    dir: &Path,
    rows: &[Row],
    tasks: &[String],
    notes: &[String],
) -> Result<(), SweepError> {
    write_atomic(&dir.join("sweep.csv"), csv(rows, tasks).as_bytes())?;
    write_atomic(
        &dir.join("sweep.md"),
        markdown(rows, tasks, notes).as_bytes(),
    )?;
    let text = Text::from_system();
    let mut groups: Vec<Group> = Vec::new();
    for row in rows {
        let label = row.group();
        // Diverged runs have no point to draw; the table shows them.
        let values = row.probe.values().copied().filter(|v| v.is_finite());
        match groups.iter_mut().find(|g| g.label == label) {
            Some(g) => g.values.extend(values),
            None => groups.push(Group {
                colour: groups.len(),
                label,
                values: values.collect(),
            }),
        }
    }
    let colour_of = |row: &Row| {
        groups
            .iter()
            .find(|g| g.label == row.group())
            .map_or(0, |g| g.colour)
    };
    plots::distributions(
        &dir.join("probe_by_model.png"),
        text,
        "action probe per model (all combinations and tasks)",
        "probe MSE",
        &groups,
    )?;
    plots::ranking(
        &dir.join("ranking.png"),
        text,
        "ranking of hyperparameter combinations (mean over tasks)",
        "probe MSE",
        &ranked(rows, false, colour_of),
        &ranked(rows, true, colour_of),
    )?;
    Ok(())
}

/// The ranking plot's bars (`reference` false: the combinations, in the
/// rows' order) or lines (true: references and baselines), by mean over
/// tasks; rows without a finite mean are left out.
pub(crate) fn ranked(
    rows: &[Row],
    reference: bool,
    colour_of: impl Fn(&Row) -> usize,
) -> Vec<Ranked> {
    rows.iter()
        .filter(|r| r.is_reference() == reference)
        .filter_map(|r| {
            r.mean().filter(|m| m.is_finite()).map(|value| Ranked {
                label: r.label(),
                colour: colour_of(r),
                value,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> GridSpec {
        GridSpec {
            prompts: parse_prompts("all").unwrap(),
            layers: vec![-1, -2],
            sources: vec![Source::Prompt, Source::Generated],
            reduces: vec![Reduce::Mean, Reduce::Last],
        }
    }

    fn row(model: &str, prompt: Option<&str>, probe: &[(&str, f64)]) -> Row {
        Row {
            kind: RowKind::Combination {
                model: model.into(),
                combination: Combination {
                    prompt: prompt.map(|p| p.parse().unwrap()),
                    layer: -2,
                    source: Source::Prompt,
                    reduce: Reduce::Mean,
                },
            },
            probe: probe.iter().map(|(t, v)| (t.to_string(), *v)).collect(),
        }
    }

    fn reference(distractors: bool, probe: &[(&str, f64)]) -> Row {
        Row {
            kind: RowKind::Reference { distractors },
            probe: probe.iter().map(|(t, v)| (t.to_string(), *v)).collect(),
        }
    }

    #[test]
    fn generative_promptable_models_get_the_papers_64_runs() {
        let grid = expand(&spec(), true, true);
        assert_eq!(grid.combinations.len(), 64);
        assert!(grid.notes.is_empty());
        let mut seen: Vec<_> = grid.combinations.iter().map(|c| format!("{c:?}")).collect();
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), 64, "all distinct");
        assert!(
            grid.combinations
                .iter()
                .any(|c| c.prompt_name() == "best" && c.source == Source::Generated)
        );
    }

    #[test]
    fn image_encoders_collapse_to_layer_by_reduce() {
        let grid = expand(&spec(), false, false);
        assert_eq!(grid.combinations.len(), 4);
        assert!(grid.combinations.iter().all(|c| c.prompt.is_none()
            && c.source == Source::Prompt
            && c.prompt_name() == "noprompt"));
        assert!(grid.notes[0].contains("not promptable"), "{:?}", grid.notes);
        // Promptable without generation: prompts stay, `generated` goes.
        let grid = expand(&spec(), true, false);
        assert_eq!(grid.combinations.len(), 32);
        assert!(grid.notes[0].contains("cannot generate"));
    }

    #[test]
    fn parses_the_flags() {
        let p = parse_prompts("1, best,segment").unwrap();
        let names: Vec<_> = p.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, ["next-action", "best", "segment"]);
        assert!(parse_prompts("Look at [task-obj].").is_err());
        assert!(parse_prompts("9").is_err());
        assert_eq!(parse_list::<i64>("layers", "-1,-2").unwrap(), [-1, -2]);
        let sources = parse_list::<Source>("sources", "prompt,generated").unwrap();
        assert_eq!(sources, [Source::Prompt, Source::Generated]);
        let err = parse_list::<Reduce>("reduces", "mean,max").unwrap_err();
        assert!(err.to_string().contains("--reduces `max`"), "{err}");
    }

    #[test]
    fn ranks_by_mean_with_missing_last() {
        let mut rows = vec![
            row("m", Some("best"), &[("push", 0.5), ("reach", 0.3)]),
            reference(true, &[("push", 0.9), ("reach", 0.7)]),
            row("m", Some("segment"), &[]),
            row("m", Some("caption"), &[("push", 0.1), ("reach", 0.3)]),
            reference(false, &[("push", 0.21)]),
        ];
        rank(&mut rows);
        let labels: Vec<String> = rows.iter().map(Row::label).collect();
        assert_eq!(
            labels,
            [
                "caption/-2/mean/prompt",
                "LAPO w/o distractors",
                "best/-2/mean/prompt",
                "LAPO",
                "segment/-2/mean/prompt"
            ]
        );
        assert_eq!(rows[0].mean(), Some(0.2));
        assert_eq!(rows[0].iqm(), Some(0.2));
    }

    #[test]
    fn writes_csv_and_markdown() {
        let tasks = vec!["push".to_string(), "reach".to_string()];
        let rows = vec![
            row(
                "org/model,v2",
                Some("best"),
                &[("push", 0.25), ("reach", 0.5)],
            ),
            reference(false, &[("reach", 0.125)]),
        ];
        let text = csv(&rows, &tasks);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            "rank,model,prompt,layer,source,reduce,reference,probe_mse_push,probe_mse_reach,mean,iqm"
        );
        assert_eq!(
            lines[1],
            "1,\"org/model,v2\",best,-2,prompt,mean,,0.25,0.5,0.375,0.375"
        );
        assert_eq!(
            lines[2],
            "2,LAPO,,,,,without distractors,,0.125,0.125,0.125"
        );
        assert_eq!(lines.len(), 3);

        let md = markdown(&rows, &tasks, &["numbers come from random weights".into()]);
        assert!(md.contains("numbers come from random weights\n"), "{md}");
        let table: Vec<&str> = md.lines().filter(|l| l.starts_with('|')).collect();
        assert_eq!(table.len(), 4, "{md}");
        assert_eq!(table[0].matches('|').count(), table[1].matches('|').count());
        assert!(
            table[2].starts_with("| 1 | org/model,v2 | best | -2 | prompt | mean |  | 0.2500 |")
        );
        assert!(
            table[3].contains("| **LAPO** |") && table[3].contains("| — |"),
            "{md}"
        );
        assert!(table[3].contains("**without distractors**"));

        let dir = std::env::temp_dir().join(format!("sweep-outputs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        write_outputs(&dir, &rows, &tasks, &[]).unwrap();
        assert_eq!(
            std::fs::read_to_string(dir.join("sweep.csv")).unwrap(),
            text
        );
        for png in ["probe_by_model.png", "ranking.png"] {
            let bytes = std::fs::read(dir.join(png)).unwrap();
            image::load_from_memory_with_format(&bytes, image::ImageFormat::Png).unwrap();
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
