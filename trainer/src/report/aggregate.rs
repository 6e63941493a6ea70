//! Scores grouped into the report's rows: one per method (and labelled
//! count), stratified by task, with bootstrap estimates; and the binned
//! probe curves.

use std::collections::BTreeMap;

use serde::Serialize;

use super::collect::RunResult;
use super::plots;
use super::stats::{self, Aggregate, Bootstrap, Estimate};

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

/// One run's score on one metric.
pub(crate) struct Score {
    pub(crate) method: String,
    pub(crate) num_labeled_trajectories: Option<usize>,
    pub(crate) task: String,
    pub(crate) value: Option<f64>,
}

/// A group's finite scores by task, and how many were not finite.
#[derive(Default)]
struct Strata {
    by_task: BTreeMap<String, Vec<f64>>,
    missing: usize,
}

/// One row per (method, labelled count), its scores stratified by task.
pub(crate) fn group(scores: impl Iterator<Item = Score>, bootstrap: &Bootstrap) -> Vec<Row> {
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
pub(crate) fn probe_curves(
    runs: &[&RunResult],
    colour_of: &BTreeMap<&str, usize>,
) -> Vec<plots::Curve> {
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
