//! `trainer sweep compare`: the paper's cross-model tables and figures from
//! several sweep folders, one per model, made anywhere (a cluster, this
//! machine in turn with `sweep models`). Each folder's plan says which
//! model it swept ([`super::model::ModelRecord`]); its finished runs are
//! read as `sweep collect` reads them, unfinished ones are empty cells.
//!
//! Refused, because the table would mislead: two folders of the same model
//! (name and revision), folders planned with different LAM settings, and
//! folders with different task sets. Tasks differ in difficulty (each
//! task's probe MSE is on the scale of its own action variance), so an
//! aggregate over different task sets would rank models partly by their
//! tasks; `--common-tasks` compares on the tasks every folder has, and the
//! output says which were left out.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use super::cross_model::{self, Entry};
use super::model::{ModelKind, short_name};
use super::{Row, RowKind, SweepError, collect, compare_text, rank};
use crate::config::FdmTarget;
use crate::io::write_atomic;
use crate::report::plots::{self, Group, Point, Ranked, Text};
use crate::report::stats::Bootstrap;

/// `trainer sweep compare`'s options.
#[derive(Debug, Clone)]
pub struct CompareOptions {
    /// The sweep folders (each holding a plan), one per model.
    pub sweeps: Vec<PathBuf>,
    /// Where the tables and figures go.
    pub out: PathBuf,
    /// Compare on the tasks every sweep has instead of refusing sweeps
    /// with different tasks.
    pub common_tasks: bool,
    pub bootstrap: Bootstrap,
}

/// What `compare` read and wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Compared {
    /// The models, best first (by the IQM of their per-task bests).
    pub models: Vec<String>,
    pub tasks: Vec<String>,
    pub runs: usize,
    pub finished: usize,
    pub missing: usize,
    pub notes: Vec<String>,
    /// File names written into the output folder.
    pub files: Vec<String>,
}

/// One sweep folder, read.
struct Sweep {
    dir: PathBuf,
    name: String,
    revision: Option<String>,
    label: String,
    kind: Option<ModelKind>,
    random_weights: bool,
    tasks: Vec<String>,
    rows: Vec<Row>,
    found: collect::Collected,
    /// The LAPO+VLM runs' settings with the target left out (it names the
    /// model's embeddings), flattened to `section.key` -> value.
    settings: BTreeMap<String, String>,
}

fn read_sweep(dir: &Path) -> Result<Sweep, SweepError> {
    let (plan, rows, found) = collect::read_rows(dir)?;
    let header = &plan.header;
    let (revision, label, kind) = match &header.served {
        Some(m) => (m.revision.clone(), m.label.clone(), Some(m.kind)),
        None => (None, short_name(&header.model), None),
    };
    let settings = plan
        .runs
        .iter()
        .find(|r| r.encode.is_some() && matches!(header.rows[r.row], RowKind::Combination { .. }))
        .map(|r| {
            let mut config = r.config.clone();
            config.lam.target = FdmTarget::Next;
            let mut flat = BTreeMap::new();
            flatten(
                "",
                &serde_json::to_value(&config).unwrap_or_default(),
                &mut flat,
            );
            flat.insert(
                "limit_trajectories".into(),
                r.limit_trajectories.to_string(),
            );
            flat
        })
        .unwrap_or_default();
    Ok(Sweep {
        dir: dir.to_path_buf(),
        name: header.model.clone(),
        revision,
        label,
        kind,
        random_weights: header.random_weights,
        tasks: header.tasks.clone(),
        rows,
        found,
        settings,
    })
}

/// `value`'s leaves as `a.b.c` -> JSON text.
fn flatten(prefix: &str, value: &serde_json::Value, out: &mut BTreeMap<String, String>) {
    match value {
        serde_json::Value::Object(map) => {
            for (k, v) in map {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        leaf => {
            out.insert(prefix.to_string(), leaf.to_string());
        }
    }
}

/// Refuses two folders of one model, and different LAM settings.
fn check_models(sweeps: &[Sweep]) -> Result<(), SweepError> {
    for (i, a) in sweeps.iter().enumerate() {
        for b in &sweeps[i + 1..] {
            if a.name == b.name && a.revision == b.revision {
                return Err(SweepError::Options(format!(
                    "{} and {} are sweeps of the same model `{}` (revision {}): give one folder \
                     per model (`sweep run` can finish one folder's runs from several machines)",
                    a.dir.display(),
                    b.dir.display(),
                    a.name,
                    a.revision.as_deref().unwrap_or("none")
                )));
            }
        }
    }
    let Some(first) = sweeps.iter().find(|s| !s.settings.is_empty()) else {
        return Ok(());
    };
    for other in sweeps.iter().filter(|s| !s.settings.is_empty()) {
        let keys: BTreeSet<&String> = first.settings.keys().chain(other.settings.keys()).collect();
        let differ: Vec<String> = keys
            .into_iter()
            .filter(|k| first.settings.get(*k) != other.settings.get(*k))
            .take(6)
            .map(|k| {
                let v = |s: &Sweep| s.settings.get(k).cloned().unwrap_or_else(|| "—".into());
                format!("{k}: {} vs {}", v(first), v(other))
            })
            .collect();
        if !differ.is_empty() {
            return Err(SweepError::Options(format!(
                "{} and {} trained their LAPO+VLM runs with different settings ({}): \
                 plan every model's sweep with the same --preset, --set and --limit-trajectories",
                first.dir.display(),
                other.dir.display(),
                differ.join("; ")
            )));
        }
    }
    Ok(())
}

/// The tasks to compare on (the first folder's order), and a note when
/// some were left out; refuses different task sets unless `common`.
fn choose_tasks(
    sweeps: &[Sweep],
    common: bool,
) -> Result<(Vec<String>, Option<String>), SweepError> {
    let all: BTreeSet<&String> = sweeps.iter().flat_map(|s| &s.tasks).collect();
    let lacking: Vec<String> = sweeps
        .iter()
        .filter_map(|s| {
            let missing: Vec<&str> = all
                .iter()
                .filter(|t| !s.tasks.contains(t))
                .map(|t| t.as_str())
                .collect();
            (!missing.is_empty()).then(|| {
                format!(
                    "{} ({}) lacks {}",
                    s.dir.display(),
                    s.label,
                    missing.join(", ")
                )
            })
        })
        .collect();
    let first = sweeps.first().map(|s| s.tasks.clone()).unwrap_or_default();
    if lacking.is_empty() {
        return Ok((first, None));
    }
    if !common {
        return Err(SweepError::Options(format!(
            "the sweeps hold different tasks: {}. Sweep the missing tasks, or compare on the \
             tasks every sweep has with --common-tasks",
            lacking.join("; ")
        )));
    }
    let tasks: Vec<String> = first
        .into_iter()
        .filter(|t| sweeps.iter().all(|s| s.tasks.contains(t)))
        .collect();
    if tasks.is_empty() {
        return Err(SweepError::Options(format!(
            "the sweeps have no task in common: {}",
            lacking.join("; ")
        )));
    }
    let note = format!(
        "Compared on the {} task(s) every sweep has ({}); left out: {}.",
        tasks.len(),
        tasks.join(", "),
        lacking.join("; ")
    );
    Ok((tasks, Some(note)))
}

/// The LAPO references of every sweep pooled into one row each (per task
/// the mean of the sweeps' finite values; NaN when all diverged): they
/// do not depend on the model.
fn pooled_references(sweeps: &[Sweep]) -> Vec<Entry> {
    [true, false]
        .into_iter()
        .filter_map(|distractors| {
            let mut by_task: BTreeMap<String, Vec<f64>> = BTreeMap::new();
            for row in sweeps.iter().flat_map(|s| &s.rows) {
                if row.kind == (RowKind::Reference { distractors }) {
                    for (task, v) in &row.probe {
                        by_task.entry(task.clone()).or_default().push(*v);
                    }
                }
            }
            if by_task.is_empty() {
                return None;
            }
            let row = Row {
                kind: RowKind::Reference { distractors },
                probe: by_task
                    .into_iter()
                    .map(|(task, values)| {
                        let finite: Vec<f64> =
                            values.into_iter().filter(|v| v.is_finite()).collect();
                        (
                            task,
                            crate::report::stats::mean(&finite).unwrap_or(f64::NAN),
                        )
                    })
                    .collect(),
            };
            Some(Entry {
                label: row.group(),
                kind: None,
                reference: true,
                random_weights: false,
                rows: vec![row],
            })
        })
        .collect()
}

/// Reads the sweeps in `options.sweeps` and writes the cross-model tables
/// and figures into `options.out`, every file atomically.
pub fn compare(options: &CompareOptions) -> Result<Compared, SweepError> {
    if options.sweeps.is_empty() {
        return Err(SweepError::Options("give at least one sweep folder".into()));
    }
    let mut sweeps: Vec<Sweep> = options
        .sweeps
        .iter()
        .map(|d| read_sweep(d))
        .collect::<Result<_, _>>()?;
    check_models(&sweeps)?;
    // Distinct models with one short name are told apart by their full names.
    let labels: Vec<String> = sweeps.iter().map(|s| s.label.clone()).collect();
    for s in &mut sweeps {
        if labels.iter().filter(|l| **l == s.label).count() > 1 {
            s.label = s.name.clone();
        }
    }
    let (tasks, task_note) = choose_tasks(&sweeps, options.common_tasks)?;
    for s in &mut sweeps {
        for row in &mut s.rows {
            row.probe.retain(|t, _| tasks.contains(t));
        }
    }

    let mut notes = Vec::new();
    let random: Vec<&str> = sweeps
        .iter()
        .filter(|s| s.random_weights)
        .map(|s| s.label.as_str())
        .collect();
    if !random.is_empty() {
        notes.push(format!(
            "**Random weights: {} — these numbers come from random weights and mean nothing.**",
            random.join(", ")
        ));
    }
    notes.extend(task_note);
    for s in &sweeps {
        if s.found.missing > 0 {
            notes.push(format!(
                "{}: {} of {} runs have not finished ({}); their cells are empty.",
                s.label,
                s.found.missing,
                s.found.runs,
                s.dir.display()
            ));
        }
        if s.kind.is_none() {
            notes.push(format!(
                "{}: planned before plans recorded the model's kind; it is listed as unknown.",
                s.label
            ));
        }
    }
    let references = pooled_references(&sweeps);
    if sweeps.len() > 1 && !references.is_empty() {
        notes.push(format!(
            "LAPO references: per task the mean of the {} sweeps' runs (they do not depend on the model).",
            sweeps.len()
        ));
    }

    let models: Vec<Entry> = sweeps
        .iter()
        .map(|s| Entry {
            label: s.label.clone(),
            kind: s.kind,
            reference: false,
            random_weights: s.random_weights,
            rows: s
                .rows
                .iter()
                .filter_map(|r| match &r.kind {
                    RowKind::Combination { combination, .. } => Some(Row {
                        kind: RowKind::Combination {
                            model: s.label.clone(),
                            combination: combination.clone(),
                        },
                        probe: r.probe.clone(),
                    }),
                    _ => None,
                })
                .collect(),
        })
        .collect();
    // Baselines (OTTER depends on its CLIP) stay per sweep.
    let baselines: Vec<Row> = sweeps
        .iter()
        .flat_map(|s| {
            s.rows.iter().filter_map(move |r| match &r.kind {
                RowKind::Baseline { name } => Some(Row {
                    kind: RowKind::Baseline {
                        name: format!("{name} ({})", s.label),
                    },
                    probe: r.probe.clone(),
                }),
                _ => None,
            })
        })
        .collect();

    let mut entries = models.clone();
    entries.extend(references.iter().cloned());
    let scores = cross_model::scores(&entries, &options.bootstrap);
    let model_scores: Vec<cross_model::Score> =
        scores.iter().filter(|s| !s.reference).cloned().collect();
    let pairs = cross_model::pairwise(&model_scores);
    let kinds = cross_model::kinds(&model_scores, &models, &options.bootstrap);
    let mut combinations: Vec<Row> = models.iter().flat_map(|e| e.rows.clone()).collect();
    combinations.extend(references.iter().flat_map(|e| e.rows.clone()));
    combinations.extend(baselines);
    rank(&mut combinations);
    let mut averaged = cross_model::by_combination(&models);
    averaged.extend(references.iter().flat_map(|e| e.rows.clone()));
    rank(&mut averaged);

    let out = &options.out;
    let tables = compare_text::Tables {
        tasks: &tasks,
        notes: &notes,
        bootstrap: &options.bootstrap,
        scores: &scores,
        pairs: &pairs,
        kinds: &kinds,
        combinations: &combinations,
        averaged: &averaged,
    };
    let mut files = Vec::new();
    for (name, text) in tables.files() {
        write_atomic(&out.join(&name), text.as_bytes())?;
        files.push(name);
    }
    files.extend(draw(
        out,
        &scores,
        &kinds_groups(&model_scores),
        &combinations,
    )?);

    let finished = sweeps.iter().map(|s| s.found.finished).sum();
    Ok(Compared {
        models: model_scores.iter().map(|s| s.label.clone()).collect(),
        tasks,
        runs: sweeps.iter().map(|s| s.found.runs).sum(),
        finished,
        missing: sweeps.iter().map(|s| s.found.missing).sum(),
        notes,
        files,
    })
}

/// Every finite value of each kind's models, one box per kind.
fn kinds_groups(scores: &[cross_model::Score]) -> Vec<Group> {
    let mut groups: BTreeMap<(bool, Option<ModelKind>), Vec<f64>> = BTreeMap::new();
    for s in scores {
        groups
            .entry((s.kind.is_none(), s.kind))
            .or_default()
            .extend(&s.values);
    }
    groups
        .into_iter()
        .enumerate()
        .map(|(colour, ((_, kind), values))| Group {
            label: kind.map_or("unknown", ModelKind::as_str).to_string(),
            colour,
            values,
        })
        .collect()
}

/// The figures: Fig. 3a (`probe_by_model.png`), Fig. 3b
/// (`best_by_model.png`), the kinds (`probe_by_kind.png`) and the
/// per-combination ranking (`ranking.png`).
fn draw(
    out: &Path,
    scores: &[cross_model::Score],
    kinds: &[Group],
    combinations: &[Row],
) -> Result<Vec<String>, SweepError> {
    let text = Text::from_system();
    let random = scores.iter().any(|s| s.random_weights);
    let title = |t: &str| {
        if random {
            format!("{t} — RANDOM WEIGHTS")
        } else {
            t.to_string()
        }
    };
    // Models keep one colour in every figure; references come after them.
    let colour_of: BTreeMap<&str, usize> = scores
        .iter()
        .enumerate()
        .map(|(i, s)| (s.label.as_str(), i))
        .collect();
    let colour = |label: &str| colour_of.get(label).copied().unwrap_or(0);
    let lines: Vec<Ranked> = scores
        .iter()
        .filter(|s| s.reference)
        .filter_map(|s| {
            let values: Vec<f64> = s.best.values().map(|b| b.value).collect();
            Some(Ranked {
                label: s.label.clone(),
                colour: colour(&s.label),
                value: crate::report::stats::mean(&values)?,
            })
        })
        .collect();
    let models = || scores.iter().filter(|s| !s.reference);
    let groups: Vec<Group> = models()
        .map(|s| Group {
            label: s.label.clone(),
            colour: colour(&s.label),
            values: s.values.clone(),
        })
        .collect();
    plots::distributions_with_lines(
        &out.join("probe_by_model.png"),
        text,
        &title("probe MSE per model over every combination and task"),
        "probe MSE",
        &groups,
        &lines,
    )?;
    let points: Vec<Point> = scores
        .iter()
        .filter_map(|s| {
            Some(Point {
                label: s.label.clone(),
                colour: colour(&s.label),
                estimate: s.iqm?,
            })
        })
        .collect();
    plots::estimates(
        &out.join("best_by_model.png"),
        text,
        &title("best combination per task: IQM over tasks, 95% CI"),
        "probe MSE",
        &points,
    )?;
    plots::distributions_with_lines(
        &out.join("probe_by_kind.png"),
        text,
        &title("probe MSE per kind of model"),
        "probe MSE",
        kinds,
        &lines,
    )?;
    let row_colour = |r: &Row| match &r.kind {
        RowKind::Combination { model, .. } => colour(model),
        _ => colour(&r.group()),
    };
    plots::ranking(
        &out.join("ranking.png"),
        text,
        &title("every model's combinations (mean over tasks)"),
        "probe MSE",
        &super::ranked(combinations, false, row_colour),
        &super::ranked(combinations, true, row_colour),
    )?;
    Ok([
        "probe_by_model.png",
        "best_by_model.png",
        "probe_by_kind.png",
        "ranking.png",
    ]
    .map(String::from)
    .to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::model::ModelRecord;
    use crate::sweep::plan::{self, SweepPlan};

    struct Tmp(PathBuf);

    impl Drop for Tmp {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn tmp(name: &str) -> Tmp {
        let dir = std::env::temp_dir().join(format!("sweep-compare-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        Tmp(dir)
    }

    /// `two_task_plan` (one combination and LAPO on reach and push) for
    /// model `name`, written into `dir` with the given probe MSE per run
    /// (`None`: not finished).
    fn sweep_of(dir: &Path, name: &str, kind: ModelKind, probes: [Option<f64>; 4]) -> SweepPlan {
        let mut plan = plan::tests::two_task_plan();
        plan.header.model = name.into();
        plan.header.served = Some(ModelRecord {
            name: name.into(),
            revision: None,
            model_type: "t".into(),
            hidden_size: 8,
            kind,
            label: short_name(name),
        });
        plan.header.random_weights = true;
        plan::write(dir, &plan).unwrap();
        for (run, probe) in plan.runs.iter().zip(probes) {
            let Some(probe) = probe else { continue };
            super::super::collect::tests::finish(dir, run, probe);
        }
        plan
    }

    fn options(sweeps: Vec<PathBuf>, out: &Path, common_tasks: bool) -> CompareOptions {
        CompareOptions {
            sweeps,
            out: out.to_path_buf(),
            common_tasks,
            bootstrap: Bootstrap {
                reps: 500,
                confidence: 0.95,
                seed: 0,
            },
        }
    }

    #[test]
    fn two_models_are_ranked_with_pooled_references_and_unfinished_cells() {
        let t = tmp("two");
        let (a, b, out) = (t.0.join("a"), t.0.join("b"), t.0.join("out"));
        // Runs: reach/combination, reach/LAPO, push/combination, push/LAPO.
        sweep_of(
            &a,
            "org/alpha",
            ModelKind::Generative,
            [Some(0.4), Some(1.0), Some(0.2), Some(0.8)],
        );
        sweep_of(
            &b,
            "/models/beta",
            ModelKind::ImageEncoder,
            [Some(0.35), Some(0.6), None, Some(0.6)],
        );
        let compared = compare(&options(vec![a, b.clone()], &out, false)).unwrap();
        // alpha: bests 0.4, 0.2 -> 0.3; beta: 0.35 on reach only.
        assert_eq!(compared.models, ["alpha", "beta"]);
        assert_eq!(
            (compared.runs, compared.finished, compared.missing),
            (8, 7, 1)
        );
        assert!(
            compared
                .notes
                .iter()
                .any(|n| n.contains("beta: 1 of 4 runs have not finished")),
            "{:?}",
            compared.notes
        );
        assert!(compared.notes[0].contains("Random weights: alpha, beta"));
        let models = std::fs::read_to_string(out.join("models.csv")).unwrap();
        let lines: Vec<&str> = models.lines().collect();
        let field =
            |line: &str, i: usize| -> f64 { line.split(',').nth(i).unwrap().parse().unwrap() };
        assert!(
            lines[1].starts_with("1,alpha,chat VLM (generative),true,2,"),
            "{models}"
        );
        assert!((field(lines[1], 5) - 0.3).abs() < 1e-12, "{models}");
        assert!(
            lines[2].starts_with("2,beta,image encoder,true,1,0.35,0.35,0.35,"),
            "{models}"
        );
        // LAPO pooled: reach mean(1.0, 0.6) = 0.8, push mean(0.8, 0.6) = 0.7.
        assert!(
            lines[3].starts_with("3,LAPO,reference,false,2,"),
            "{models}"
        );
        assert!((field(lines[3], 5) - 0.75).abs() < 1e-12, "{models}");
        assert_eq!(lines.len(), 4, "{models}");
        let best = std::fs::read_to_string(out.join("best_per_task.csv")).unwrap();
        assert!(best.contains("beta,image encoder,push,,\n"), "{best}");
        assert!(
            best.contains("alpha,chat VLM (generative),push,0.2,noprompt/-2/mean/prompt\n"),
            "{best}"
        );
        let pairs = std::fs::read_to_string(out.join("pairwise.csv")).unwrap();
        // On reach, alpha's 0.4 against beta's 0.35: beta wins.
        assert!(pairs.contains("\nalpha,beta,1,0,1,0,0.05"), "{pairs}");
        assert!(pairs.contains("\nbeta,alpha,1,1,0,0,-0.05"), "{pairs}");
        let combos = std::fs::read_to_string(out.join("combinations.csv")).unwrap();
        let order: Vec<&str> = combos
            .lines()
            .skip(1)
            .map(|l| l.split(',').nth(1).unwrap())
            .collect();
        // Means: alpha 0.3, beta 0.35 (reach only), LAPO 0.75.
        assert_eq!(order, ["alpha", "beta", "LAPO"], "{combos}");
        let md = std::fs::read_to_string(out.join("compare.md")).unwrap();
        assert!(
            md.contains("| 1 | alpha (random weights) | chat VLM (generative) | 2 |"),
            "{md}"
        );
        assert!(
            md.contains("| alpha (random weights) | — | 0/1 (0.05000) |"),
            "{md}"
        );
        for png in [
            "probe_by_model.png",
            "best_by_model.png",
            "probe_by_kind.png",
            "ranking.png",
        ] {
            let bytes = std::fs::read(out.join(png)).unwrap();
            image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
                .unwrap_or_else(|e| panic!("{png}: {e}"));
            assert!(compared.files.iter().any(|f| f == png));
        }
    }

    #[test]
    fn the_same_model_twice_is_refused() {
        let t = tmp("same");
        let (a, b) = (t.0.join("a"), t.0.join("b"));
        sweep_of(&a, "org/alpha", ModelKind::Generative, [Some(0.1); 4]);
        sweep_of(&b, "org/alpha", ModelKind::Embedding, [Some(0.2); 4]);
        let err = compare(&options(vec![a, b], &t.0.join("out"), false))
            .unwrap_err()
            .to_string();
        assert!(err.contains("same model `org/alpha`"), "{err}");
        assert!(!t.0.join("out").exists());
    }

    #[test]
    fn different_tasks_are_refused_or_compared_on_the_common_ones() {
        let t = tmp("tasks");
        let (a, b, out) = (t.0.join("a"), t.0.join("b"), t.0.join("out"));
        sweep_of(&a, "alpha", ModelKind::Generative, [Some(0.1); 4]);
        // beta's plan covers reach only.
        let mut plan = sweep_of(&b, "beta", ModelKind::Generative, [Some(0.2); 4]);
        plan.runs.retain(|r| r.task == "reach");
        plan.header.tasks = vec!["reach".into()];
        plan.header.runs = plan.runs.len();
        plan::write(&b, &plan).unwrap();
        let err = compare(&options(vec![a.clone(), b.clone()], &out, false))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("(beta) lacks push") && err.contains("--common-tasks"),
            "{err}"
        );
        let compared = compare(&options(vec![a, b], &out, true)).unwrap();
        assert_eq!(compared.tasks, ["reach"]);
        assert!(
            compared
                .notes
                .iter()
                .any(|n| n.contains("Compared on the 1 task(s)") && n.contains("lacks push"))
        );
        let csv = std::fs::read_to_string(out.join("combinations.csv")).unwrap();
        assert!(
            csv.starts_with(
                "rank,model,prompt,layer,source,reduce,reference,probe_mse_reach,mean,iqm\n"
            ),
            "{csv}"
        );
    }

    #[test]
    fn sweeps_trained_differently_are_refused() {
        let t = tmp("settings");
        let (a, b) = (t.0.join("a"), t.0.join("b"));
        sweep_of(&a, "alpha", ModelKind::Generative, [Some(0.1); 4]);
        let mut plan = sweep_of(&b, "beta", ModelKind::Generative, [Some(0.2); 4]);
        for run in &mut plan.runs {
            run.config.set("lam.num_epochs=7").unwrap();
        }
        plan::write(&b, &plan).unwrap();
        let err = compare(&options(vec![a, b], &t.0.join("out"), false))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("lam.num_epochs:") && err.contains("vs 7"),
            "{err}"
        );
    }
}
