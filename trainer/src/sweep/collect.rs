//! `trainer sweep collect`: the ranked table and plots from the run folders
//! of a plan, however many processes made them. A run without its summary
//! is a missing cell, a diverged one (NaN) a `diverged` cell.

use std::path::Path;

use super::{Row, SweepError, plan, rank, write_outputs};
use crate::run_folder;

/// What `collect` found.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct Collected {
    pub runs: usize,
    pub finished: usize,
    /// Finished with a non-finite probe MSE.
    pub diverged: usize,
    /// Not finished (yet).
    pub missing: usize,
}

/// Every planned run's summary in `out`, as the plan's rows (unranked):
/// a finished run is its task's cell, an unfinished one is absent.
pub fn read_rows(out: &Path) -> Result<(plan::SweepPlan, Vec<Row>, Collected), SweepError> {
    let plan = plan::read(out)?;
    let mut rows: Vec<Row> = plan
        .header
        .rows
        .iter()
        .map(|kind| Row {
            kind: kind.clone(),
            probe: Default::default(),
        })
        .collect();
    let mut found = Collected {
        runs: plan.runs.len(),
        ..Collected::default()
    };
    for planned in &plan.runs {
        let path = out.join(&planned.run_dir).join(run_folder::LAM_SUMMARY);
        match run_folder::read_lam_summary(&path)? {
            Some(summary) => {
                found.finished += 1;
                found.diverged += usize::from(!summary.final_probe_mse.is_finite());
                rows[planned.row]
                    .probe
                    .insert(planned.task.clone(), summary.final_probe_mse);
            }
            None => found.missing += 1,
        }
    }
    Ok((plan, rows, found))
}

/// Reads every planned run's summary in `out` and writes `sweep.csv`,
/// `sweep.md` and the plots there.
pub fn collect(out: &Path) -> Result<Collected, SweepError> {
    let (plan, mut rows, found) = read_rows(out)?;
    rank(&mut rows);
    let mut notes = plan.header.notes.clone();
    if found.missing > 0 {
        notes.push(format!(
            "{} of {} runs have not finished: their cells are empty.",
            found.missing, found.runs
        ));
    }
    write_outputs(out, &rows, &plan.header.tasks, &notes)?;
    Ok(found)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::run_folder::LamSummary;

    /// Writes the summary `train-lam` leaves for `run` in sweep `out`.
    pub(crate) fn finish(out: &Path, run: &plan::PlannedRun, probe: f64) {
        let summary = LamSummary {
            method: None,
            task: Some(run.task.clone()),
            distractors_enabled: Some(true),
            steps: 4,
            final_fdm_loss: 1.0,
            final_probe_mse: probe,
        };
        let dir = out.join(&run.run_dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join(run_folder::LAM_SUMMARY),
            serde_json::to_string(&summary).unwrap(),
        )
        .unwrap();
    }

    /// A diverged run (its summary has `null`s, as serde_json writes NaN)
    /// and an unfinished one are cells of the table, not errors.
    #[test]
    fn diverged_and_missing_runs_are_cells() {
        let out = std::env::temp_dir().join(format!("sweep-collect-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let plan = plan::tests::two_task_plan();
        plan::write(&out, &plan).unwrap();
        finish(&out, &plan.runs[0], 0.5);
        finish(&out, &plan.runs[1], f64::NAN);
        finish(&out, &plan.runs[2], 0.25);
        let summary = std::fs::read_to_string(
            out.join(&plan.runs[1].run_dir)
                .join(run_folder::LAM_SUMMARY),
        )
        .unwrap();
        assert!(summary.contains("\"final_probe_mse\":null"), "{summary}");

        let found = collect(&out).unwrap();
        assert_eq!(
            found,
            Collected {
                runs: 4,
                finished: 3,
                diverged: 1,
                missing: 1
            }
        );
        let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(
            lines[1],
            "1,m,noprompt,-2,prompt,mean,,0.5,0.25,0.375,0.375"
        );
        assert_eq!(lines[2], "2,LAPO,,,,,with distractors,NaN,,NaN,NaN");
        let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
        let lapo = md.lines().find(|l| l.contains("**LAPO**")).unwrap();
        assert!(lapo.contains("| **diverged** | — |"), "{md}");
        assert!(md.contains("1 of 4 runs have not finished"), "{md}");
        std::fs::remove_dir_all(&out).unwrap();
    }
}
