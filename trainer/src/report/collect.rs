//! Finding run folders and reading their results for the report: the
//! method's name from `lam_summary.json`'s `method`, else the saved
//! config's ([`crate::config::Method::name`]),
//! the seed from `general.seed`, the task from `lam_summary.json`'s `task`,
//! else the deepest component of the folder's path that names an MT10 task
//! (longest name first, so `runs/door-open/s0` gives `door-open`), else the
//! folder's name. A run needs `lam_summary.json` (with `metrics.jsonl`) or
//! `eval.json`; in `eval.json` a missing `method`, `task` or `seed` is the
//! run's. A run folder with neither has not finished: it is listed as
//! unfinished and left out, so a report can be made while runs go on.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use promptlam_env::tasks::Task;
use serde::Serialize;

use super::ReportError;
use crate::run_folder::{self, Curves, RunFolder};

/// One policy evaluation: success rate over episodes of one task.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalResult {
    pub method: String,
    pub task: String,
    pub seed: u64,
    pub num_labeled_trajectories: usize,
    pub success_rate: f64,
}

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

    pub(crate) fn final_probe_mse(&self) -> Option<f64> {
        self.lam.as_ref().and_then(|l| l.final_probe_mse)
    }

    pub(crate) fn final_fdm_loss(&self) -> Option<f64> {
        self.lam.as_ref().and_then(|l| l.final_fdm_loss)
    }
}

/// A run folder that has not finished: no `lam_summary.json` and no
/// `eval.json` yet.
#[derive(Debug, Clone, PartialEq)]
pub struct Unfinished {
    pub dir: PathBuf,
    /// Why it counts as unfinished, for the report and the terminal.
    pub why: &'static str,
}

/// What [`collect_runs`] found: the finished runs, and the unfinished ones
/// the report leaves out (and lists).
#[derive(Debug, Clone, PartialEq)]
pub struct Collected {
    pub runs: Vec<RunResult>,
    pub unfinished: Vec<Unfinished>,
}

/// Why a run folder without results is unfinished.
const UNFINISHED: &str =
    "lam_summary.json and eval.json are missing: the run has not finished (or never started)";

/// Finds every run folder in or under `roots` (a root may be a run folder
/// itself) and reads its results, ordered by folder. Unfinished folders are
/// set apart; with none finished, that is an error naming them.
pub fn collect_runs(roots: &[PathBuf]) -> Result<Collected, ReportError> {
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
    let mut runs = Vec::new();
    let mut unfinished = Vec::new();
    for dir in &dirs {
        match read_run(dir)? {
            Some(run) => runs.push(run),
            None => unfinished.push(Unfinished {
                dir: dir.clone(),
                why: UNFINISHED,
            }),
        }
    }
    if runs.is_empty() {
        return Err(ReportError::NoFinishedRuns { unfinished });
    }
    check_unique(&runs)?;
    Ok(Collected { runs, unfinished })
}

/// How deep below a root run folders are looked for.
const MAX_DEPTH: usize = 8;

fn find_run_dirs(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<(), ReportError> {
    if RunFolder::is_run(dir) {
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

/// The results of the run in `dir`; `None` when it has none yet.
fn read_run(dir: &Path) -> Result<Option<RunResult>, ReportError> {
    let folder = RunFolder::open(dir)?;
    let summary = folder.lam_summary()?;
    let mut method = match summary.as_ref().and_then(|s| s.method.as_ref()) {
        Some(method) => method.name(),
        None => config_method(&folder.config)?,
    };
    let mut task = None;
    let finite = |v: f64| Some(v).filter(|v| v.is_finite());
    let evals = folder.evals()?;
    let lam = match summary {
        Some(summary) => {
            task = summary.task;
            if summary.distractors_enabled == Some(false) {
                // Trained on a dataset without distractors: its own row.
                method.push_str(" (no distractors)");
            }
            let curves = folder.curves()?.ok_or_else(|| ReportError::Missing {
                path: folder.path(run_folder::METRICS),
                why: "lam_summary.json is there, so training must have logged metrics",
            })?;
            Some(LamResult {
                steps: Some(summary.steps as u64),
                final_probe_mse: finite(summary.final_probe_mse),
                final_fdm_loss: finite(summary.final_fdm_loss),
                curves,
            })
        }
        None if evals.is_some() => None,
        None => return Ok(None),
    };
    let task = task.unwrap_or_else(|| task_from_path(dir));
    let seed = folder.config.general.seed;
    let evals = evals
        .unwrap_or_default()
        .into_iter()
        .map(|e| EvalResult {
            method: e.method.unwrap_or_else(|| method.clone()),
            task: e.task.unwrap_or_else(|| task.clone()),
            seed: e.seed.unwrap_or(seed),
            num_labeled_trajectories: e.num_labeled_trajectories,
            success_rate: e.success_rate,
        })
        .collect();
    Ok(Some(RunResult {
        dir: dir.to_path_buf(),
        method,
        task,
        seed,
        lam,
        evals,
    }))
}

/// The name of the method a saved config trains (for runs whose summary
/// predates the recorded method, or that have none yet).
fn config_method(config: &crate::config::Config) -> Result<String, ReportError> {
    Ok(config
        .method()
        .map_err(run_folder::FolderError::from)?
        .name())
}

/// The method and seed of a saved config (absent keys take the config's
/// defaults: ResNet, next frame, seed 0).
#[cfg(test)]
fn read_config(path: &Path) -> Result<(String, u64), ReportError> {
    let config = crate::config::Config::load(path).map_err(run_folder::FolderError::from)?;
    Ok((config_method(&config)?, config.general.seed))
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

#[cfg(test)]
mod tests {
    use super::super::fixtures::*;
    use super::*;

    #[test]
    fn method_names_follow_the_config() {
        use crate::config::{Config, FdmTarget::*, LamArchitecture::*};
        let name = |architecture, target: crate::config::FdmTarget| {
            let mut config = Config::default();
            config.lam.architecture = architecture;
            config.lam.target = target;
            config.lam.instruction = Some("t5".into());
            config.method().unwrap().name()
        };
        assert_eq!(name(Resnet, Next), "LAPO");
        assert_eq!(name(Resnet, Twin), "LAPO-Twin");
        assert_eq!(name(Resnet, Embedding("siglip".into())), "LAPO+VLM(siglip)");
        assert_eq!(name(Trans, Next), "LAPO-Trans");
        assert_eq!(name(Trans, Twin), "LAPO-Trans-Twin");
        assert_eq!(
            name(Trans, Embedding("clip".into())),
            "LAPO-Trans+VLM(clip)"
        );
        assert_eq!(name(Univla, Embedding("dinov2".into())), "UniVLA");
        let otter = "clip__instruction__layer-1-otter-mean-224x224__0123456789";
        for architecture in [Resnet, Trans] {
            assert_eq!(name(architecture, Embedding(otter.into())), "OTTER");
        }
        let prompted = otter.replace("-otter-", "-prompt-");
        assert_eq!(
            name(Resnet, Embedding(prompted.clone())),
            format!("LAPO+VLM({prompted})")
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
    fn the_summary_s_recorded_method_names_the_run() {
        let tmp = TempDir::new("recorded-method");
        let metrics = metrics(1..3, |_| 0.5);
        // A summary written before the method was recorded: the config names it.
        let old = tmp.0.join("old");
        fake_run(
            &old,
            "target = \"twin\"",
            0,
            r#"{"steps":2,"final_fdm_loss":1.0,"final_probe_mse":0.5}"#,
            &metrics,
        );
        // A summary that records the method wins over the config.
        let recorded = tmp.0.join("recorded");
        let summary = r#"{"method":{"kind":"otter","backbone":"resnet","features":"k"},"steps":2,"final_fdm_loss":1.0,"final_probe_mse":0.5}"#;
        fake_run(&recorded, "target = \"embedding:k\"", 1, summary, &metrics);
        let runs = collect_runs(std::slice::from_ref(&tmp.0)).unwrap().runs;
        let names: Vec<&str> = runs.iter().map(|r| r.method.as_str()).collect();
        assert_eq!(names, ["LAPO-Twin", "OTTER"]);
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
        let curves = run_folder::read_curves(&path).unwrap();
        assert_eq!(curves["lam"]["probe_mse"], vec![(1, 3.0), (2, 1.5)]);
        // The repeated step's null replaced its earlier value.
        assert_eq!(curves["lam"]["fdm_loss"], vec![(1, 9.0)]);
        assert!(!curves["lam"].contains_key("note"));
        assert_eq!(curves["bc"]["loss"], vec![(1, 0.5)]);

        write(
            &path,
            "{\"stage\":\"lam\",\"step\":1,\"probe_mse\":1}\n{\"stage\":\"lam\",\"st\n{\"stage\":\"lam\",\"step\":3}\n",
        );
        let err = run_folder::read_curves(&path).unwrap_err().to_string();
        assert!(err.contains("metrics.jsonl:2"), "{err}");
        write(&path, "{\"stage\":\"lam\",\"probe_mse\":1}\n");
        let err = run_folder::read_curves(&path).unwrap_err().to_string();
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
        assert_eq!(read_run(&dir).unwrap().unwrap().task, "push");
        write(
            &dir.join("lam_summary.json"),
            r#"{"steps": 2, "final_fdm_loss": 1.0, "final_probe_mse": 0.5}"#,
        );
        assert_eq!(read_run(&dir).unwrap().unwrap().task, "reach");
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
        assert!(read_run(&dir).unwrap().is_some());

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
        // Only an unfinished run: nothing to report, and it is named.
        let err = collect_runs(std::slice::from_ref(&tmp.0))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("no finished runs")
                && err.contains("push-s0")
                && err.contains("lam_summary.json"),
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
        let runs = collect_runs(std::slice::from_ref(&tmp.0)).unwrap().runs;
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
                .runs
                .len(),
            1
        );
    }

    /// A run still training (config.toml only) does not stop the report of
    /// the finished ones; it is listed as unfinished.
    #[test]
    fn unfinished_runs_are_set_apart_not_fatal() {
        let tmp = TempDir::new("unfinished");
        let summary = r#"{"steps": 2, "final_fdm_loss": 1.0, "final_probe_mse": 0.5}"#;
        fake_run(
            &tmp.0.join("reach-s0"),
            "",
            0,
            summary,
            &metrics(1..=2, |_| 1.0),
        );
        let running = tmp.0.join("reach-s1");
        write(&running.join("config.toml"), "[general]\nseed = 1\n");
        let collected = collect_runs(std::slice::from_ref(&tmp.0)).unwrap();
        assert_eq!(collected.runs.len(), 1);
        assert_eq!(collected.runs[0].seed, 0);
        assert_eq!(
            collected.unfinished,
            vec![Unfinished {
                dir: running,
                why: UNFINISHED
            }]
        );
    }
}
