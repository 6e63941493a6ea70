//! The results report: collects finished run folders and writes
//! `report.md`, `report.json` and PNG plots, aggregated as in the paper
//! (rliable's IQM and mean with 95% stratified-bootstrap intervals over
//! tasks × seeds; see [`stats`]).
//!
//! By role: [`collect`] finds run folders and reads them (through
//! [`crate::run_folder`], the stages' own types), [`aggregate`] groups
//! scores into rows, `markdown` writes the text, [`plots`] the PNGs; this
//! module ties them into [`write_report`].

pub mod aggregate;
pub mod collect;
#[cfg(test)]
mod fixtures;
mod markdown;
pub mod plots;
pub mod stats;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::TrainerError;
use crate::io::write_atomic;
pub use crate::run_folder::Curves;
use crate::run_folder::FolderError;
pub use aggregate::{Row, Table};
use aggregate::{Score, group, probe_curves};
pub use collect::{Collected, EvalResult, LamResult, RunResult, Unfinished, collect_runs};
use markdown::markdown;
pub(crate) use markdown::{cell, num};
use stats::Bootstrap;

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

    #[error(transparent)]
    Folder(#[from] FolderError),

    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },

    #[error("{key} appears twice, in {first} and in {second}")]
    Duplicate {
        key: String,
        first: PathBuf,
        second: PathBuf,
    },

    #[error("no run folders (folders with a config.toml) under {}", list_paths(.roots))]
    NoRuns { roots: Vec<PathBuf> },

    #[error("no finished runs to report; unfinished: {}", list_unfinished(.unfinished))]
    NoFinishedRuns { unfinished: Vec<Unfinished> },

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

fn list_unfinished(unfinished: &[Unfinished]) -> String {
    let names: Vec<String> = unfinished
        .iter()
        .map(|u| format!("{} ({})", u.dir.display(), u.why))
        .collect();
    names.join(", ")
}

fn list_paths(paths: &[PathBuf]) -> String {
    let names: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
    names.join(", ")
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

/// A run folder left out of the report because it has not finished.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UnfinishedRow {
    /// Relative to the report's folder, as [`RunRow::dir`].
    pub dir: PathBuf,
    pub why: String,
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
    /// Run folders left out: not finished yet.
    pub unfinished: Vec<UnfinishedRow>,
    pub evals: Vec<EvalResult>,
}

/// Writes `report.md`, `report.json` and the plots of the finished runs
/// into `out_dir` (the unfinished ones listed), with rliable's 50 000
/// bootstrap replicates and seed 0.
pub fn write_report(collected: &Collected, out_dir: &Path) -> Result<Summary, ReportError> {
    write_report_with(
        &collected.runs,
        &collected.unfinished,
        out_dir,
        &Bootstrap::default(),
    )
}

/// [`write_report`] with the given bootstrap.
pub fn write_report_with(
    runs: &[RunResult],
    unfinished: &[Unfinished],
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
            ("labelled trajectories", "success rate"),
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
        unfinished: unfinished
            .iter()
            .map(|u| UnfinishedRow {
                dir: relative_to(&u.dir, out_dir),
                why: u.why.to_string(),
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

#[cfg(test)]
mod tests {
    use super::fixtures::*;
    use super::*;
    use serde_json::Value;
    use stats::Estimate;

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

        write(
            &runs_dir.join("reach-s9/config.toml"),
            "[general]\nseed = 9\n",
        );
        let collected = collect_runs(std::slice::from_ref(&runs_dir)).unwrap();
        let runs = &collected.runs;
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
        let summary = write_report_with(runs, &collected.unfinished, &out, &boot).unwrap();
        assert_eq!(
            summary.unfinished,
            vec![UnfinishedRow {
                dir: PathBuf::from("../runs/reach-s9"),
                why: collected.unfinished[0].why.to_string(),
            }]
        );
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        assert!(
            md.contains("## Unfinished runs (left out)") && md.contains("../runs/reach-s9"),
            "{md}"
        );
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
            &[],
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
}
