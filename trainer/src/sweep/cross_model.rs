//! The cross-model aggregates of the paper's benchmark, on rows already
//! read from several sweeps (one per model): each model's best combination
//! per task and those bests aggregated over tasks (Fig. 3b), the pairwise
//! comparison of models' bests (Molmo vs Qwen2-VL vs CLIP, generalised to
//! every pair), the same by model kind (embedding VLMs vs chat VLMs), and
//! each combination averaged over models (the appendix ranking). No I/O:
//! [`super::compare`] reads the sweeps and writes what this computes.

use std::collections::BTreeMap;

use super::model::ModelKind;
use super::{Combination, Row, RowKind};
use crate::report::stats::{self, Aggregate, Bootstrap, Estimate};

/// One model (or reference) and its rows, restricted to the compared tasks.
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub label: String,
    /// `None` for references and for plans that predate the record.
    pub kind: Option<ModelKind>,
    /// LAPO with or without distractors, pooled over the sweeps.
    pub reference: bool,
    pub random_weights: bool,
    pub rows: Vec<Row>,
}

/// A model's best combination on one task.
#[derive(Debug, Clone, PartialEq)]
pub struct Best {
    pub value: f64,
    /// The combination's `prompt/layer/reduce/source` label.
    pub combination: String,
}

/// One entry aggregated: its best per task and those over tasks.
#[derive(Debug, Clone, PartialEq)]
pub struct Score {
    pub label: String,
    pub kind: Option<ModelKind>,
    pub reference: bool,
    pub random_weights: bool,
    /// task -> best finite value (tasks without one are absent).
    pub best: BTreeMap<String, Best>,
    /// IQM and mean over tasks of the per-task bests, with bootstrap CIs.
    pub iqm: Option<Estimate>,
    pub mean: Option<Estimate>,
    /// Every finite (combination, task) value, for the distributions.
    pub values: Vec<f64>,
}

impl Score {
    /// The median of every combination on every task (Fig. 3a's line).
    pub fn median(&self) -> Option<f64> {
        let mut sorted = self.values.clone();
        sorted.sort_unstable_by(f64::total_cmp);
        stats::quantile_sorted(&sorted, 0.5)
    }
}

/// The lowest finite value per task among `rows`; ties go to the smaller
/// label, so the choice is reproducible.
pub fn best_per_task(rows: &[Row]) -> BTreeMap<String, Best> {
    let mut best: BTreeMap<String, Best> = BTreeMap::new();
    for row in rows {
        for (task, &value) in &row.probe {
            if !value.is_finite() {
                continue;
            }
            let label = row.label();
            let better = best
                .get(task)
                .is_none_or(|b| value < b.value || (value == b.value && label < b.combination));
            if better {
                best.insert(
                    task.clone(),
                    Best {
                        value,
                        combination: label,
                    },
                );
            }
        }
    }
    best
}

/// The key entries are ranked by: the IQM of their per-task bests, then
/// the mean, then the label; entries without any finite value last.
fn rank_key(score: &Score) -> (bool, f64, f64, String) {
    let point = |e: Option<Estimate>| e.map_or(f64::INFINITY, |e| e.point);
    (
        score.iqm.is_none(),
        point(score.iqm),
        point(score.mean),
        score.label.clone(),
    )
}

/// Each entry's per-task bests aggregated over tasks (Fig. 3b), ranked
/// best (lowest) first. The bootstrap redraws tasks (one stratum holding
/// one best per task): with a single value per task a within-task
/// bootstrap would give intervals of zero width.
pub fn scores(entries: &[Entry], bootstrap: &Bootstrap) -> Vec<Score> {
    let mut scores: Vec<Score> = entries
        .iter()
        .map(|entry| {
            let best = best_per_task(&entry.rows);
            let bests = vec![best.values().map(|b| b.value).collect::<Vec<f64>>()];
            Score {
                label: entry.label.clone(),
                kind: entry.kind,
                reference: entry.reference,
                random_weights: entry.random_weights,
                iqm: bootstrap.estimate(Aggregate::Iqm, &bests),
                mean: bootstrap.estimate(Aggregate::Mean, &bests),
                best,
                values: entry
                    .rows
                    .iter()
                    .flat_map(|r| r.probe.values().copied())
                    .filter(|v| v.is_finite())
                    .collect(),
            }
        })
        .collect();
    scores.sort_by(|a, b| {
        let (ka, kb) = (rank_key(a), rank_key(b));
        ka.0.cmp(&kb.0)
            .then(ka.1.total_cmp(&kb.1))
            .then(ka.2.total_cmp(&kb.2))
            .then(ka.3.cmp(&kb.3))
    });
    scores
}

/// Model `a` against model `b` on the tasks both have a best for.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    pub a: String,
    pub b: String,
    pub tasks: usize,
    /// Tasks where `a`'s best is lower (better) than `b`'s.
    pub a_wins: usize,
    pub b_wins: usize,
    /// Mean over those tasks of `a`'s best minus `b`'s (negative: `a` is
    /// better).
    pub mean_difference: Option<f64>,
}

/// Every ordered pair of distinct entries, in the order of `scores`.
pub fn pairwise(scores: &[Score]) -> Vec<Pair> {
    let mut pairs = Vec::new();
    for a in scores {
        for b in scores {
            if a.label == b.label {
                continue;
            }
            let differences: Vec<f64> = a
                .best
                .iter()
                .filter_map(|(task, x)| b.best.get(task).map(|y| x.value - y.value))
                .collect();
            pairs.push(Pair {
                a: a.label.clone(),
                b: b.label.clone(),
                tasks: differences.len(),
                a_wins: differences.iter().filter(|d| **d < 0.0).count(),
                b_wins: differences.iter().filter(|d| **d > 0.0).count(),
                mean_difference: stats::mean(&differences),
            });
        }
    }
    pairs
}

/// One kind of model aggregated over its models.
#[derive(Debug, Clone, PartialEq)]
pub struct KindScore {
    pub kind: Option<ModelKind>,
    pub models: Vec<String>,
    /// Finite (model, combination, task) values.
    pub runs: usize,
    /// IQM of every combination of every model, stratified by task.
    pub all: Option<Estimate>,
    /// IQM of each model's best per task, stratified by task.
    pub best: Option<Estimate>,
}

/// The models' scores grouped by kind (references left out), in the
/// order of [`ModelKind`] with unknown kinds last.
pub fn kinds(scores: &[Score], entries: &[Entry], bootstrap: &Bootstrap) -> Vec<KindScore> {
    let mut by_kind: BTreeMap<(bool, Option<ModelKind>), Vec<&Score>> = BTreeMap::new();
    for score in scores.iter().filter(|s| !s.reference) {
        by_kind
            .entry((score.kind.is_none(), score.kind))
            .or_default()
            .push(score);
    }
    by_kind
        .into_iter()
        .map(|((_, kind), members)| {
            let mut all: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
            let mut best: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
            for score in &members {
                for (task, b) in &score.best {
                    best.entry(task.as_str()).or_default().push(b.value);
                }
                let rows = entries
                    .iter()
                    .filter(|e| e.label == score.label)
                    .flat_map(|e| e.rows.iter());
                for row in rows {
                    for (task, &v) in row.probe.iter().filter(|(_, v)| v.is_finite()) {
                        all.entry(task.as_str()).or_default().push(v);
                    }
                }
            }
            let all: Vec<Vec<f64>> = all.into_values().collect();
            let best: Vec<Vec<f64>> = best.into_values().collect();
            KindScore {
                kind,
                models: members.iter().map(|s| s.label.clone()).collect(),
                runs: all.iter().map(Vec::len).sum(),
                all: bootstrap.estimate(Aggregate::Iqm, &all),
                best: bootstrap.estimate(Aggregate::Iqm, &best),
            }
        })
        .collect()
}

/// Each combination (prompt × layer × source × reduce) averaged over the
/// models that ran it: per task the mean over models, as the paper's
/// appendix ranking averages over VLMs. The row's model column says how
/// many models it averages. Unranked; [`super::rank`] orders them.
pub fn by_combination(entries: &[Entry]) -> Vec<Row> {
    let mut groups: Vec<(Combination, usize, BTreeMap<String, Vec<f64>>)> = Vec::new();
    for row in entries
        .iter()
        .filter(|e| !e.reference)
        .flat_map(|e| &e.rows)
    {
        let RowKind::Combination { combination, .. } = &row.kind else {
            continue;
        };
        let at = match groups.iter().position(|g| &g.0 == combination) {
            Some(at) => at,
            None => {
                groups.push((combination.clone(), 0, BTreeMap::new()));
                groups.len() - 1
            }
        };
        let group = &mut groups[at];
        group.1 += 1;
        for (task, &v) in row.probe.iter().filter(|(_, v)| v.is_finite()) {
            group.2.entry(task.clone()).or_default().push(v);
        }
    }
    groups
        .into_iter()
        .map(|(combination, models, by_task)| Row {
            kind: RowKind::Combination {
                model: format!(
                    "mean of {models} model{}",
                    if models == 1 { "" } else { "s" }
                ),
                combination,
            },
            probe: by_task
                .into_iter()
                .filter_map(|(task, values)| Some((task, stats::mean(&values)?)))
                .collect(),
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::encode::{Reduce, Source};

    pub(crate) fn combination(layer: i64, reduce: Reduce) -> Combination {
        Combination {
            prompt: None,
            layer,
            source: Source::Prompt,
            reduce,
        }
    }

    pub(crate) fn row(model: &str, c: Combination, probe: &[(&str, f64)]) -> Row {
        Row {
            kind: RowKind::Combination {
                model: model.into(),
                combination: c,
            },
            probe: probe.iter().map(|(t, v)| (t.to_string(), *v)).collect(),
        }
    }

    pub(crate) fn entry(label: &str, kind: Option<ModelKind>, rows: Vec<Row>) -> Entry {
        Entry {
            label: label.into(),
            kind,
            reference: false,
            random_weights: false,
            rows,
        }
    }

    fn boot() -> Bootstrap {
        Bootstrap {
            reps: 2000,
            confidence: 0.95,
            seed: 0,
        }
    }

    /// Three models on four tasks. `a` is best on every task but one bad
    /// combination; `b` has lower values on average but no single best as
    /// low; `c` has only one finished task.
    pub(crate) fn three_models() -> Vec<Entry> {
        let (m1, m2) = (combination(-1, Reduce::Mean), combination(-2, Reduce::Last));
        let tasks = |v: [f64; 4]| -> Vec<(&'static str, f64)> {
            ["t1", "t2", "t3", "t4"].into_iter().zip(v).collect()
        };
        vec![
            entry(
                "a",
                Some(ModelKind::Generative),
                vec![
                    row("a", m1.clone(), &tasks([0.1, 0.2, 0.3, 0.4])),
                    row("a", m2.clone(), &tasks([9.0, 9.0, 9.0, 9.0])),
                ],
            ),
            entry(
                "b",
                Some(ModelKind::Embedding),
                vec![
                    row("b", m1.clone(), &tasks([0.5, 0.5, 0.2, 0.5])),
                    row("b", m2.clone(), &tasks([0.6, 0.6, 0.6, f64::NAN])),
                ],
            ),
            entry(
                "c",
                Some(ModelKind::Generative),
                vec![row("c", m1, &[("t1", 0.05)])],
            ),
        ]
    }

    #[test]
    fn the_best_per_task_is_the_lowest_finite_value_with_ties_to_the_smaller_label() {
        let entries = three_models();
        let best = best_per_task(&entries[1].rows);
        let got: Vec<(&str, f64, &str)> = best
            .iter()
            .map(|(t, b)| (t.as_str(), b.value, b.combination.as_str()))
            .collect();
        assert_eq!(
            got,
            vec![
                ("t1", 0.5, "noprompt/-1/mean/prompt"),
                ("t2", 0.5, "noprompt/-1/mean/prompt"),
                ("t3", 0.2, "noprompt/-1/mean/prompt"),
                // NaN (diverged) never wins.
                ("t4", 0.5, "noprompt/-1/mean/prompt"),
            ]
        );
        let tie = vec![
            row("x", combination(-2, Reduce::Mean), &[("t", 1.0)]),
            row("x", combination(-1, Reduce::Mean), &[("t", 1.0)]),
        ];
        assert_eq!(
            best_per_task(&tie)["t"].combination,
            "noprompt/-1/mean/prompt"
        );
    }

    #[test]
    fn models_rank_by_the_iqm_of_their_per_task_bests() {
        let scores = scores(&three_models(), &boot());
        let order: Vec<&str> = scores.iter().map(|s| s.label.as_str()).collect();
        // c: one task at 0.05; a: bests 0.1..0.4 (IQM of 4 = mean of the
        // middle two, 0.25); b: bests 0.5, 0.5, 0.2, 0.5 -> IQM 0.5.
        assert_eq!(order, ["c", "a", "b"]);
        let iqm: Vec<f64> = scores.iter().map(|s| s.iqm.unwrap().point).collect();
        assert!((iqm[0] - 0.05).abs() < 1e-12);
        assert!((iqm[1] - 0.25).abs() < 1e-12, "{iqm:?}");
        assert!((iqm[2] - 0.5).abs() < 1e-12, "{iqm:?}");
        let a_mean = scores[1].mean.unwrap();
        assert!((a_mean.point - 0.25).abs() < 1e-12);
        // Tasks are redrawn: a's interval spans some of 0.1..0.4.
        assert!(a_mean.lower < 0.25 && a_mean.upper > 0.25, "{a_mean:?}");
        assert!(a_mean.lower >= 0.1 && a_mean.upper <= 0.4, "{a_mean:?}");
        // One task: no spread.
        let c = scores[0].iqm.unwrap();
        assert_eq!((c.lower, c.upper), (0.05, 0.05));
        // The distribution holds every finite value: b's NaN is left out.
        assert_eq!(scores[2].values.len(), 7);
        assert_eq!(scores[2].median(), Some(0.5));
        assert_eq!(scores[1].median(), Some(4.7));
    }

    #[test]
    fn an_entry_without_finite_values_ranks_last() {
        let mut entries = three_models();
        entries.insert(
            0,
            entry(
                "diverged",
                None,
                vec![row("d", combination(-1, Reduce::Mean), &[("t1", f64::NAN)])],
            ),
        );
        let scores = scores(&entries, &boot());
        assert_eq!(scores.last().unwrap().label, "diverged");
        assert!(scores.last().unwrap().iqm.is_none());
    }

    #[test]
    fn pairs_count_wins_on_the_tasks_both_have() {
        let scores = scores(&three_models(), &boot());
        let pairs = pairwise(&scores);
        assert_eq!(pairs.len(), 6);
        let find = |a: &str, b: &str| pairs.iter().find(|p| p.a == a && p.b == b).unwrap();
        // a vs b on 4 tasks: a's bests 0.1, 0.2, 0.3, 0.4 vs 0.5, 0.5, 0.2, 0.5.
        let ab = find("a", "b");
        assert_eq!((ab.tasks, ab.a_wins, ab.b_wins), (4, 3, 1));
        let d = ab.mean_difference.unwrap();
        assert!((d - (-0.4 - 0.3 + 0.1 - 0.1) / 4.0).abs() < 1e-12, "{d}");
        let ba = find("b", "a");
        assert_eq!((ba.a_wins, ba.b_wins), (1, 3));
        // c has only t1.
        let ca = find("c", "a");
        assert_eq!((ca.tasks, ca.a_wins, ca.b_wins), (1, 1, 0));
    }

    #[test]
    fn kinds_pool_their_models() {
        let entries = three_models();
        let scores = scores(&entries, &boot());
        let kinds = kinds(&scores, &entries, &boot());
        let got: Vec<(Option<ModelKind>, Vec<&str>, usize)> = kinds
            .iter()
            .map(|k| {
                (
                    k.kind,
                    k.models.iter().map(String::as_str).collect(),
                    k.runs,
                )
            })
            .collect();
        assert_eq!(
            got,
            vec![
                (Some(ModelKind::Generative), vec!["c", "a"], 9),
                (Some(ModelKind::Embedding), vec!["b"], 7),
            ]
        );
        // Generative bests: t1 {0.05, 0.1}, t2 {0.2}, t3 {0.3}, t4 {0.4}:
        // pooled [0.05, 0.1, 0.2, 0.3, 0.4], one cut per end -> 0.2.
        assert!((kinds[0].best.unwrap().point - 0.2).abs() < 1e-12);
        // Embedding, every value: [0.2, 0.5 x3, 0.6 x3] -> cut 1 per end
        // -> mean(0.5, 0.5, 0.5, 0.6, 0.6) = 0.54.
        assert!((kinds[1].all.unwrap().point - 0.54).abs() < 1e-12);
    }

    #[test]
    fn combinations_average_over_the_models_that_ran_them() {
        let rows = by_combination(&three_models());
        assert_eq!(rows.len(), 2);
        let m1 = &rows[0];
        assert_eq!(m1.label(), "noprompt/-1/mean/prompt");
        assert!(
            matches!(&m1.kind, RowKind::Combination { model, .. } if model == "mean of 3 models")
        );
        // t1: mean(0.1, 0.5, 0.05); t2: mean(0.2, 0.5).
        assert!((m1.probe["t1"] - 0.65 / 3.0).abs() < 1e-12);
        assert!((m1.probe["t2"] - 0.35).abs() < 1e-12);
        // m2 on t4: a's 9.0 only (b's NaN left out).
        assert_eq!(rows[1].probe["t4"], 9.0);
    }
}
