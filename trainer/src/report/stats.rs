//! Aggregate statistics as in rliable (Agarwal et al. 2021, "Deep RL at the
//! edge of the statistical precipice"): the interquartile mean and the mean
//! of per-task means, with percentile confidence intervals from a bootstrap
//! stratified over tasks.
//!
//! Scores are grouped into strata, one per task, each holding that task's
//! runs (seeds). A bootstrap replicate redraws every task's runs with
//! replacement from that task alone, keeping each task's run count, so every
//! replicate covers every task exactly as the data do (rliable's
//! `StratifiedBootstrap` with `task_bootstrap=False`; tasks may have
//! different run counts here).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Which aggregate to estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Aggregate {
    /// Interquartile mean of all scores pooled over tasks and runs.
    Iqm,
    /// Mean over tasks of each task's mean score (rliable's `aggregate_mean`).
    Mean,
}

impl Aggregate {
    /// The aggregate of `strata`; `None` when there are no scores.
    pub fn of(self, strata: &[Vec<f64>]) -> Option<f64> {
        match self {
            Aggregate::Iqm => {
                let mut pooled: Vec<f64> = strata.iter().flatten().copied().collect();
                iqm_in_place(&mut pooled)
            }
            Aggregate::Mean => mean_of_task_means(strata),
        }
    }
}

/// Interquartile mean: the mean of the scores left after trimming
/// `floor(0.25 * n)` from each end of the sorted scores (scipy's
/// `trim_mean(x, 0.25)`, which rliable's `aggregate_iqm` calls). For fewer
/// than four scores nothing is trimmed. `None` when `scores` is empty.
pub fn iqm(scores: &[f64]) -> Option<f64> {
    iqm_in_place(&mut scores.to_vec())
}

/// [`iqm`], sorting `scores` in place.
fn iqm_in_place(scores: &mut [f64]) -> Option<f64> {
    scores.sort_unstable_by(f64::total_cmp);
    let cut = scores.len() / 4;
    mean(&scores[cut..scores.len() - cut])
}

/// The arithmetic mean; `None` when `scores` is empty.
pub fn mean(scores: &[f64]) -> Option<f64> {
    if scores.is_empty() {
        None
    } else {
        Some(scores.iter().sum::<f64>() / scores.len() as f64)
    }
}

/// The mean over non-empty strata of each stratum's mean.
pub fn mean_of_task_means(strata: &[Vec<f64>]) -> Option<f64> {
    let task_means: Vec<f64> = strata.iter().filter_map(|s| mean(s)).collect();
    mean(&task_means)
}

/// The `q`-quantile (`0 <= q <= 1`) of sorted `values`, interpolating
/// linearly between order statistics (numpy's default `percentile`, which
/// the percentile bootstrap interval uses). `None` when `values` is empty.
pub fn quantile_sorted(values: &[f64], q: f64) -> Option<f64> {
    let last = values.len().checked_sub(1)?;
    let h = q.clamp(0.0, 1.0) * last as f64;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(last);
    Some(values[lo] + (h - lo as f64) * (values[hi] - values[lo]))
}

/// How to bootstrap.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bootstrap {
    /// Replicates (rliable's default is 50 000).
    pub reps: usize,
    /// Coverage of the two-sided interval, e.g. 0.95.
    pub confidence: f64,
    /// Seed of the ChaCha8 generator; each estimate starts from it afresh,
    /// so an estimate does not depend on which were computed before it.
    pub seed: u64,
}

impl Default for Bootstrap {
    fn default() -> Self {
        Self {
            reps: 50_000,
            confidence: 0.95,
            seed: 0,
        }
    }
}

/// A point estimate with its confidence interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Estimate {
    pub point: f64,
    pub lower: f64,
    pub upper: f64,
}

impl Bootstrap {
    /// `aggregate` of `strata` (one `Vec` of run scores per task) with its
    /// stratified-bootstrap percentile interval. `None` when there are no
    /// scores.
    pub fn estimate(&self, aggregate: Aggregate, strata: &[Vec<f64>]) -> Option<Estimate> {
        let point = aggregate.of(strata)?;
        let strata: Vec<&[f64]> = strata
            .iter()
            .filter(|s| !s.is_empty())
            .map(Vec::as_slice)
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let mut resampled: Vec<Vec<f64>> = strata.iter().map(|s| vec![0.0; s.len()]).collect();
        let mut replicates = Vec::with_capacity(self.reps);
        for _ in 0..self.reps {
            for (source, target) in strata.iter().zip(resampled.iter_mut()) {
                for slot in target.iter_mut() {
                    *slot = source[rng.random_range(0..source.len())];
                }
            }
            replicates.extend(aggregate.of(&resampled));
        }
        replicates.sort_unstable_by(f64::total_cmp);
        let tail = (1.0 - self.confidence.clamp(0.0, 1.0)) / 2.0;
        Some(Estimate {
            point,
            lower: quantile_sorted(&replicates, tail).unwrap_or(point),
            upper: quantile_sorted(&replicates, 1.0 - tail).unwrap_or(point),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn iqm_follows_the_trim_rule() {
        // n = 8: cut 2 from each end, mean of 3..=6.
        let one_to_eight: Vec<f64> = (1..=8).map(f64::from).collect();
        assert_eq!(iqm(&one_to_eight), Some(4.5));
        // Order does not matter.
        assert_eq!(iqm(&[8.0, 1.0, 7.0, 2.0, 6.0, 3.0, 5.0, 4.0]), Some(4.5));
        // n = 5: floor(1.25) = 1 cut: sorted [1, 2, 3, 10, 100] -> mean(2, 3, 10).
        assert_eq!(iqm(&[10.0, 1.0, 100.0, 3.0, 2.0]), Some(5.0));
        // n = 4: one cut each end: [1, 2, 3, 100] -> mean(2, 3).
        assert_eq!(iqm(&[100.0, 3.0, 1.0, 2.0]), Some(2.5));
        // n = 3: floor(0.75) = 0, nothing trimmed: the plain mean.
        assert_eq!(iqm(&[1.0, 2.0, 9.0]), Some(4.0));
        // n = 12: cut 3, squares of 4..=9: (16+25+36+49+64+81)/6.
        let squares: Vec<f64> = (1..=12).map(|i| f64::from(i * i)).collect();
        assert!(close(iqm(&squares).unwrap(), 271.0 / 6.0));
        // n = 7: floor(1.75) = 1 cut: [0, 1, 1, 2, 3, 5, 40] -> mean(1, 1, 2, 3, 5).
        assert_eq!(iqm(&[40.0, 1.0, 0.0, 5.0, 1.0, 3.0, 2.0]), Some(2.4));
        assert_eq!(iqm(&[7.0]), Some(7.0));
        assert_eq!(iqm(&[]), None);
    }

    #[test]
    fn means_and_quantiles() {
        assert_eq!(mean(&[1.0, 2.0, 6.0]), Some(3.0));
        assert_eq!(mean(&[]), None);
        // Task means 1 and 10: 5.5, not the pooled mean (1+1+1+10)/4.
        let strata = vec![vec![1.0, 1.0, 1.0], vec![10.0], vec![]];
        assert_eq!(mean_of_task_means(&strata), Some(5.5));
        assert_eq!(Aggregate::Mean.of(&strata), Some(5.5));
        // Pooled [1, 1, 1, 10]: one cut each end -> mean(1, 1).
        assert_eq!(Aggregate::Iqm.of(&strata), Some(1.0));
        let sorted = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile_sorted(&sorted, 0.5), Some(2.5));
        assert_eq!(quantile_sorted(&sorted, 0.0), Some(1.0));
        assert_eq!(quantile_sorted(&sorted, 1.0), Some(4.0));
        let zero_to_hundred: Vec<f64> = (0..=100).map(f64::from).collect();
        assert!(close(
            quantile_sorted(&zero_to_hundred, 0.025).unwrap(),
            2.5
        ));
        assert!(close(
            quantile_sorted(&zero_to_hundred, 0.975).unwrap(),
            97.5
        ));
        assert_eq!(quantile_sorted(&[], 0.5), None);
    }

    /// Scores of `tasks` tasks with `runs` runs each, spread over [0, 1)
    /// around a task-specific offset.
    fn synthetic(tasks: usize, runs: usize, seed: u64) -> Vec<Vec<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..tasks)
            .map(|t| {
                (0..runs)
                    .map(|_| t as f64 * 0.1 + rng.random::<f64>())
                    .collect()
            })
            .collect()
    }

    fn boot(reps: usize, seed: u64) -> Bootstrap {
        Bootstrap {
            reps,
            confidence: 0.95,
            seed,
        }
    }

    #[test]
    fn interval_contains_the_point_estimate_and_shrinks_with_more_runs() {
        let b = boot(2000, 3);
        for aggregate in [Aggregate::Iqm, Aggregate::Mean] {
            let few = b.estimate(aggregate, &synthetic(4, 5, 1)).unwrap();
            let many = b.estimate(aggregate, &synthetic(4, 80, 1)).unwrap();
            for e in [few, many] {
                assert!(
                    e.lower <= e.point && e.point <= e.upper,
                    "{aggregate:?}: {e:?}"
                );
                assert!(e.lower < e.upper, "{aggregate:?}: {e:?}");
            }
            let (w_few, w_many) = (few.upper - few.lower, many.upper - many.lower);
            // The width goes as 1/sqrt(runs): 4x for 16x the runs.
            assert!(w_many < 0.5 * w_few, "{aggregate:?}: {w_few} -> {w_many}");
        }
    }

    #[test]
    fn resamples_within_each_task() {
        // Task A has two runs of 0, task B six runs of 1. Redrawn within
        // tasks, every replicate holds exactly two 0s and six 1s, so the
        // IQM (trim 2 per end of [0,0,1,1,1,1,1,1]) is always 1 and the mean
        // of task means always 0.5. A bootstrap over the eight pooled runs
        // would draw other mixes and give intervals of non-zero width.
        let strata = vec![vec![0.0, 0.0], vec![1.0; 6]];
        let b = boot(2000, 7);
        let iqm = b.estimate(Aggregate::Iqm, &strata).unwrap();
        assert_eq!((iqm.point, iqm.lower, iqm.upper), (1.0, 1.0, 1.0));
        let mean = b.estimate(Aggregate::Mean, &strata).unwrap();
        assert_eq!((mean.point, mean.lower, mean.upper), (0.5, 0.5, 0.5));

        // Within a task the runs are redrawn: task A's mean is 0, 0.5 or 1
        // (each end with probability 1/4), task B's is always 10, so the
        // mean of task means spans exactly [5, 5.5].
        let strata = vec![vec![0.0, 1.0], vec![10.0, 10.0]];
        let e = b.estimate(Aggregate::Mean, &strata).unwrap();
        assert_eq!((e.point, e.lower, e.upper), (5.25, 5.0, 5.5));
    }

    #[test]
    fn a_seed_fixes_the_interval() {
        let data = synthetic(3, 6, 11);
        let a = boot(500, 42).estimate(Aggregate::Iqm, &data).unwrap();
        let b = boot(500, 42).estimate(Aggregate::Iqm, &data).unwrap();
        let c = boot(500, 43).estimate(Aggregate::Iqm, &data).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.point, c.point);
        assert_ne!((a.lower, a.upper), (c.lower, c.upper));
    }

    #[test]
    fn single_runs_and_no_scores() {
        let b = boot(100, 0);
        let e = b.estimate(Aggregate::Iqm, &[vec![0.25]]).unwrap();
        assert_eq!((e.point, e.lower, e.upper), (0.25, 0.25, 0.25));
        assert_eq!(b.estimate(Aggregate::Iqm, &[vec![], vec![]]), None);
        assert_eq!(b.estimate(Aggregate::Mean, &[]), None);
    }
}
