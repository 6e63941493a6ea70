//! `trainer latent-size`: the paper's latent action dimension experiment
//! ("Varying the latent action information bottleneck", Fig. 12): for each
//! `lam.latent_action_dim` value, LAPO on the datasets with distractors,
//! LAPO on the same tasks without them, and LAPO+VLM (an embedding target)
//! go through the whole pipeline (LAM, latent BC, decoders, evaluation) per
//! task and seed; the success rates are aggregated as IQM and mean with 95%
//! stratified-bootstrap intervals over tasks × seeds.
//!
//! Runs live in `OUT/runs/<method>/<task>/dim<D>/seed<S>/`; a run whose
//! `eval.json` exists is done and skipped, a partial one resumes from its
//! checkpoints, so the command can be restarted. Writes `latent_size.csv`,
//! `latent_size.md` and `success_rate_by_latent_dim.png` into `OUT`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::plan::{match_tasks, preset_with};
use super::{SweepError, csv_field};
use crate::config::{FdmTarget, Preset};
use crate::io::write_atomic;
use crate::pipeline::{EncodeSetup, RunOptions, Stages};
use crate::report::aggregate::{Row, Score, group};
use crate::report::plots::{self, Series, Text};
use crate::report::stats::{Bootstrap, Estimate};
use crate::report::{cell, num};
use crate::run_folder::RunFolder;
use crate::stages::StageProgress;

/// The paper's values of `latent_action_dim` in Fig. 12.
pub const PAPER_LATENT_ACTION_DIMS: [i64; 4] = [16, 32, 64, 128];

/// The table's and the plot's files, in `OUT`.
pub const CSV_FILE: &str = "latent_size.csv";
pub const MARKDOWN_FILE: &str = "latent_size.md";
pub const PLOT_FILE: &str = "success_rate_by_latent_dim.png";

/// The methods of Fig. 12, in the table's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Method {
    /// LAPO (next-frame target) on the datasets with distractors.
    Lapo,
    /// LAPO on the same tasks collected without distractors.
    LapoClean,
    /// LAPO with a VLM embedding target, on the datasets with distractors.
    LapoVlm,
}

impl Method {
    pub const ALL: [Method; 3] = [Method::Lapo, Method::LapoClean, Method::LapoVlm];

    pub fn label(self) -> &'static str {
        match self {
            Method::Lapo => "LAPO",
            Method::LapoClean => "LAPO w/o distractors",
            Method::LapoVlm => "LAPO+VLM",
        }
    }

    /// Its folder under `OUT/runs`.
    pub fn slug(self) -> &'static str {
        match self {
            Method::Lapo => "lapo",
            Method::LapoClean => "lapo-clean",
            Method::LapoVlm => "lapo-vlm",
        }
    }
}

/// `trainer latent-size`'s options.
#[derive(Debug, Clone)]
pub struct LatentSizeOptions {
    /// A task's dataset with distractors, one per task.
    pub datasets: Vec<PathBuf>,
    /// The same tasks without distractors (matched by task); without them
    /// "LAPO w/o distractors" is left out.
    pub clean_datasets: Vec<PathBuf>,
    pub out: PathBuf,
    pub latent_action_dims: Vec<i64>,
    /// `general.seed` of each run.
    pub seeds: Vec<u64>,
    /// LAPO+VLM's `lam.target` (`embedding:KEY`, or `embedding:auto` with
    /// a server in `encode`); `None` leaves LAPO+VLM out.
    pub vlm_target: Option<FdmTarget>,
    /// Encodes a dataset first when the VLM target's vectors are missing.
    pub encode: EncodeSetup,
    /// `--set` keys for every run (LAPO: lapo-resnet, LAPO+VLM: lapo-vlm).
    pub overrides: Vec<String>,
    pub device: tch::Device,
    pub checkpoint_every: usize,
    pub limit_trajectories: Option<usize>,
    /// A fresh progress reporter per stage.
    pub progress: fn() -> Box<dyn StageProgress>,
}

/// What [`latent_size`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Tally {
    pub runs: usize,
    pub trained: usize,
    /// Finished before.
    pub skipped: usize,
}

/// One finished run's success rates.
#[derive(Debug, Clone, PartialEq)]
pub struct RunScores {
    pub method: Method,
    pub latent_action_dim: i64,
    pub task: String,
    /// (labelled trajectories, success rate)
    pub success: Vec<(usize, f64)>,
}

/// One line of the table: a method at one dimension and labelled count.
#[derive(Debug, Clone, PartialEq)]
pub struct TableRow {
    pub method: Method,
    pub latent_action_dim: i64,
    pub row: Row,
}

/// Runs every method × dimension × task × seed (skipping finished runs),
/// then writes the table and the plot into `options.out`.
pub fn latent_size(options: &LatentSizeOptions) -> Result<Tally, SweepError> {
    if options.latent_action_dims.is_empty() || options.latent_action_dims.iter().any(|&d| d < 1) {
        return Err(SweepError::Options(format!(
            "--latent-action-dim {:?}: expected positive dimensions",
            options.latent_action_dims
        )));
    }
    if options.seeds.is_empty() {
        return Err(SweepError::Options("--seeds is empty".into()));
    }
    let tasks = match_tasks(&options.datasets, &options.clean_datasets)?;
    let mut tally = Tally::default();
    let mut scores = Vec::new();
    for (task, dataset, clean) in &tasks {
        for method in Method::ALL {
            let (preset, data) = match method {
                Method::Lapo => (Preset::LapoResnet, Some(dataset)),
                Method::LapoClean => (Preset::LapoResnet, clean.as_ref()),
                Method::LapoVlm => (
                    Preset::LapoVlm,
                    options.vlm_target.as_ref().map(|_| dataset),
                ),
            };
            let Some(data) = data else { continue };
            let mut base = preset_with(preset, &options.overrides)?;
            base.lam.target = match (method, &options.vlm_target) {
                (Method::LapoVlm, Some(target)) => target.clone(),
                _ => FdmTarget::Next,
            };
            options.encode.resolve_target(data, &mut base)?;
            for &dim in &options.latent_action_dims {
                for &seed in &options.seeds {
                    let mut config = base.clone();
                    config.lam.latent_action_dim = dim;
                    config.general.seed = seed;
                    let run_dir = options
                        .out
                        .join("runs")
                        .join(method.slug())
                        .join(task)
                        .join(format!("dim{dim}"))
                        .join(format!("seed{seed}"));
                    let stages = Stages::open(
                        RunOptions {
                            dataset: data.clone(),
                            run_dir: run_dir.clone(),
                            device: options.device,
                            resume: true,
                            checkpoint_every: options.checkpoint_every,
                            max_steps: None,
                            limit_trajectories: options.limit_trajectories,
                        },
                        config,
                        options.progress,
                    )?;
                    tally.runs += 1;
                    let success = match RunFolder::open(&run_dir)?.evals()? {
                        Some(entries) => {
                            tally.skipped += 1;
                            entries
                                .iter()
                                .map(|e| (e.num_labeled_trajectories, e.success_rate))
                                .collect()
                        }
                        None => {
                            tally.trained += 1;
                            let results = stages.train_and_eval(&mut |_| {})?;
                            results
                                .iter()
                                .map(|e| (e.num_labeled_trajectories, e.success_rate))
                                .collect()
                        }
                    };
                    tracing::info!(method = method.label(), task = %task, dim, seed, ?success, "run done");
                    scores.push(RunScores {
                        method,
                        latent_action_dim: dim,
                        task: task.clone(),
                        success,
                    });
                }
            }
        }
    }
    let rows = table(&scores, &Bootstrap::default());
    write_outputs(&options.out, &rows, options.seeds.len(), tasks.len())?;
    Ok(tally)
}

/// The table's rows by method, dimension and labelled count: each run's
/// success rates stratified by task.
pub fn table(scores: &[RunScores], bootstrap: &Bootstrap) -> Vec<TableRow> {
    let mut keys: Vec<(Method, i64)> = scores
        .iter()
        .map(|s| (s.method, s.latent_action_dim))
        .collect();
    keys.sort_unstable();
    keys.dedup();
    keys.into_iter()
        .flat_map(|(method, dim)| {
            let runs = scores
                .iter()
                .filter(move |s| s.method == method && s.latent_action_dim == dim);
            let rows = group(
                runs.flat_map(|s| {
                    s.success.iter().map(move |&(n, rate)| Score {
                        method: method.label().to_string(),
                        num_labeled_trajectories: Some(n),
                        task: s.task.clone(),
                        value: Some(rate),
                    })
                }),
                bootstrap,
            );
            rows.into_iter().map(move |row| TableRow {
                method,
                latent_action_dim: dim,
                row,
            })
        })
        .collect()
}

/// The table as CSV: full-precision numbers, empty for missing.
pub fn csv(rows: &[TableRow]) -> String {
    let mut out = String::from(
        "method,latent_action_dim,num_labeled_trajectories,runs,tasks,diverged,\
         iqm,iqm_low,iqm_high,mean,mean_low,mean_high\n",
    );
    let estimate = |e: Option<Estimate>| match e {
        Some(e) => format!("{},{},{}", e.point, e.lower, e.upper),
        None => ",,".to_string(),
    };
    for r in rows {
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{}",
            csv_field(r.method.label()),
            r.latent_action_dim,
            r.row
                .num_labeled_trajectories
                .map(|n| n.to_string())
                .unwrap_or_default(),
            r.row.runs,
            r.row.tasks,
            r.row.missing,
            estimate(r.row.iqm),
            estimate(r.row.mean),
        );
    }
    out
}

/// The table as Markdown.
pub fn markdown(rows: &[TableRow], seeds: usize, tasks: usize) -> String {
    let mut out = String::from("# Success rate by latent action dimension (Fig. 12)\n\n");
    let _ = writeln!(
        out,
        "{tasks} task(s) × {seeds} seed(s) per cell; IQM and mean over tasks × seeds with \
         95% stratified-bootstrap CIs.\n"
    );
    out.push_str(
        "| method | latent_action_dim | labelled trajectories | runs | IQM [95% CI] | mean [95% CI] |\n\
         |---|---:|---:|---:|---|---|\n",
    );
    let estimate = |e: Option<Estimate>| match e {
        Some(e) => format!("{} [{}, {}]", num(e.point), num(e.lower), num(e.upper)),
        None => "—".to_string(),
    };
    for r in rows {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} |",
            cell(r.method.label()),
            r.latent_action_dim,
            r.row
                .num_labeled_trajectories
                .map_or("—".to_string(), |n| n.to_string()),
            r.row.runs,
            estimate(r.row.iqm),
            estimate(r.row.mean),
        );
    }
    out
}

/// Writes the CSV, the Markdown and the plot (IQM success rate against
/// `latent_action_dim`, one line per method, at the largest labelled
/// count) into `dir`, each atomically.
pub fn write_outputs(
    dir: &Path,
    rows: &[TableRow],
    seeds: usize,
    tasks: usize,
) -> Result<(), SweepError> {
    write_atomic(&dir.join(CSV_FILE), csv(rows).as_bytes())?;
    write_atomic(
        &dir.join(MARKDOWN_FILE),
        markdown(rows, seeds, tasks).as_bytes(),
    )?;
    let labelled = rows
        .iter()
        .filter_map(|r| r.row.num_labeled_trajectories)
        .max();
    let series: Vec<Series> = Method::ALL
        .iter()
        .enumerate()
        .map(|(colour, &method)| Series {
            label: method.label().to_string(),
            colour,
            points: rows
                .iter()
                .filter(|r| r.method == method && r.row.num_labeled_trajectories == labelled)
                .filter_map(|r| Some((usize::try_from(r.latent_action_dim).ok()?, r.row.iqm?)))
                .collect(),
        })
        .filter(|s| !s.points.is_empty())
        .collect();
    let title = match labelled {
        Some(n) => format!("Success rate ({n} labelled trajectories): IQM with 95% CI"),
        None => "Success rate: IQM with 95% CI".to_string(),
    };
    plots::by_count(
        &dir.join(PLOT_FILE),
        Text::from_system(),
        &title,
        ("latent_action_dim", "success rate"),
        &series,
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scores(method: Method, dim: i64, task: &str, rates: &[(usize, f64)]) -> RunScores {
        RunScores {
            method,
            latent_action_dim: dim,
            task: task.into(),
            success: rates.to_vec(),
        }
    }

    #[test]
    fn a_row_per_method_dimension_and_count_with_csv_markdown_and_plot() {
        let bootstrap = Bootstrap {
            reps: 200,
            ..Bootstrap::default()
        };
        let runs = vec![
            scores(Method::LapoVlm, 16, "reach", &[(16, 0.5), (2, 0.25)]),
            scores(Method::Lapo, 32, "reach", &[(16, 0.25), (2, 0.0)]),
            scores(Method::Lapo, 16, "reach", &[(16, 0.125), (2, 0.0)]),
            scores(Method::Lapo, 16, "push", &[(16, 0.375), (2, 0.0)]),
        ];
        let rows = table(&runs, &bootstrap);
        let keys: Vec<(Method, i64, Option<usize>, usize)> = rows
            .iter()
            .map(|r| {
                (
                    r.method,
                    r.latent_action_dim,
                    r.row.num_labeled_trajectories,
                    r.row.tasks,
                )
            })
            .collect();
        assert_eq!(
            keys,
            [
                (Method::Lapo, 16, Some(2), 2),
                (Method::Lapo, 16, Some(16), 2),
                (Method::Lapo, 32, Some(2), 1),
                (Method::Lapo, 32, Some(16), 1),
                (Method::LapoVlm, 16, Some(2), 1),
                (Method::LapoVlm, 16, Some(16), 1),
            ]
        );
        // Two tasks of one run each: the IQM is their mean.
        assert_eq!(rows[1].row.iqm.map(|e| e.point), Some(0.25));

        let text = csv(&rows);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 7);
        assert!(lines[2].starts_with("LAPO,16,16,2,2,0,0.25,"), "{text}");
        assert!(lines[6].starts_with("LAPO+VLM,16,16,1,1,0,0.5,0.5,0.5,"));
        let md = markdown(&rows, 1, 2);
        let table: Vec<&str> = md.lines().filter(|l| l.starts_with('|')).collect();
        assert_eq!(table.len(), 8, "{md}");
        assert!(
            table[3].starts_with("| LAPO | 16 | 16 | 2 | 0.2500 ["),
            "{md}"
        );

        let dir = std::env::temp_dir().join(format!("latent-size-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        write_outputs(&dir, &rows, 1, 2).unwrap();
        assert_eq!(std::fs::read_to_string(dir.join(CSV_FILE)).unwrap(), text);
        let bytes = std::fs::read(dir.join(PLOT_FILE)).unwrap();
        image::load_from_memory_with_format(&bytes, image::ImageFormat::Png).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
